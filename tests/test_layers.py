"""The layers of bpicert, enforced on every import statement (lazy ones inside functions too).

::

    services ──▶ shared.report ──▶ shared.mc ──▶ shared.sim ──▶ shared.model ──▶ primitives
                                        └──────▶ shared.lmi ───────┘
                 shared.experiments ──▶ shared.sim, shared.model

Primitives are ``shared.errors``, ``shared.units``, ``shared.paper`` and ``shared.files``.
Nothing in ``bpicert.shared`` imports zenoh or ``bpicert.services``; ``shared.sim.reference``
(the independent integrators) is imported by tests and benchmarks only. ``docs/layout.md``
explains why the layers are cut where they are.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PRIMITIVES = {"errors", "units", "paper", "files", "__init__"}

#: layer -> the layers (besides itself and the primitives) it may import
ALLOWED: dict[str, set[str]] = {
    "model": set(),
    "sim": {"model"},
    "lmi": {"model"},
    "experiments": {"model", "sim"},
    "mc": {"model", "sim", "lmi"},
    "report": {"model", "sim", "lmi", "mc"},
}


def _layer(module: str) -> str | None:
    """``bpicert.shared.sim.lfm`` -> ``sim``; a primitive -> ``primitive``; else None."""
    parts = module.split(".")
    if parts[:2] != ["bpicert", "shared"]:
        return None
    if len(parts) == 2 or parts[2] in PRIMITIVES:
        return "primitive"
    return parts[2]


def _is_module(name: str) -> bool:
    parts = name.split(".")
    if parts[:2] != ["bpicert", "shared"]:
        return False
    base = ROOT.joinpath("shared", *parts[2:])
    return base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), filename=str(path))
    out: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module))
            # ``from bpicert.shared import sim`` names a sub-package or module
            out += [
                (node.lineno, f"{node.module}.{a.name}")
                for a in node.names
                if _is_module(f"{node.module}.{a.name}")
            ]
    return out


def _shared_modules() -> list[tuple[str, Path]]:
    mods = []
    for path in sorted((ROOT / "shared").rglob("*.py")):
        rel = path.relative_to(ROOT / "shared").with_suffix("")
        mods.append((".".join(["bpicert", "shared", *rel.parts]), path))
    return mods


@pytest.mark.parametrize(("module", "path"), _shared_modules(), ids=lambda x: str(x))
def test_shared_module_respects_its_layer(module: str, path: Path) -> None:
    own = _layer(module)
    for line, target in _imports(path):
        where = f"{path.relative_to(ROOT)}:{line} imports {target}"
        assert not target.startswith(("zenoh", "bpicert.services")), where
        dep = _layer(target)
        if dep is None or dep == "primitive" or dep == own:
            continue
        assert own != "primitive", f"{where}: a primitive imports nothing else of shared"
        assert dep in ALLOWED[own], f"{where}: layer {own!r} may import {sorted(ALLOWED[own])}"
        assert not target.startswith("bpicert.shared.sim.reference"), (
            f"{where}: the reference integrators are for tests and benchmarks only"
        )


def test_services_never_use_the_reference_integrators() -> None:
    for path in sorted((ROOT / "services").rglob("*.py")):
        for line, target in _imports(path):
            assert not target.startswith("bpicert.shared.sim.reference"), (path, line, target)


def test_the_layer_table_covers_every_package() -> None:
    found = {p.name for p in (ROOT / "shared").iterdir() if (p / "__init__.py").is_file()}
    found |= {p.stem for p in (ROOT / "shared").glob("*.py")} - PRIMITIVES
    assert found == set(ALLOWED), "add the new package to ALLOWED and to docs/layout.md"
