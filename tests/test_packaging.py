"""The distribution installs exactly the packages it declares, under bpicert.* only."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _declared() -> tuple[list[str], dict[str, str]]:
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    return cfg["packages"], cfg["package-dir"]


def test_every_package_directory_is_listed() -> None:
    packages, package_dir = _declared()
    found = set()
    for prefix, top in package_dir.items():
        for init in (ROOT / top).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / top)
            found.add(".".join([prefix, *rel.parts]))
    assert found == set(packages)


def test_no_generic_top_level_module_is_importable() -> None:
    code = "import importlib.util as u; print(u.find_spec('shared'), u.find_spec('services'))"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd="/", check=True
    )
    assert out.stdout.strip() == "None None"


def test_cli_help_imports_nothing_heavy() -> None:
    """`bpicert --help` stays quick because no command module imports a slow package at load.

    (Its time is measured by `make bench`, never asserted here.)
    """
    exe = Path(sys.executable).with_name("bpicert")
    out = subprocess.run([str(exe), "--help"], capture_output=True, text=True, check=True)
    assert all(name in out.stdout for name in ("simulate", "lmi", "run", "report", "verify"))
    heavy = "('cvxpy', 'scipy', 'pandas', 'matplotlib', 'zenoh', 'numba', 'pyarrow')"
    code = (
        "import sys, bpicert.services.cli as c;"
        "[c.cli.get_command(None, n) for n in c.COMMANDS];"
        f"print([m for m in {heavy} if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
