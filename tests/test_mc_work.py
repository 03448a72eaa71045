"""The compact plan: groups expand to exactly the unit list, and a unit id is found by
parsing it — never by scanning the plan — whatever the job's size."""

from __future__ import annotations

import pytest

import bpicert.shared.mc.work as work
from bpicert.shared.errors import SpecError
from bpicert.shared.mc.pipeline import parse_spec

SPEC = """
name = "plan"
seed = 3
fidelity = ["lfm", "hfm"]
controller = ["bpi", "pi"]

[envelope]
rop = {{ uniform = ["50 ft/h", "300 ft/h"] }}
delay = {{ uniform = ["0 min", "8 min"] }}

[regions]
rop = 3
delay = 2

[certify]
samples_per_cell = {n}
chunk = {chunk}

[lmi]
notions = ["delay-margin"]
batch = 5
"""


def _spec(n: int, chunk: int):
    return parse_spec(SPEC.format(n=n, chunk=chunk))


@pytest.mark.parametrize(("n", "chunk"), [(12, 5), (12, 12), (7, 1), (0, 3)])
def test_groups_expand_to_the_plan_and_ids_parse_back(n: int, chunk: int) -> None:
    spec = _spec(n, chunk)
    groups = work.plan_groups(spec)
    units = work.plan_units(spec)
    assert [u for g in groups for u in g.units()] == units
    assert sum(g.count for g in groups) == len(units)
    assert sum(g.n_samples for g in groups) == 6 * 2 * 2 * n
    # 6 cells x 2 fidelities x 2 controllers sim groups (none without samples), 1 LMI group
    assert len(groups) == (24 if n else 0) + 1
    for u in units:
        assert work.unit_of(spec, u.unit_id) == u
    # chunk 5 over 12 samples: 5, 5, 2
    if (n, chunk) == (12, 5):
        assert [u.n_samples for u in units[:3]] == [5, 5, 2]


@pytest.mark.parametrize(
    "bad",
    [
        "sim/c000/lfm/bpi/k0",  # not the canonical spelling of k00
        "sim/c000/lfm/bpi/k+1",
        "sim/c0/lfm/bpi/k00",
        "sim/c000/lfm/bpi/k03",  # 12 samples in chunks of 5: k00..k02
        "sim/c006/lfm/bpi/k00",  # 6 cells
        "sim/c-01/lfm/bpi/k00",
        "sim/c000/cfd/bpi/k00",
        "sim/c000/lfm/lqr/k00",
        "sim/c000/lfm/bpi/x00",
        "sim/c000/lfm/bpi",
        "lmi/b00",
        "lmi/b999",
        "lmi/x000",
        "lmi",
        "",
    ],
)
def test_ids_outside_the_plan_are_refused(bad: str) -> None:
    with pytest.raises(SpecError) as info:
        work.unit_of(_spec(12, 5), bad)
    assert info.value.field == "unit_id"


def test_lookup_does_not_expand_the_plan(monkeypatch: pytest.MonkeyPatch) -> None:
    """A million-unit job: the lookup of its last unit must not build the unit list."""
    spec = _spec(50_000, 1)  # 24 groups x 50,000 units + the LMI batches
    groups = work.plan_groups(spec)
    assert sum(g.count for g in groups) > 10**6
    monkeypatch.setattr(work, "plan_units", lambda spec: pytest.fail("plan expanded"))
    last = groups[-2].unit_id(groups[-2].count - 1)
    unit = work.unit_of(spec, last)
    assert (unit.unit_id, unit.start, unit.stop) == (last, 49_999, 50_000)
