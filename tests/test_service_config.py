"""Flags and config files become a zenoh.Config: the role's mode and scouting-off always
win; every config shipped in deploy/zenoh/ loads; bad flags are field-naming errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bpicert.services.config import Settings, make_config
from bpicert.shared.errors import SpecError

DEPLOY = Path(__file__).resolve().parent.parent / "deploy" / "zenoh"


def test_flags_to_config() -> None:
    s = Settings(connect=("tcp/127.0.0.1:7000", "tcp/127.0.0.1:7001"), namespace="ci-1")
    conf = make_config(s)
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("connect/endpoints")) == list(s.connect)
    assert s.keys.lease == "bpicert/ci-1/coord/lease"
    assert Settings.from_json(s.to_json()) == s


@pytest.mark.parametrize("path", sorted(DEPLOY.glob("*.json5")), ids=lambda p: p.name)
def test_deploy_configs_load(path: Path) -> None:
    mode = "router" if path.name.startswith("router") else "client"
    conf = make_config(Settings(config_file=path), mode=mode)
    assert json.loads(conf.get_json("mode")) == mode
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"connect": ("127.0.0.1:7447",)}, "--connect"),
        ({"listen": ("carrier-pigeon/x",)}, "--listen"),
        ({"namespace": "a/b"}, "--namespace"),
        ({"config_file": Path("/nonexistent.json5")}, "--config"),
    ],
)
def test_bad_flags_name_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(SpecError) as exc:
        Settings(**kwargs)
    assert exc.value.field == field


def test_unparsable_config_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(SpecError, match="^--config: "):
        make_config(Settings(config_file=bad))
