"""Everything in deploy/ is well-formed and names real things.

There is no Docker engine, Kubernetes cluster or running systemd here, so the compose file,
the manifests and the units are checked structurally: they parse, every command line parses
with the real ``bpicert`` click command (unknown flags and missing required options fail),
every Zenoh config they reference exists and loads, and every file a config reads is mounted
where the config looks for it. ``systemd-analyze verify`` checks the unit files themselves.
"""

from __future__ import annotations

import importlib.util
import json
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path, PurePosixPath
from typing import Any

import click
import pytest
import yaml
import zenoh

from bpicert.services.cli import COMMANDS, cli

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
ZDIR = DEPLOY / "zenoh"
DAEMONS = ("router", "coordinator", "aggregator", "worker")


def _command(name: str) -> click.Command:
    module = COMMANDS[name][0].split(":")[0]
    if importlib.util.find_spec(module) is None:
        pytest.skip(f"`bpicert {name}` ({module}) is not on main yet")
    cmd = cli.get_command(click.Context(cli), name)
    assert cmd is not None
    return cmd


def parse_cli(argv: list[str]) -> dict[str, Any]:
    """Parse ``bpicert SUB ARGS...`` with the real click command; return its parameters."""
    assert argv and argv[0] in COMMANDS, argv
    cmd = _command(argv[0])
    ctx = cmd.make_context(f"bpicert {argv[0]}", list(argv[1:]))
    return dict(ctx.params)


def _zenoh_config_json(path: Path) -> dict[str, Any]:
    return json.loads(str(zenoh.Config.from_file(str(path))))


def _files_read_by(config: Path) -> set[str]:
    """Absolute paths a Zenoh config reads at startup (certificates, keys, users file)."""
    conf = _zenoh_config_json(config)
    tls = conf["transport"]["link"]["tls"]
    paths = {
        tls[k]
        for k in (
            "root_ca_certificate",
            "listen_private_key",
            "listen_certificate",
            "connect_private_key",
            "connect_certificate",
        )
        if isinstance(tls.get(k), str)
    }
    dictionary = conf["transport"]["auth"]["usrpwd"]["dictionary_file"]
    if isinstance(dictionary, str):
        paths.add(dictionary)
    return paths


def _deployed_config(path: str) -> Path:
    """/etc/bpicert/zenoh/X.json5 as deployed ↔ deploy/zenoh/X.json5 in the repository."""
    p = PurePosixPath(path)
    assert p.parent == PurePosixPath("/etc/bpicert/zenoh"), path
    local = ZDIR / p.name
    assert local.is_file(), f"{path} has no deploy/zenoh/{p.name}"
    return local


# ---------------------------------------------------------------------------------------------
# Zenoh configs


@pytest.mark.parametrize("name", sorted(p.name for p in ZDIR.glob("*.json5")))
def test_every_zenoh_config_loads(name: str) -> None:
    conf = _zenoh_config_json(ZDIR / name)
    expected_mode = "router" if name.startswith("router") else "client"
    assert conf["mode"] == expected_mode
    assert conf["scouting"]["multicast"]["enabled"] is False


def test_there_is_a_client_config_for_every_role() -> None:
    names = {p.name for p in ZDIR.glob("*.json5")}
    assert {
        "router.json5",
        "client.json5",
        "router-secure.json5",
        "client-worker.json5",
        "client-operator.json5",
        "client-service.json5",
        "router-site-a.json5",
        "router-site-b.json5",
    } <= names


def test_the_plain_router_listens_on_loopback_only() -> None:
    conf = _zenoh_config_json(ZDIR / "router.json5")
    for ep in conf["listen"]["endpoints"]:
        assert ep.startswith("tcp/127.0.0.1:"), ep


def test_the_site_b_router_dials_site_a_on_tls() -> None:
    conf = _zenoh_config_json(ZDIR / "router-site-b.json5")
    assert conf["connect"]["endpoints"] and all(
        e.startswith("tls/") for e in conf["connect"]["endpoints"]
    )


# ---------------------------------------------------------------------------------------------
# systemd

SYSTEMD = DEPLOY / "systemd"
UNITS = {
    "bpicert-router.service": "router",
    "bpicert-coordinator.service": "coordinator",
    "bpicert-aggregator.service": "aggregator",
    "bpicert-worker@.service": "worker",
}


def _env_file() -> dict[str, str]:
    env: dict[str, str] = {}
    for line in (SYSTEMD / "bpicert.env").read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            key, sep, value = line.partition("=")
            assert sep and re.fullmatch(r"[A-Z_][A-Z0-9_]*", key), line
            env[key] = value
    return env


def _unit(name: str) -> dict[str, dict[str, list[str]]]:
    """A unit file as {section: {key: [values...]}} (systemd keys may repeat)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    for raw in (SYSTEMD / name).read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            current = sections.setdefault(line.strip("[]"), {})
            continue
        assert current is not None, raw
        key, sep, value = line.partition("=")
        assert sep, raw
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def _exec_argv(unit: str) -> list[str]:
    (exec_start,) = _unit(unit)["Service"]["ExecStart"]
    env = _env_file()

    def expand(m: re.Match[str]) -> str:
        assert m.group(1) in env, f"{unit}: ${{{m.group(1)}}} is not in bpicert.env"
        return env[m.group(1)]

    argv = [re.sub(r"\$\{([A-Z0-9_]+)\}", expand, tok) for tok in shlex.split(exec_start)]
    assert argv[0] == "/opt/bpicert/venv/bin/bpicert", argv
    return argv[1:]


def test_every_daemon_has_a_unit() -> None:
    assert {p.name for p in SYSTEMD.glob("*.service")} == set(UNITS)


@pytest.mark.parametrize("unit", sorted(UNITS))
def test_unit_execstart_parses_with_the_real_cli(unit: str) -> None:
    argv = _exec_argv(unit)
    assert argv[0] == UNITS[unit]
    params = parse_cli(argv)
    config = params["config_file"]
    assert config, f"{unit} must run with a Zenoh config"
    _deployed_config(config)
    if argv[0] != "router":
        assert params["connect"] and all(e.startswith("tls/") for e in params["connect"])
        assert params["namespace"]


@pytest.mark.parametrize("unit", sorted(UNITS))
def test_unit_restarts_and_reads_the_environment_file(unit: str) -> None:
    service = _unit(unit)["Service"]
    assert service["EnvironmentFile"] == ["/etc/bpicert/bpicert.env"]
    assert service["Restart"][0] in {"on-failure", "always"}
    assert service["User"] == ["bpicert"]
    assert _unit(unit)["Install"]["WantedBy"] == ["multi-user.target"]


def test_stateful_units_write_where_their_flags_point() -> None:
    env = _env_file()
    for unit, flag in (
        ("bpicert-coordinator.service", "state_dir"),
        ("bpicert-aggregator.service", "out"),
    ):
        params = parse_cli(_exec_argv(unit))
        # ProtectSystem=strict: only the StateDirectory (/var/lib/bpicert) is writable
        assert _unit(unit)["Service"]["StateDirectory"] == ["bpicert"]
        assert PurePosixPath(params[flag]).is_relative_to("/var/lib/bpicert"), params[flag]
    assert env["BPICERT_STATE"] != env["BPICERT_CERTIFICATES"]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_verify_is_clean(tmp_path: Path) -> None:
    # verify needs the binary to exist: point the copies at this venv's bpicert
    exe = str(Path(sys.executable).with_name("bpicert"))
    names = []
    for unit in UNITS:
        text = (SYSTEMD / unit).read_text().replace("/opt/bpicert/venv/bin/bpicert", exe)
        name = unit.replace("@.service", "@1.service")
        (tmp_path / name).write_text(text)
        names.append(f"./{name}")
    out = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", *names],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
    )
    complaints = [
        line
        for line in (out.stdout + out.stderr).splitlines()
        if str(tmp_path) in line or any(n[2:] in line for n in names)
    ]
    assert out.returncode == 0 and complaints == [], out.stdout + out.stderr


# ---------------------------------------------------------------------------------------------
# Docker image

DOCKERFILE = DEPLOY / "docker" / "Dockerfile"


def _dockerfile() -> list[tuple[str, str]]:
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            instr, _, rest = line.partition(" ")
            out.append((instr.upper(), rest.strip()))
    return out


def test_dockerfile_builds_bpicert_on_python_311_slim() -> None:
    instr = _dockerfile()
    assert instr[0] == ("FROM", "python:3.11-slim")
    assert any(i == "RUN" and "pip install ." in r for i, r in instr)
    (entry,) = [r for i, r in instr if i == "ENTRYPOINT"]
    assert json.loads(entry) == ["bpicert"]
    user = [r for i, r in instr if i == "USER"]
    assert user and user[-1] != "root"
    for i, r in instr:
        if i == "COPY":
            *sources, _dest = r.split()
            for src in sources:
                assert (ROOT / src).exists(), f"COPY {src}: not in the repository"


# ---------------------------------------------------------------------------------------------
# compose

COMPOSE = DEPLOY / "compose" / "compose.yaml"


def _compose() -> dict[str, Any]:
    return yaml.safe_load(COMPOSE.read_text())


def _mounts(volumes: list[str]) -> dict[str, str]:
    """container path -> source, for short-syntax compose volumes."""
    out = {}
    for v in volumes:
        source, target = v.split(":")[:2]
        out[target] = source
    return out


def test_compose_runs_every_daemon_from_one_image() -> None:
    services = _compose()["services"]
    assert set(services) == set(DAEMONS)
    assert len({s["image"] for s in services.values()}) == 1
    assert services["worker"]["deploy"]["replicas"] >= 1
    assert "7447:7447" in services["router"]["ports"]


@pytest.mark.parametrize("daemon", DAEMONS)
def test_compose_commands_parse_and_mount_what_their_config_reads(daemon: str) -> None:
    compose = _compose()
    svc = compose["services"][daemon]
    assert svc["command"][0] == daemon
    params = parse_cli([str(a) for a in svc["command"]])
    mounts = _mounts(svc["volumes"])
    config = params["config_file"]
    assert config in mounts, f"{daemon}: {config} is not mounted"
    assert PurePosixPath(mounts[config]).name == PurePosixPath(config).name
    for needed in _files_read_by(_deployed_config(config)):
        assert needed in mounts, f"{daemon}: its config reads {needed}, not mounted"
    if daemon != "router":
        assert params["connect"] == ("tls/router:7447",)
    for flag in ("state_dir", "out"):
        if params.get(flag):
            source = mounts[params[flag]]
            assert source in compose["volumes"], f"{daemon}: {flag} must be a named volume"


# ---------------------------------------------------------------------------------------------
# Kubernetes

K8S = DEPLOY / "k8s"


def _manifests() -> list[dict[str, Any]]:
    docs = []
    for path in sorted(K8S.glob("*.yaml")):
        if path.name != "kustomization.yaml":
            docs += [d for d in yaml.safe_load_all(path.read_text()) if d]
    return docs


def _by(kind: str, name: str) -> dict[str, Any]:
    (doc,) = [d for d in _manifests() if d["kind"] == kind and d["metadata"]["name"] == name]
    return doc


def test_k8s_has_the_expected_workloads() -> None:
    kinds = {(d["kind"], d["metadata"]["name"]) for d in _manifests()}
    assert {
        ("Deployment", "bpicert-router"),
        ("Service", "bpicert-router"),
        ("StatefulSet", "bpicert-coordinator"),
        ("StatefulSet", "bpicert-aggregator"),
        ("Deployment", "bpicert-worker"),
    } <= kinds
    assert _by("Deployment", "bpicert-worker")["spec"]["replicas"] >= 1
    for name in ("bpicert-coordinator", "bpicert-aggregator"):
        # one ledger, one certificate writer
        assert _by("StatefulSet", name)["spec"]["replicas"] == 1


def test_kustomization_lists_every_manifest_and_generates_the_mounted_secrets() -> None:
    kust = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    assert set(kust["resources"]) == {p.name for p in K8S.glob("*.yaml")} - {"kustomization.yaml"}
    generated = {
        g["name"]: {PurePosixPath(f).name for f in g["files"]} for g in kust["secretGenerator"]
    }
    for doc in _manifests():
        for vol in doc.get("spec", {}).get("template", {}).get("spec", {}).get("volumes", []):
            if "secret" in vol:
                keys = {item["key"] for item in vol["secret"]["items"]}
                assert keys <= generated[vol["secret"]["secretName"]], vol


def _pod(doc: dict[str, Any]) -> dict[str, Any]:
    return doc["spec"]["template"]["spec"]


@pytest.mark.parametrize(
    "kind,name",
    [
        ("Deployment", "bpicert-router"),
        ("StatefulSet", "bpicert-coordinator"),
        ("StatefulSet", "bpicert-aggregator"),
        ("Deployment", "bpicert-worker"),
    ],
)
def test_k8s_containers_parse_and_mount_what_their_config_reads(kind: str, name: str) -> None:
    doc = _by(kind, name)
    pod = _pod(doc)
    (container,) = pod["containers"]
    assert container["image"] == _compose()["services"]["worker"]["image"]
    params = parse_cli([str(a) for a in container["args"]])
    # the files the pod sees: secret items under their volume's mount path
    volumes = {v["name"]: v for v in pod.get("volumes", [])}
    visible: set[str] = set()
    claims = {t["metadata"]["name"] for t in doc["spec"].get("volumeClaimTemplates", [])}
    mounted_claims = {}
    for mount in container["volumeMounts"]:
        vol = volumes.get(mount["name"])
        if vol is not None and "secret" in vol:
            for item in vol["secret"]["items"]:
                visible.add(str(PurePosixPath(mount["mountPath"]) / item["path"]))
        elif mount["name"] in claims:
            mounted_claims[mount["mountPath"]] = mount["name"]
    config = params["config_file"]
    assert config in visible
    for needed in _files_read_by(_deployed_config(config)):
        assert needed in visible, f"{name}: its config reads {needed}, not mounted"
    for flag in ("state_dir", "out"):
        if params.get(flag):
            assert params[flag] in mounted_claims, f"{name}: {flag} must be on a PVC"
    if container["args"][0] != "router":
        service = _by("Service", "bpicert-router")
        ports = {p["port"] for p in service["spec"]["ports"]}
        (endpoint,) = params["connect"]
        host, port = endpoint.removeprefix("tls/").rsplit(":", 1)
        assert host == "bpicert-router" and int(port) in ports


# ---------------------------------------------------------------------------------------------
# the documentation's command lines


def _readme_commands() -> list[list[str]]:
    text = (DEPLOY / "README.md").read_text()
    cmds = []
    for block in re.findall(r"```sh\n(.*?)```", text, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            argv = shlex.split(line, comments=True)
            if argv and PurePosixPath(argv[0]).name == "bpicert" and "…" not in line:
                cmds.append(argv[1:])
    return cmds


def test_readme_bpicert_commands_parse_with_the_real_cli() -> None:
    cmds = _readme_commands()
    assert {c[0] for c in cmds} >= {"router", "coordinator", "aggregator", "worker", "submit"}
    for argv in cmds:
        params = parse_cli(argv)
        config = params.get("config_file")
        if config and config.startswith("/etc/bpicert/zenoh/"):
            _deployed_config(config)
        elif config:
            assert PurePosixPath(config).name in {p.name for p in ZDIR.glob("*.json5")}, config
