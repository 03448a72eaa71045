"""``bpicert report --html`` opened from disk in headless Chromium (tests/conftest.py ``page``).

The certificate is made by the real pipeline in-process (LFM and HFM, BPI and PI, 2 × 2
cells, 8 samples per cell: about 6 s). What the page shows is checked against the
certificate's Parquet files read with pyarrow here, with the field-unit factors written
out in this file (ft = 0.3048 m), not taken from the code under test.
"""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest

from bpicert.services.cli import main

SPEC = """
name = "htmltest"
seed = 7
fidelity = ["lfm", "hfm"]
controller = ["bpi", "pi"]

[tool]
kdls = "8 deg/100ft"

[gains]
kpi = 8.594367
kii = 0.5729578
kpa = 7.448451
kia = 0.5729578
saturate = true

[scenario]
inc0 = "45 deg"
azi0 = "30 deg"
step_inc = "0.015 rad"
step_azi = "0.015 rad"
horizon = "400 min"

# the rotating neutral phase, under which the HFM disagrees with the LFM in several cells
[hfm]
neutral = "rotate"

[envelope]
rop = { uniform = ["100 ft/h", "300 ft/h"] }
delay = { uniform = ["0 min", "12 min"] }

[regions]
rop = 2
delay = 2

[criteria]
settle_band = 0.2
settle_within = "350 min"
max_overshoot = 0.9
max_abs_err = "0.1 rad"

[certify]
epsilon = 0.3
delta = 0.3
samples_per_cell = 8
chunk = 8

[lmi]
notions = ["quadratic-polytope", "delay-margin"]
"""

#: field units written out independently: rop is stored in m/min and shown in ft/h
TO_FIELD = {"rop": 60.0 / 0.3048, "delay": 1.0}
COLUMNS = {"rop": "rop_m_per_min", "delay": "delay_min"}
NOTIONS = ("quadratic-polytope", "delay-margin")


@pytest.fixture(scope="module")
def cert(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from bpicert.shared.mc.pipeline import parse_spec, run_local, write_certificate

    out = tmp_path_factory.mktemp("cert") / "htmltest"
    return write_certificate(run_local(parse_spec(SPEC)), out, job_id="htmltest-0000000a-00000b")


@pytest.fixture(scope="module")
def report(cert: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("html")
    assert main(["report", str(cert), "--html", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["report.html"]
    return out / "report.html"


def regions(cert: Path) -> Any:
    return pq.read_table(cert / "regions.parquet").to_pandas()


def embedded(path: Path) -> dict[str, Any]:
    text = path.read_text(encoding="utf-8")
    m = re.search(r"<script type='application/json' id='bpicert-data'>(.*?)</script>", text, re.S)
    assert m is not None
    return json.loads(m.group(1).replace("<\\/", "</"))


def numbers(text: str) -> list[float]:
    return [float(x) for x in re.findall(r"-?\d+(?:\.\d+)?(?:e[-+]?\d+)?", text)]


def tip_rows(page: Any) -> tuple[str, dict[str, str]]:
    tip = page.locator("#tip")
    title = tip.locator(".tip-title").inner_text()
    rows = {}
    for tr in tip.locator("tr").all():
        rows[tr.get_attribute("data-k")] = tr.locator("td").inner_text()
    return title, rows


def open_report(page: Any, path: Path) -> list[str]:
    """Open from disk with every other request refused; return what was refused."""
    refused: list[str] = []

    def route(r: Any) -> None:
        if r.request.url == path.as_uri():
            r.continue_()
        else:
            refused.append(r.request.url)
            r.abort()

    page.route("**/*", route)
    page.goto(path.as_uri())
    page.wait_for_selector("body[data-ready='1']", timeout=10_000)
    return refused


def test_the_report_is_one_file_with_nothing_to_fetch(report: Path) -> None:
    text = report.read_text(encoding="utf-8")
    links = re.findall(r"\b(?:src|href)\s*=\s*['\"]([^'\"]*)", text)
    assert all(x.startswith(("data:", "#")) for x in links), links
    assert "<script src" not in text and "@import" not in text


def test_hovering_every_cell_shows_the_numbers_of_regions_parquet(
    report: Path, cert: Path, page: Any
) -> None:
    p = page.page
    refused = open_report(p, report)
    reg = regions(cert)
    rects = p.locator("[data-panel] rect.cell")
    assert rects.count() == len(reg) == 16
    seen = set()
    for i in range(rects.count()):
        rects.nth(i).hover()
        title, rows = tip_rows(p)
        m = re.fullmatch(r"cell (\d+) · (\w+) × (\w+)", title)
        assert m, title
        cell, fid, ctrl = int(m.group(1)), m.group(2).lower(), m.group(3).lower()
        (row,) = reg[
            (reg.cell == cell) & (reg.fidelity == fid) & (reg.controller == ctrl)
        ].itertuples()
        seen.add((cell, fid, ctrl))
        for axis in ("rop", "delay"):
            lo, hi = numbers(rows[axis])
            want = [getattr(row, f"{COLUMNS[axis]}_{s}") * TO_FIELD[axis] for s in ("lo", "hi")]
            assert [lo, hi] == pytest.approx(want, rel=1e-5), (axis, rows[axis])
        assert rows["rop"].endswith("ft/h") and rows["delay"].endswith("min")
        assert int(rows["n"]) == row.n and int(rows["failures"]) == row.failures
        lo, hi, level = numbers(rows["rate"])
        assert [lo, hi] == pytest.approx([row.fail_rate_lo, row.fail_rate_hi], rel=1e-5, abs=1e-12)
        assert level == pytest.approx(100 * row.ci_level, rel=1e-3)
        assert rows["verdict"] == row.verdict
        for notion in NOTIONS:
            ok = getattr(row, f"lmi_{notion.replace('-', '_')}_certified")
            shown = rows[f"lmi-{notion}"]
            assert shown.startswith("certified" if ok else "not certified"), (notion, shown)
        assert rows["lmi"] == ("yes" if row.lmi_certified else "no")
    assert len(seen) == 16
    assert page.errors == [] and refused == []
    p.evaluate("window.scrollTo(0, 0)")
    p.locator("[data-panel='lfm/bpi'] rect.cell").nth(1).hover()
    page.screenshot("report-hover")


def test_clicking_a_cell_shows_its_worst_counterexample(
    report: Path, cert: Path, page: Any
) -> None:
    p = page.page
    open_report(p, report)
    reg = regions(cert)
    bad = reg[(reg.fidelity == "lfm") & (reg.failures > 0)]
    assert len(bad), "the job was chosen to have LFM counterexamples"
    row = bad.iloc[0]
    panel = p.locator(f"[data-panel='lfm/{row.controller}']")
    rects = panel.locator("rect.cell")
    for i in range(rects.count()):
        rects.nth(i).hover()
        if tip_rows(p)[0].startswith(f"cell {row.cell} "):
            rects.nth(i).click()
            break
    detail = p.locator("#detail")
    assert f"sample {int(row.worst_sample)}," in detail.inner_text()
    assert f"failed {row.worst_failed_criterion}" in detail.inner_text()
    params = {
        tr.get_attribute("data-k"): tr.locator("td").inner_text()
        for tr in detail.locator("tr").all()
    }
    assert numbers(params["rop"])[0] == pytest.approx(
        row.worst_rop_m_per_min * TO_FIELD["rop"], rel=1e-5
    )
    assert numbers(params["delay"])[0] == pytest.approx(row.worst_delay_min, rel=1e-5)
    paths = {k: detail.locator(f"svg[data-series={k}] path.series") for k in ("inc", "azi")}
    assert all(v.count() == 1 for v in paths.values())
    assert page.errors == []
    page.screenshot("report-worst", full_page=True)


def test_every_embedded_worst_trajectory_shows_its_failure(report: Path, cert: Path) -> None:
    """A re-simulated counterexample that failed settle_within must be outside the settle
    band somewhere after settle_within (band = 0.2 × 0.015 rad, checked in degrees here)."""
    import math

    data = embedded(report)
    band = 0.2 * math.degrees(0.015)
    checked = 0
    for panel in data["panels"]:
        for c in panel["cells"]:
            if "worst" not in c or c["worst"]["criterion"] != "settle_within":
                continue
            s = panel["trajectories"][c["key"]]
            t = s.get("t", panel["t"])
            late = [
                max(abs(a or 0.0), abs(b or 0.0))
                for ti, a, b in zip(t, s["inc"], s["azi"], strict=True)
                if ti >= 350.0
            ]
            assert late and max(late) > band, (panel["fidelity"], panel["controller"], c["cell"])
            checked += 1
    assert checked >= 4


def test_the_disagreement_section_lists_the_cells_whose_verdicts_differ(
    report: Path, cert: Path, page: Any
) -> None:
    p = page.page
    open_report(p, report)
    reg = regions(cert)
    for ctrl in ("bpi", "pi"):
        v = {
            fid: dict(zip(g.cell, g.verdict, strict=True))
            for fid, g in reg[reg.controller == ctrl].groupby("fidelity")
        }
        differ = sorted(c for c in v["lfm"] if v["lfm"][c] != v["hfm"][c])
        assert differ, "the job was chosen so that the fidelities disagree"
        heading = p.locator(f"#disagreement h3[data-ctrl={ctrl}]")
        assert heading.inner_text().startswith(f"{ctrl.upper()}: {len(differ)} disagreement")
        assert p.locator(f"[data-disagree={ctrl}] rect.cell").count() == len(differ)
    assert page.errors == []


def test_cells_of_any_size_are_drawn_from_their_bounds(
    cert: Path, tmp_path: Path, page: Any
) -> None:
    """Refinement (level/leaf/parent): only leaves are drawn, each at its own bounds."""
    from bpicert.shared.mc.certificate import read_certificate
    from bpicert.shared.report.html import write_html_report

    data = read_certificate(cert)
    reg = data.regions_df.copy()
    reg["level"], reg["leaf"], reg["parent"] = 0, True, None
    sel = (reg.cell == 0) & (reg.fidelity == "lfm") & (reg.controller == "bpi")
    parent = reg[sel].iloc[0]
    reg.loc[sel, "leaf"] = False
    children = []
    r0, r1 = parent.rop_m_per_min_lo, parent.rop_m_per_min_hi
    d0, d1 = parent.delay_min_lo, parent.delay_min_hi
    for i, (a, b) in enumerate([(r0, (r0 + r1) / 2), ((r0 + r1) / 2, r1)]):
        for j, (c, d) in enumerate([(d0, (d0 + d1) / 2), ((d0 + d1) / 2, d1)]):
            child = parent.copy()
            child["cell"] = 100 + 2 * i + j
            child["rop_m_per_min_lo"], child["rop_m_per_min_hi"] = a, b
            child["delay_min_lo"], child["delay_min_hi"] = c, d
            child["level"], child["leaf"], child["parent"] = 1, True, 0
            children.append(child)
    import pandas as pd
    import pyarrow as pa

    refined = pd.concat([reg, pd.DataFrame(children)], ignore_index=True)
    table = pa.Table.from_pandas(refined, preserve_index=False)
    path = write_html_report(dataclasses.replace(data, regions=table), tmp_path / "refined")
    p = page.page
    open_report(p, path)
    rects = p.locator("[data-panel='lfm/bpi'] rect.cell")
    assert rects.count() == 3 + 4
    boxes = {}
    for i in range(rects.count()):
        rects.nth(i).hover()
        title, rows = tip_rows(p)
        cell = int(title.split()[1])
        boxes[cell] = rects.nth(i).bounding_box()
        if cell >= 100:
            assert rows["level"] == "1"
            want = children[cell - 100]
            lo, hi = numbers(rows["rop"])
            assert [lo, hi] == pytest.approx(
                [want.rop_m_per_min_lo * TO_FIELD["rop"], want.rop_m_per_min_hi * TO_FIELD["rop"]],
                rel=1e-5,
            )
    # on screen: a child is half a level-0 cell wide and high, and the four tile its parent
    full = boxes[1]
    for c in range(100, 104):
        assert boxes[c]["width"] == pytest.approx(full["width"] / 2, abs=1.5)
        assert boxes[c]["height"] == pytest.approx(full["height"] / 2, abs=1.5)
    # cell 0 (low rop, low delay) lies right below cell 1 (low rop, high delay); boxes
    # include the white cell border, so neighbours overlap by about one stroke (≤ 3 px)
    kids = [boxes[c] for c in range(100, 104)]
    right = full["x"] + full["width"]
    assert min(b["x"] for b in kids) == pytest.approx(full["x"], abs=3)
    assert max(b["x"] + b["width"] for b in kids) == pytest.approx(right, abs=3)
    assert min(b["y"] for b in kids) == pytest.approx(full["y"] + full["height"], abs=3)
    assert page.errors == []
    page.screenshot("report-refined")


def test_report_without_html_loads_none_of_the_html_code(cert: Path) -> None:
    code = (
        "import sys; from bpicert.services.cli import main;"
        f"rc = main(['report', {str(cert)!r}, '--no-figures']);"
        "print(rc, 'bpicert.shared.report.html' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split()[-2:] == ["0", "False"], out.stdout[-500:]


def test_html_of_a_missing_certificate_is_one_line_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    assert main(["report", str(tmp_path / "absent"), "--html", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: certificate")
    assert not out.exists()


def test_the_lmi_outline_is_the_boundary_of_the_union_of_cells(report: Path, page: Any) -> None:
    """BP.outline (the page's code) on boxes whose union boundary is known by hand."""
    p = page.page
    open_report(p, report)

    def outline(boxes: list[list[float]]) -> list[tuple[str, float, float, float, float]]:
        segs = p.evaluate("(b) => BP.outline(b)", boxes)
        return sorted((s["side"], s["x0"], s["y0"], s["x1"], s["y1"]) for s in segs)

    # two unit squares side by side: no edge at x = 1
    assert outline([[0, 1, 0, 1], [1, 2, 0, 1]]) == sorted(
        [
            ("left", 0, 0, 0, 1),
            ("bottom", 0, 0, 1, 0),
            ("top", 0, 1, 1, 1),
            ("right", 2, 0, 2, 1),
            ("bottom", 1, 0, 2, 0),
            ("top", 1, 1, 2, 1),
        ]
    )
    # a tall cell beside a short one: only the upper half of x = 1 is boundary
    segs = outline([[0, 1, 0, 2], [1, 2, 0, 1]])
    at_x1 = [s for s in segs if s[0] in ("left", "right") and s[1] == 1]
    assert at_x1 == [("right", 1, 1, 1, 2)]
    # a big cell beside two refined halves: nothing at x = 2, and the halves' shared
    # edge at y = 1 is interior
    segs = outline([[0, 2, 0, 2], [2, 3, 0, 1], [2, 3, 1, 2]])
    assert not [s for s in segs if s[1] == 2 and s[3] == 2]
    assert not [s for s in segs if s[0] in ("top", "bottom") and s[2] == 1]
    assert page.errors == []


def test_a_report_embeds_at_most_the_most_severe_trajectories(
    cert: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, page: Any
) -> None:
    import bpicert.shared.report.html as html_mod
    from bpicert.shared.mc.certificate import read_certificate

    monkeypatch.setattr(html_mod, "MAX_TRAJECTORIES", 1)
    data = read_certificate(cert)
    path = html_mod.write_html_report(data, tmp_path / "capped")
    payload = embedded(path)
    reg = regions(cert)
    for panel in payload["panels"]:
        rows = reg[(reg.fidelity == panel["fidelity"]) & (reg.controller == panel["controller"])]
        assert len(panel["trajectories"]) == min(1, int(rows.worst_sample.notna().sum()))
        if panel["trajectories"]:
            (key,) = panel["trajectories"]
            (kept,) = [c for c in panel["cells"] if c["key"] == key]
            sev = rows.worst_limit_ratio.astype(float)
            assert kept["worst"]["limit_ratio"] in (None, sev.max())  # None: inf (diverged)
    # a cell whose trajectory was left out says so when clicked
    p = page.page
    open_report(p, path)
    hfm = payload["panels"][2]
    left_out = [c for c in hfm["cells"] if "worst" in c and c["key"] not in hfm["trajectories"]]
    assert left_out
    rects = p.locator("[data-panel='hfm/bpi'] rect.cell")
    for i in range(rects.count()):
        rects.nth(i).hover()
        if tip_rows(p)[0].startswith(f"cell {left_out[0]['cell']} "):
            rects.nth(i).click()
            break
    assert p.locator("#not-embedded").count() == 1
    assert page.errors == []
