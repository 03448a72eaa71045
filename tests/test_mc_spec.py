"""Job spec validation: every bad input names its field, value and what is allowed."""

from __future__ import annotations

import math

import pytest

from bpicert.shared.errors import SpecError, SpecErrors
from bpicert.shared.mc.pipeline import load_spec, parse_spec

BASE = """
name = "t"
seed = 3
fidelity = "lfm"
controller = ["bpi", "pi"]

[tool]
kdls = "8 deg/100ft"

[gains]
kpa = 0.13

[scenario]
inc0 = "30 deg"
step_inc = "0.015 rad"
horizon = "400 min"

[envelope]
rop = { uniform = ["50 ft/h", "300 ft/h"] }
drop = { normal = { mean = "0.5 deg/100ft", sd = "0.2 deg/100ft", lo = "0 deg/100ft", \
hi = "1 deg/100ft" } }
delay = { log_uniform = ["1 min", "8 min"] }

[regions]
rop = 2
delay = 3

[certify]
epsilon = 0.05
delta = 1e-2
"""


def _with(section: str, line: str, text: str = BASE) -> str:
    """Insert ``line`` at the top of ``[section]`` (or the top level for "")."""
    if not section:
        return line + "\n" + text
    head = f"[{section}]\n"
    assert head in text
    return text.replace(head, head + line + "\n", 1)


#: BASE with the delay derived from the sensor offset instead of sampled
DERIVED_DELAY = BASE.replace('delay = { log_uniform = ["1 min", "8 min"] }\n', "").replace(
    "rop = 2\ndelay = 3\n", "rop = 2\n"
)


def _errors(text: str, **kw: object) -> list[SpecError]:
    with pytest.raises(SpecErrors) as info:
        parse_spec(text, **kw)  # type: ignore[arg-type]
    return info.value.errors


def test_valid_spec_in_internal_units() -> None:
    spec = parse_spec(BASE)
    assert spec.name == "t" and spec.seed == 3 and spec.text == BASE
    assert spec.fidelity == ("lfm",) and spec.controller == ("bpi", "pi")
    assert spec.envelope["rop"].lo == pytest.approx(50 * 0.3048 / 60)
    assert spec.envelope["rop"].hi == pytest.approx(300 * 0.3048 / 60)
    assert spec.envelope["delay"].kind == "log_uniform"
    assert spec.nominal["kdls"] == pytest.approx(8 * math.pi / 180 / 30.48)
    assert spec.nominal["inc0"] == pytest.approx(math.pi / 6)
    assert spec.regions == (("rop", 2), ("delay", 3))
    # δ_cell = 1e-2 / (2 maps × 6 cells); N ≥ ln(1200)/ln(1/0.95) = 138.2
    assert spec.samples_per_cell == 139
    assert spec.delta_cell == pytest.approx(1e-2 / 12)
    import hashlib

    assert spec.sha256 == hashlib.sha256(BASE.encode()).hexdigest()


def test_samples_per_cell_override_and_derivation() -> None:
    # one map, one cell: ε = 0.05, δ = 1e-2 needs ln(100)/ln(1/0.95) = 89.8 → 90
    one_cell = BASE.replace("rop = 2\ndelay = 3\n", "").replace(
        'controller = ["bpi", "pi"]', 'controller = "bpi"'
    )
    assert parse_spec(one_cell).samples_per_cell == 90
    # δ is spread over both controllers' maps too: ln(200)/ln(1/0.95) = 103.3
    assert parse_spec(BASE.replace("rop = 2\ndelay = 3\n", "")).samples_per_cell == 104
    strict = one_cell.replace("epsilon = 0.05\ndelta = 1e-2", "epsilon = 0.01\ndelta = 1e-6")
    assert parse_spec(strict).samples_per_cell == 1375
    assert parse_spec(_with("certify", "samples_per_cell = 7")).samples_per_cell == 7


CASES = [
    ("unknown key", _with("tool", "colour = 1"), "tool.colour", "unknown key"),
    ("unknown top key", _with("", "sed = 1"), "sed", "unknown key"),
    (
        "missing unit",
        BASE.replace('kdls = "8 deg/100ft"', 'kdls = "8"'),
        "tool.kdls",
        "unit is required",
    ),
    ("bare number", BASE.replace('kdls = "8 deg/100ft"', "kdls = 8"), "tool.kdls", "quoted string"),
    (
        "wrong dimension",
        _with("tool", 'sensor_offset = "5 min"', DERIVED_DELAY),
        "tool.sensor_offset",
        "wrong dimension",
    ),
    (
        "both delay sources",
        _with("tool", 'sensor_offset = "14.997 ft"'),
        "envelope.delay",
        "not both",
    ),
    ("negative gain", _with("gains", "kii = -0.1"), "gains.kii", "≥ 0"),
    (
        "uncontrolled channel",
        _with("gains", "kpi = 0\nkii = 0"),
        "gains.kpi",
        "not controlled",
    ),
    (
        "negative rop",
        BASE.replace('["50 ft/h", "300 ft/h"]', '["-10 ft/h", "300 ft/h"]'),
        "envelope.rop",
        "positive",
    ),
    ("negative nominal rop", _with("tool", 'rop = "-5 ft/h"'), "tool.rop", "positive"),
    ("nan gain", BASE.replace("kpa = 0.13", "kpa = nan"), "gains.kpa", "finite"),
    ("nan epsilon", BASE.replace("epsilon = 0.05", "epsilon = nan"), "certify.epsilon", "finite"),
    (
        "inclination below 5 deg",
        BASE.replace('inc0 = "30 deg"', 'inc0 = "4 deg"'),
        "scenario.inc0",
        "5 deg",
    ),
    (
        "step reaches below 5 deg",
        BASE.replace('inc0 = "30 deg"', 'inc0 = "5.5 deg"').replace('"0.015 rad"', '"-1 deg"'),
        "scenario.inc0",
        "5 deg",
    ),
    (
        "envelope inclination below 5 deg",
        _with("envelope", 'inc0 = { uniform = ["3 deg", "30 deg"] }'),
        "envelope.inc0",
        "5 deg",
    ),
    (
        "empty envelope",
        BASE.replace('["50 ft/h", "300 ft/h"]', '["300 ft/h", "50 ft/h"]'),
        "envelope.rop",
        "empty range",
    ),
    ("region axis not in envelope", _with("regions", "turn = 3"), "regions.turn", "[envelope]"),
    (
        "region axis fixed",
        _with("envelope", 'turn = { fixed = "0.5 deg/100ft" }').replace(
            "[regions]\n", "[regions]\nturn = 2\n"
        ),
        "regions.turn",
        "range",
    ),
    (
        "unknown distribution",
        _with("envelope", "kdls = { gamma = [1, 2] }"),
        "envelope.kdls",
        "unknown distribution",
    ),
    (
        "unknown fidelity",
        BASE.replace('fidelity = "lfm"', 'fidelity = "cfd"'),
        "fidelity",
        "allowed",
    ),
    (
        "unknown notion",
        _with("lmi", 'notions = ["quadratic"]', BASE + "\n[lmi]\n"),
        "lmi.notions",
        "allowed",
    ),
    ("bad toml", BASE + "\n[[[", "spec", "TOML"),
]


@pytest.mark.parametrize(("what", "text", "field", "words"), CASES, ids=[c[0] for c in CASES])
def test_bad_input_names_field_value_and_allowed(
    what: str, text: str, field: str, words: str
) -> None:
    errors = _errors(text)
    assert [e.field for e in errors] == [field], [str(e) for e in errors]
    err = errors[0]
    assert words in str(err)
    line = str(err)
    assert "\n" not in line and line.startswith(f"{field}: got ")
    assert err.allowed  # something the user can act on


def test_more_work_than_configured_maximum() -> None:
    spec = parse_spec(BASE)
    assert parse_spec(BASE, max_work=spec.work()).name == "t"
    errors = _errors(BASE, max_work=spec.work() / 2)
    assert [e.field for e in errors] == ["certify.epsilon"]
    assert "at most" in str(errors[0])
    errors = _errors(_with("certify", "samples_per_cell = 1000"), max_work=1e5)
    assert [e.field for e in errors] == ["certify.samples_per_cell"]


def test_all_problems_reported_at_once() -> None:
    text = (
        BASE.replace('kdls = "8 deg/100ft"', 'kdls = "8"')
        .replace("kpa = 0.13", "kpa = nan")
        .replace('inc0 = "30 deg"', 'inc0 = "2 deg"')
        .replace("seed = 3", 'seed = "three"')
    )
    text = _with("regions", "turn = 3", _with("tool", "colour = 1", text))
    fields = {e.field for e in _errors(text)}
    assert fields == {
        "seed",
        "tool.colour",
        "tool.kdls",
        "gains.kpa",
        "scenario.inc0",
        "regions.turn",
    }


def test_load_spec_missing_file(tmp_path) -> None:
    with pytest.raises(SpecErrors) as info:
        load_spec(tmp_path / "nope.toml")
    assert info.value.errors[0].field == "spec"


def test_jobs_directory_specs_parse() -> None:
    from pathlib import Path

    jobs = sorted((Path(__file__).parent.parent / "jobs").glob("*.toml"))
    assert jobs, "jobs/*.toml missing"
    for path in jobs:
        spec = load_spec(path)
        assert spec.name == path.stem


def test_a_zero_gain_is_a_p_only_or_i_only_channel() -> None:
    assert parse_spec(_with("gains", "kii = 0")).nominal["kii"] == 0.0  # P-only inclination
    assert (
        parse_spec(_with("gains", "kpa = 0\nkia = 0.5").replace("kpa = 0.13\n", "")).nominal["kpa"]
        == 0.0
    )  # I-only azimuth
