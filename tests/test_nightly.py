"""The nightly certification workflow (deploy/ci/nightly.yml) and its commands, run for real.

The workflow is parsed; the ``run:`` commands of its certify, integrity, report, verify,
baseline-candidate and summary steps are executed verbatim, with the workflow's env and shell, in a
scratch checkout that holds a reduced copy of jobs/nightly.toml (fewer cells, samples,
fidelities). The baseline is made the documented way (a manual run with
REFRESH_BASELINE=true, the candidate committed to jobs/baselines/nightly); a fresh run then
verifies clean, and the same job with a degraded gain set fails verify with a readable list.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
WORKFLOW = ROOT / "deploy" / "ci" / "nightly.yml"
NIGHTLY = ROOT / "jobs" / "nightly.toml"


def _workflow() -> dict[str, Any]:
    wf = yaml.safe_load(WORKFLOW.read_text())
    # YAML 1.1 reads the bare key `on` as true
    if True in wf:
        wf["on"] = wf.pop(True)
    return wf


def _job() -> dict[str, Any]:
    (job,) = _workflow()["jobs"].values()
    return job


def _steps() -> dict[str, dict[str, Any]]:
    return {s["id"]: s for s in _job()["steps"] if "id" in s}


# ---------------------------------------------------------------------------------------------
# the workflow's shape


def test_workflow_is_scheduled_and_can_be_run_by_hand() -> None:
    on = _workflow()["on"]
    (cron,) = on["schedule"]
    assert len(cron["cron"].split()) == 5
    assert on["workflow_dispatch"]["inputs"]["refresh_baseline"]["type"] == "boolean"


def test_workflow_steps_in_order() -> None:
    steps = _job()["steps"]
    uses = [s.get("uses", "") for s in steps]
    assert uses[0].startswith("actions/checkout@")
    (py,) = [s for s in steps if s.get("uses", "").startswith("actions/setup-python@")]
    assert str(py["with"]["python-version"]) == "3.11"
    order = [s.get("id") for s in steps if s.get("id")]
    assert order[:5] == ["install", "certify", "integrity", "report", "verify"]
    run = {k: " ".join(v["run"].split()) for k, v in _steps().items()}
    assert run["certify"] == '.venv/bin/bpicert run jobs/nightly.toml --out "$CERTIFICATE"'
    assert run["integrity"] == '.venv/bin/bpicert verify "$CERTIFICATE"'
    assert run["report"] == '.venv/bin/bpicert report "$CERTIFICATE"'
    assert run["verify"].startswith(
        '.venv/bin/bpicert verify "$CERTIFICATE" --baseline "$BASELINE"'
    )
    env = _job()["env"]
    assert env["CERTIFICATE"] == "certificates/nightly"
    assert env["BASELINE"] == "jobs/baselines/nightly"


def test_install_step_is_the_documented_one() -> None:
    cmd = _steps()["install"]["run"].strip()
    assert cmd == "make setup"
    makefile = (ROOT / "Makefile").read_text()
    assert re.search(r"^setup:", makefile, re.M), "Makefile has no setup target"
    # the README's install command (the lead's README; deploy/README.md documents it too)
    assert "make setup" in (ROOT / "deploy" / "README.md").read_text()


def test_artifacts_are_uploaded_whatever_the_outcome() -> None:
    uploads = [
        s for s in _job()["steps"] if s.get("uses", "").startswith("actions/upload-artifact@")
    ]
    main = [u for u in uploads if "certificates/nightly" in u["with"]["path"]]
    assert main and main[0]["if"] == "always()"
    assert "verify.txt" in main[0]["with"]["path"]
    # bash with pipefail, so `verify | tee` keeps verify's exit status
    assert _workflow()["defaults"]["run"]["shell"] == "bash"


def test_run_commands_of_the_executed_steps_use_no_expressions() -> None:
    for sid in ("certify", "integrity", "report", "verify", "baseline-candidate", "summary"):
        assert "${{" not in _steps()[sid]["run"], sid


# ---------------------------------------------------------------------------------------------
# running the commands


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(type(v))


def dump_toml(doc: dict[str, Any]) -> str:
    """Enough TOML for a job spec: top-level keys, then one [table] per section."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in doc.items() if not isinstance(v, dict)]
    for name, table in doc.items():
        if isinstance(table, dict):
            lines += ["", f"[{name}]"] + [f"{k} = {_toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def reduced_nightly(gain_factor: float = 1.0) -> str:
    """jobs/nightly.toml with fewer cells, samples and fidelities; gains optionally scaled."""
    doc = tomllib.loads(NIGHTLY.read_text())
    doc["fidelity"] = ["lfm"]
    # two cells: along delay (short delays are the ones a sound design certifies), else
    # along the first axis
    axes = list(doc["regions"])
    split = "delay" if "delay" in axes else axes[0]
    doc["regions"] = {a: (2 if a == split else 1) for a in axes}
    certify = doc.setdefault("certify", {})
    # a weaker (ε, δ) needs far fewer samples per cell for a `certified` verdict
    certify.update(epsilon=0.25, delta=0.05, chunk=16)
    certify.pop("samples_per_cell", None)
    lmi = doc.get("lmi")
    if lmi:
        lmi["notions"] = [n for n in lmi["notions"] if n in ("quadratic-polytope", "delay-margin")]
    if gain_factor != 1.0:
        for k in ("kpi", "kii", "kpa", "kia"):
            doc["gains"][k] = doc["gains"][k] * gain_factor
    text = dump_toml(doc)
    tomllib.loads(text)
    return text


def _missing_commands() -> list[str]:
    from bpicert.services.cli import COMMANDS

    missing = []
    for name in ("run", "report", "verify"):
        module = COMMANDS[name][0].split(":")[0]
        if importlib.util.find_spec(module) is None:
            missing.append(f"bpicert {name}")
    return missing


class Checkout:
    """A scratch working tree laid out like the repository for the workflow's commands."""

    def __init__(self, root: Path) -> None:
        self.root = root
        (root / "jobs" / "baselines").mkdir(parents=True)
        venv_bin = root / ".venv" / "bin"
        venv_bin.mkdir(parents=True)
        (venv_bin / "bpicert").symlink_to(Path(sys.executable).with_name("bpicert"))
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("GITHUB_")}
        self.env.pop("BPICERT_PARENT_PID", None)
        self.env.update({str(k): str(v) for k, v in _job()["env"].items() if "${{" not in str(v)})
        self.env["GITHUB_STEP_SUMMARY"] = str(root / "step-summary.md")

    def write_job(self, text: str) -> None:
        (self.root / "jobs" / "nightly.toml").write_text(text)

    def step(self, sid: str, **env: str) -> subprocess.CompletedProcess[str]:
        """Run one step's `run:` exactly as GitHub's `shell: bash` does."""
        script = _steps()[sid]["run"]
        return subprocess.run(
            ["bash", "--noprofile", "--norc", "-eo", "pipefail", "-c", script],
            cwd=self.root,
            env={**self.env, **env},
            capture_output=True,
            text=True,
            timeout=900,
            stdin=subprocess.DEVNULL,
        )

    def fresh(self) -> None:
        shutil.rmtree(self.root / "certificates", ignore_errors=True)
        (self.root / "verify.txt").unlink(missing_ok=True)


@pytest.mark.slow
@pytest.mark.zenoh
def test_nightly_commands_on_a_reduced_job(tmp_path: Path) -> None:
    missing = _missing_commands()
    if missing or not NIGHTLY.is_file():
        pytest.skip(f"needs {', '.join(missing) or 'jobs/nightly.toml'} on main")
    co = Checkout(tmp_path / "checkout")
    co.write_job(reduced_nightly())
    cert = co.root / "certificates" / "nightly"

    # 1. the baseline, made on purpose: a manual run with refresh_baseline, candidate committed
    for sid in ("certify", "integrity", "report"):
        res = co.step(sid)
        assert res.returncode == 0, f"{sid}: {res.stdout[-1500:]}{res.stderr[-3000:]}"
    res = co.step("verify")
    assert res.returncode != 0, "verify passed with no baseline at all"
    res = co.step("baseline-candidate", REFRESH_BASELINE="true")
    assert res.returncode == 0, res.stderr[-2000:]
    shutil.move(co.root / "baseline-candidate", co.root / "jobs" / "baselines" / "nightly")

    # 2. a fresh nightly: certificate, integrity, report, clean verify
    co.fresh()
    for sid in ("certify", "integrity", "report", "verify"):
        res = co.step(sid)
        assert res.returncode == 0, f"{sid}: {res.stdout[-1500:]}{res.stderr[-3000:]}"
    for name in (
        "samples.parquet",
        "regions.parquet",
        "lmi.parquet",
        "job.toml",
        "manifest.json",
        "summary.md",
    ):
        assert (cert / name).is_file(), name
    assert list(cert.glob("*.png")), "the report wrote no map"
    verify_txt = (co.root / "verify.txt").read_text()
    assert verify_txt.startswith("ok: nothing regressed"), verify_txt
    import pandas as pd

    regions = pd.read_parquet(cert / "regions.parquet")
    assert (regions["verdict"] == "certified").any(), "the gate would have nothing to lose"

    # 2b. the same certificate damaged after it was written (bytes inside samples.parquet,
    # footer intact): the integrity step and verify refuse it in one line naming the file
    data = bytearray((cert / "samples.parquet").read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = bytes(b ^ 0x5A for b in data[mid : mid + 64])
    (cert / "samples.parquet").write_bytes(bytes(data))
    for sid in ("integrity", "verify"):
        res = co.step(sid)
        err = res.stderr.strip().splitlines()
        assert res.returncode == 2, (sid, res.returncode, res.stdout, res.stderr[-2000:])
        assert len(err) == 1 and "samples.parquet" in err[0] and "SHA-256" in err[0], err

    # 3. the same job with a degraded gain set: verify says first that the jobs differ and
    # how, then fails with a readable list
    co.fresh()
    co.write_job(reduced_nightly(gain_factor=0.1))
    for sid in ("certify", "integrity", "report"):
        res = co.step(sid)
        assert res.returncode == 0, f"{sid}: {res.stdout[-1500:]}{res.stderr[-3000:]}"
    res = co.step("verify")
    assert res.returncode == 1, (res.returncode, res.stdout, res.stderr[-2000:])
    lines = (co.root / "verify.txt").read_text().splitlines()
    assert lines[0].startswith("spec: ") and "is not the job of" in lines[0], lines[:3]
    assert lines[1].strip().startswith("- [gains]: kpi "), lines[:3]
    head = next(i for i, ln in enumerate(lines) if re.match(r"\d+ regression\(s\) of ", ln))
    items = [ln.strip() for ln in lines[head + 1 :] if ln.strip()]
    assert items and all(ln.startswith("- ") for ln in items), lines
    assert any("certified in the baseline" in ln for ln in items), items
    # and the job summary shows the report and the list
    assert co.step("summary").returncode == 0
    summary = (co.root / "step-summary.md").read_text()
    assert "## Nightly certification" in summary and lines[head] in summary
