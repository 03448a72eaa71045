"""No traceback from any command, ever: every subcommand that ``bpicert --help`` lists, given
missing, wrong-type and unwritable paths, exits 2 with one line naming the flag and writes
nothing; and outputs that fail half-way leave nothing behind.

The commands run in-process through the console-script entry point (``main``). The
service commands must refuse a bad path *before* they start anything: tripwires on their
entry points (a Zenoh session, the embedded cluster, the daemons' run functions) fail the
test at once if a command gets that far. One case also runs as a real subprocess.
"""

from __future__ import annotations

import errno
import os
import re
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import click
import numpy as np
import pytest

import bpicert.shared.mc.work as units_mod
from bpicert.services.cli import COMMANDS, main

REPO = Path(__file__).resolve().parents[1]

SPEC = """
name = "notrace"
seed = 3
fidelity = "lfm"
controller = "bpi"

[envelope]
delay = { uniform = ["0 min", "6 min"] }

[regions]
delay = 2

[certify]
epsilon = 0.3
delta = 0.3

[lmi]
notions = []
"""


def _unwritable(root: Path) -> Path:
    """A directory nothing can be created in, for this user (root ignores mode bits)."""
    d = root / "readonly"
    d.mkdir()
    d.chmod(0o500)
    candidates = [d, Path("/sys/kernel"), Path("/proc/self")]
    for c in candidates:
        try:
            fd, name = tempfile.mkstemp(dir=c)
        except OSError:
            return c
        os.close(fd)
        os.unlink(name)
    raise AssertionError(f"no unwritable directory among {candidates}")


@pytest.fixture(scope="module")
def certificate(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from bpicert.shared.mc.pipeline import parse_spec, run_local, write_certificate

    def toy(spec, fidelity, controller, params):
        d = params["delay"]
        n = d.shape[0]
        return {
            "status": np.zeros(n, np.int8),
            "max_abs_err_rad": 0.01 * (1 + d),
            "settle_min": 10 * d,
            "overshoot": d / 10,
            "saturated_min": np.zeros(n),
        }

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(units_mod, "simulate_metrics", toy)
        cert = run_local(parse_spec(SPEC))
    return write_certificate(cert, tmp_path_factory.mktemp("cert") / "c", job_id="notrace")


@pytest.fixture
def places(tmp_path: Path, certificate: Path) -> dict[str, str]:
    work = tmp_path / "work"
    work.mkdir()
    (work / "afile").write_text("not TOML [ at all\n")
    (work / "adir").mkdir()
    shutil.copy(REPO / "jobs" / "smoke.toml", work / "job.toml")
    return {
        "tmp": str(work),
        "file": str(work / "afile"),
        "dir": str(work / "adir"),
        "missing": str(work / "no" / "such"),
        "ro": str(_unwritable(tmp_path)),
        "job": str(work / "job.toml"),
        "cert": str(certificate),
        "jobid": "notrace-0123abcd-456789",
    }


@pytest.fixture(autouse=True)
def tripwires(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Reaching a service means the bad path was not refused up front."""
    import zenoh

    import bpicert.services.aggregator as aggregator
    import bpicert.services.cluster as cluster
    import bpicert.services.coordinator as coordinator
    import bpicert.services.router as router
    import bpicert.services.worker as worker

    def tripped(what: str):
        def fail(*_a: object, **_k: object) -> None:
            pytest.fail(f"{what} was reached: the bad input was not refused before it")

        return fail

    monkeypatch.setattr(zenoh, "open", tripped("zenoh.open"))
    monkeypatch.setattr(cluster.LocalCluster, "start", tripped("LocalCluster.start"))
    monkeypatch.setattr(coordinator, "run_coordinator", tripped("run_coordinator"))
    monkeypatch.setattr(aggregator, "run_aggregator", tripped("run_aggregator"))
    monkeypatch.setattr(worker, "run_workers", tripped("run_workers"))
    monkeypatch.setattr(router, "run_router", tripped("run_router"))
    yield


#: command → bad invocations ({name} from the `places` fixture); each must exit 2 in one line
CASES: dict[str, list[str]] = {
    "simulate": [
        "--out {missing}/t.parquet",
        "--out {dir}",
        "--out {ro}/t.parquet",
        "--out {tmp}/t.parquet --plot {missing}/t.png",
        "--out {tmp}/t.parquet --plot {dir}",
        "--out {tmp}/t.parquet --plot {ro}/t.png",
        "--out {tmp}/t.parquet --plot {tmp}/t.parquet",
    ],
    "models compare": [
        "--plot {missing}/e1.png",
        "--plot {dir}",
        "--plot {ro}/e1.png",
    ],
    # no path flags: bad values instead
    "lmi": ["--kpa -1", "--kia 0", "--beta-max {file}"],
    "report": [
        "{missing}",
        "{file}",
        "{dir}",
        "{cert} --out {file}",
        "{cert} --out {ro}/report",
        "{cert} --out {file}/report",
    ],
    "verify": [
        "{missing}",
        "{file}",
        "{dir}",
        "{cert} --baseline {missing}",
        "{cert} --baseline {file}",
        "{cert} --baseline {dir}",
    ],
    "run": [
        "{missing}.toml",
        "{dir}",
        "{file}",
        "{job} --out {file}",
        "{job} --out {ro}/cert",
        "{job} --out {file}/cert",
        "{job} --state {file}",
        "{job} --state {ro}/state",
    ],
    "submit": [
        "{missing}.toml",
        "{dir}",
        "{file}",
        "{job} --config {missing}.json5",
        "{job} --config {dir}",
        "{job} --config {file}",
    ],
    "status": ["--config {missing}.json5", "--config {dir}", "--config {file}"],
    "cancel": [
        "{jobid} --config {missing}.json5",
        "{jobid} --config {dir}",
        "{jobid} --config {file}",
    ],
    "router": ["--config {missing}.json5", "--config {dir}"],
    "coordinator": [
        "--state {file}",
        "--state {ro}/state",
        "--state {file}/state",
        "--state {tmp}/state --config {missing}.json5",
        "--state {tmp}/state --config {dir}",
    ],
    "worker": ["--config {missing}.json5", "--config {dir}"],
    "aggregator": [
        "--out {file}",
        "--out {ro}/out",
        "--out {file}/out",
        "--out {tmp}/out --config {missing}.json5",
    ],
}


def _listed() -> list[str]:
    """Every leaf command of `bpicert --help` (groups expanded), e.g. "models compare"."""
    from bpicert.services.cli import cli

    ctx = click.Context(cli)
    out: list[str] = []

    def walk(group: click.Group, prefix: str, gctx: click.Context) -> None:
        for name in group.list_commands(gctx):
            cmd = group.get_command(gctx, name)
            assert cmd is not None, name
            if isinstance(cmd, click.Group):
                walk(cmd, f"{prefix}{name} ", click.Context(cmd, parent=gctx))
            else:
                out.append(prefix + name)

    walk(cli, "", ctx)
    return out


def _generic(command: str) -> list[str]:
    """Wrong-type cases from a command's declared paths (for commands not in CASES)."""
    from bpicert.services.cli import cli

    cmd: click.Command = cli
    ctx = click.Context(cli)
    for part in command.split():
        assert isinstance(cmd, click.Group)
        cmd = cmd.get_command(ctx, part)  # type: ignore[assignment]
    cases = []
    for p in cmd.params:
        if not isinstance(p.type, click.Path) or not isinstance(p, click.Option):
            continue
        flag = p.opts[0]
        if not p.type.dir_okay:
            cases.append(f"{flag} {{dir}}")
        if not p.type.file_okay:
            cases.append(f"{flag} {{file}}")
    return cases


def _snapshot(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


def test_help_lists_the_commands_this_test_covers() -> None:
    assert main(["--help"]) == 0
    listed = _listed()
    assert {c.split()[0] for c in listed} == set(COMMANDS)
    for command in listed:
        assert CASES.get(command) or _generic(command), (
            f"bpicert {command}: no bad-path case (add it to CASES)"
        )


def _all_cases() -> list[tuple[str, str]]:
    return [(c, a) for c in _listed() for a in CASES.get(c) or _generic(c)]


@pytest.mark.parametrize(("command", "args"), _all_cases())
def test_bad_paths_are_one_line_exit_2_and_write_nothing(
    command: str,
    args: str,
    places: dict[str, str],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    argv = command.split() + args.format(**places).split()
    before = _snapshot(tmp_path)
    cert_before = _snapshot(Path(places["cert"]))
    assert main(argv) == 2, argv
    out = capsys.readouterr()
    lines = out.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), (argv, out.err)
    assert "Traceback" not in out.err + out.out
    # the line names what was wrong: a flag, an argument or a path given
    given = argv[1:]
    assert any(g in lines[0] for g in given) or re.search(r"'[A-Z_]+'", lines[0]), lines[0]
    assert out.out == "", out.out
    assert _snapshot(tmp_path) == before, "a bad invocation left files behind"
    assert _snapshot(Path(places["cert"])) == cert_before


def test_the_console_script_behaves_the_same(tmp_path: Path) -> None:
    exe = Path(sys.executable).with_name("bpicert")
    res = subprocess.run(
        [str(exe), "simulate", "--out", str(tmp_path / "no" / "t.parquet")],
        capture_output=True,
        text=True,
        timeout=120,
        stdin=subprocess.DEVNULL,
    )
    assert res.returncode == 2 and res.stdout == ""
    assert res.stderr.splitlines() == [
        f"error: --out: got '{tmp_path / 'no' / 't.parquet'}'; a path in an existing "
        f"directory ({tmp_path / 'no'} does not exist)"
    ]


def _disk_full(path: object, *_a: object, **_k: object) -> None:
    """Write half a file, then fail as a full disk does."""
    Path(str(path)).write_bytes(b"\x89PNG half")
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))


def test_a_plot_that_fails_leaves_neither_plot_nor_parquet(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import bpicert.shared.report.figures as figures

    monkeypatch.setattr(
        figures, "plot_trajectory", lambda result, path, **kw: _disk_full(path)
    )
    argv = ["simulate", "--horizon", "20 min", "--out", str(tmp_path / "t.parquet")]
    assert main([*argv, "--plot", str(tmp_path / "t.png")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "No space left on device" in err[0], err
    assert list(tmp_path.iterdir()) == []
    # and without the failure both appear, complete
    monkeypatch.undo()
    assert main([*argv, "--plot", str(tmp_path / "t.png")]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.parquet", "t.png"]
    assert (tmp_path / "t.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_models_compare_plot_that_fails_leaves_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import bpicert.shared.report.figures as figures

    monkeypatch.setattr(figures, "plot_e1", lambda t, traj, errors, path: _disk_full(path))
    assert main(["models", "compare", "--terms", "1,2", "--plot", str(tmp_path / "e1.png")]) == 2
    assert len(capsys.readouterr().err.splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


def test_a_report_that_fails_half_way_leaves_no_figure_and_no_summary(
    certificate: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    import bpicert.shared.report.summary as summary

    monkeypatch.setattr(summary, "write_markdown", lambda *a, path, **k: _disk_full(path))
    out = tmp_path / "report"
    assert main(["report", str(certificate), "--out", str(out)]) == 2
    assert len(capsys.readouterr().err.splitlines()) == 1
    assert not out.exists() or list(out.iterdir()) == []
    monkeypatch.undo()
    assert main(["report", str(certificate), "--out", str(out)]) == 0
    assert {p.name for p in out.iterdir()} >= {"map_lfm_bpi.png", "summary.md"}
    assert not [p for p in out.iterdir() if p.name.startswith(".")]
