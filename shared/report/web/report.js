// bpicert report.html: builds the page from the inline JSON block (docs/report.md §1).
"use strict";
(() => {
  const D = JSON.parse(document.getElementById("bpicert-data").textContent);
  const { h, fmt } = BP;
  const app = document.getElementById("app");
  const J = D.job;
  const up = (s) => String(s).toUpperCase();
  const unit = (a) => (a.unit ? " " + a.unit : "");
  const pct = (x) => fmt(100 * x, 4) + "%";

  h("h1", {}, app, `Certificate report: ${J.name}`);
  h("p", { class: "meta" }, app,
    `job ${J.job_id} · seed ${J.seed} · spec sha256 ${J.sha256.slice(0, 16)}… · bpicert ${J.bpicert} · ` +
    (J.ledger || `ε = ${fmt(J.epsilon)}, δ = ${fmt(J.delta)} over ${J.n_cells} cells (δ_cell = ` +
      `${fmt(J.delta_cell, 3)}, ${J.samples_per_cell} samples per cell, ${J.n_required} needed to certify)`));

  // ---- verdict counts ---------------------------------------------------------------------
  BP.table(app, ["fidelity", "controller", "certified", "violated", "inconclusive", "LMI-certified", "certified cells"],
    D.counts.map((c, i) => [up(c.fidelity), up(c.controller), c.certified, c.violated, c.inconclusive,
      c.lmi_certified, D.extents[i].text]), "grid counts");

  // ---- slices for region axes beyond the first two ----------------------------------------
  const extra = D.axes.slice(2);
  const slice = extra.map(() => null);
  if (extra.length) {
    const bar = h("div", { class: "slices" }, app);
    h("span", {}, bar, "Further region axes (the maps show the cells containing the chosen value): ");
    extra.forEach((a, i) => {
      const pts = new Set();
      for (const p of D.panels) for (const c of p.cells) pts.add((c.b[i + 2][0] + c.b[i + 2][1]) / 2);
      const values = [...pts].sort((x, y) => x - y);
      slice[i] = values[0];
      const sel = h("select", { "data-axis": a.name }, bar);
      h("option", { disabled: "" }, sel, a.name + unit(a));
      for (const v of values) h("option", { value: String(v) }, sel, `${a.name} = ${fmt(v, 4)}${unit(a)}`);
      sel.selectedIndex = 1;
      sel.addEventListener("change", () => { slice[i] = Number(sel.value); drawMaps(); });
    });
  }
  const inSlice = (c) => extra.every((_, i) => c.b[i + 2][0] <= slice[i] && slice[i] <= c.b[i + 2][1]);

  // ---- the maps -----------------------------------------------------------------------------
  const axX = D.axes[0], axY = D.axes[1];
  const box = (b) => [
    b.length > 0 ? b[0][0] : 0, b.length > 0 ? b[0][1] : 1,
    b.length > 1 ? b[1][0] : 0, b.length > 1 ? b[1][1] : 1,
  ];
  const xSpec = axX ? { label: axX.name + (axX.unit ? ` [${axX.unit}]` : ""), lo: axX.lo, hi: axX.hi, log: axX.log }
    : { label: "(no region axis)", lo: 0, hi: 1, log: false };
  const ySpec = axY ? { label: axY.name + (axY.unit ? ` [${axY.unit}]` : ""), lo: axY.lo, hi: axY.hi, log: axY.log } : null;
  const proofNotions = J.notions.filter((n) => !J.not_proof.includes(n));

  function cellRows(p, c) {
    const rows = [];
    D.axes.forEach((a, i) => rows.push([a.name, a.name, `${fmt(c.b[i][0])} – ${fmt(c.b[i][1])}${unit(a)}`]));
    rows.push(["n", "n", String(c.n)]);
    rows.push(["failures", "failures", String(c.k)]);
    rows.push(["rate", "failure rate", `${fmt(c.lo)} – ${fmt(c.hi)} (${pct(c.ci)} Clopper–Pearson)`]);
    rows.push(["epsilon", "ε", fmt(J.epsilon)]);
    rows.push(["verdict", "verdict", c.verdict]);
    for (const l of c.lmi) {
      let v = l.ok === null ? "—" : l.ok ? "certified" : "not certified";
      if (l.ok && l.delay_min !== null) v += ` (delay margin ${fmt(l.delay_min, 4)} min)`;
      else if (l.ok && l.beta_rad !== null) v += ` (β̄ ${fmt(l.beta_rad, 4)} rad)`;
      if (!l.proof) v += " — not a proof";
      rows.push([`lmi-${l.notion}`, `LMI ${l.notion}`, v]);
    }
    if (c.lmi_certified !== null && c.lmi_certified !== undefined) {
      rows.push(["lmi", "LMI-certified", c.lmi_certified ? "yes" : "no"]);
    }
    if (c.level !== undefined) rows.push(["level", "refinement level", String(c.level)]);
    if (c.worst) rows.push(["worst", "worst sample", `#${c.worst.sample} (failed: ${c.worst.criterion}) — click for its trajectory`]);
    return rows;
  }

  const maps = h("div", { class: "panels" }, app);
  const detail = h("section", { id: "detail", class: "detail" }, app);
  h("p", { class: "hint" }, detail, "Click a cell to see its worst counterexample.");

  function showDetail(p, c) {
    detail.replaceChildren();
    h("h2", {}, detail, `${up(p.fidelity)} × ${up(p.controller)}, cell ${c.cell}`);
    if (!c.worst) { h("p", { class: "hint", id: "no-worst" }, detail, `No counterexample in this cell (${c.k} failures of ${c.n}).`); return; }
    const tr = p.trajectories[c.key];
    h("p", {}, detail, `Worst counterexample: sample ${c.worst.sample}, failed ${c.worst.criterion}, ` +
      `largest metric/limit ratio ${fmt(c.worst.limit_ratio, 4)} (re-simulated from its parameters).`);
    const row = h("div", { class: "worst" }, detail);
    const charts = h("div", { class: "charts" }, row);
    if (!tr) {
      h("p", { class: "hint", id: "not-embedded" }, charts,
        `Trajectory not embedded: a report carries the ${J.max_trajectories} most severe counterexamples of each map (docs/report.md §2).`);
    }
    const bandFor = (step) => (step === null ? null : [-Math.abs(J.settle_band * step), Math.abs(J.settle_band * step)]);
    const stepOf = (name) => { const q = c.worst.params.find((x) => x.name === name); return q ? q.value : null; };
    for (const [key, name] of tr ? [["inc", "inclination"], ["azi", "azimuth"]] : []) {
      const t = tr.t || p.t;
      h("div", { class: "chart-title" }, charts, `${name} error [deg] — band ±${fmt(J.settle_band)} × step, settle within ${fmt(J.settle_within_min)} min`);
      BP.lineChart(charts, {
        x: { label: "time [min]" }, y: { label: `${name} error [deg]` },
        series: [{ x: t, y: tr[key], colour: "#d62728" }],
        band: bandFor(stepOf(key === "inc" ? "step_inc" : "step_azi")),
        vline: { x: J.settle_within_min },
        height: 200,
      }).setAttribute("data-series", key);
    }
    const params = h("div", { class: "params" }, row);
    h("h3", {}, params, "Parameters");
    BP.kv(params, c.worst.params.map((q) => [q.name, q.name, q.value === null ? "—" : `${fmt(q.value)}${q.unit ? " " + q.unit : ""}`]));
  }

  function drawMaps() {
    maps.replaceChildren();
    for (const p of D.panels) {
      const card = h("div", { class: "panel", "data-panel": `${p.fidelity}/${p.controller}` }, maps);
      h("h2", {}, card, `${up(p.fidelity)} × ${up(p.controller)}`);
      const cells = p.cells.filter(inSlice);
      const outlines = [];
      proofNotions.forEach((n, index) => {
        const boxes = cells.filter((c) => c.lmi.find((l) => l.notion === n && l.ok)).map((c) => box(c.b));
        outlines.push({ boxes, index, notion: n });
      });
      BP.cellMap(card, {
        x: xSpec, y: ySpec,
        cells: cells.map((c) => ({ ...c, box: box(c.b), fill: BP.COLOURS[c.verdict] || "#ccc", text: `${c.k}/${c.n}` })),
        outlines,
        onEnter: (c, ev) => BP.tip(ev, (el) => {
          h("div", { class: "tip-title" }, el, `cell ${c.cell} · ${up(p.fidelity)} × ${up(p.controller)}`);
          BP.kv(el, cellRows(p, c));
        }),
        onLeave: () => BP.untip(),
        onClick: (c) => showDetail(p, c),
      });
      const legend = h("div", { class: "legend" }, card);
      for (const [v, col] of Object.entries(BP.COLOURS)) {
        const s = h("span", {}, legend);
        h("i", { class: "swatch", style: `background:${col}` }, s);
        s.appendChild(document.createTextNode(v));
      }
      outlines.forEach((o) => {
        const s = h("span", {}, legend);
        const sv = BP.svg("svg", { width: 26, height: 10, class: "dash" }, s);
        BP.svg("line", { x1: 0, y1: 5, x2: 26, y2: 5, stroke: BP.LMI_COLOUR, "stroke-width": 2.2, "stroke-dasharray": BP.DASHES[o.index % BP.DASHES.length] }, sv);
        s.appendChild(document.createTextNode(`LMI-certified (${o.notion})${o.boxes.length ? "" : ": no cell"}`));
      });
    }
  }
  drawMaps();

  // ---- LMI bounds ---------------------------------------------------------------------------
  if (D.lmi.length) {
    h("h2", {}, app, "LMI bounds (per cell: the worst over each notion's corners)");
    BP.table(app, ["notion", "controller", "certified problems", "min β̄ [rad]", "max smallest inclination [deg]", "min delay margin [min]"],
      D.lmi.map((r) => [r.notion + (r.proof ? "" : " (not a proof)"), up(r.controller), `${r.certified}/${r.problems}`,
        fmt(r.beta_max_rad_min, 4), fmt(r.inclination_min_deg_max, 4), fmt(r.delay_max_min_min, 4)]), "grid lmi");
  }

  // ---- HFM vs LFM ---------------------------------------------------------------------------
  if (J.fidelity.includes("hfm") && J.fidelity.includes("lfm")) {
    const sec = h("section", { id: "disagreement" }, app);
    h("h2", {}, sec, "HFM vs LFM: cells where the verdicts differ");
    for (const ctrl of J.controller) {
      const dis = (D.disagreements[ctrl] || []).filter((d) => extra.every((_, i) => d.b[i + 2][0] <= slice[i] && slice[i] <= d.b[i + 2][1]));
      const all = D.disagreements[ctrl] || [];
      h("h3", { "data-ctrl": ctrl }, sec, `${up(ctrl)}: ${all.length} disagreement${all.length === 1 ? "" : "s"}`);
      if (!all.length) continue;
      const card = h("div", { class: "panel small", "data-disagree": ctrl }, sec);
      BP.cellMap(card, {
        x: xSpec, y: ySpec, width: 420, height: 280,
        cells: dis.map((d, i) => ({ key: `d${i}`, box: box(d.b), fill: "#8e44ad", text: `${d.hfm.verdict[0]}/${d.lfm.verdict[0]}` })),
        onEnter: (c, ev) => { const d = dis[Number(c.key.slice(1))]; BP.tip(ev, (el) => BP.kv(el, [
          ["hfm", "HFM", `cell ${d.hfm.cell}: ${d.hfm.verdict} (${d.hfm.k}/${d.hfm.n})`],
          ["lfm", "LFM", `cell ${d.lfm.cell}: ${d.lfm.verdict} (${d.lfm.k}/${d.lfm.n})`],
        ])); },
        onLeave: () => BP.untip(),
      });
      BP.table(sec, [...D.axes.map((a) => a.name + unit(a)), "HFM", "LFM"],
        all.map((d) => [...d.b.map((b) => `${fmt(b[0], 4)} – ${fmt(b[1], 4)}`),
          `${d.hfm.verdict} (${d.hfm.k}/${d.hfm.n})`, `${d.lfm.verdict} (${d.lfm.k}/${d.lfm.n})`]), "grid");
    }
  }

  // ---- the job spec ----------------------------------------------------------------------------
  h("h2", {}, app, "Job spec");
  h("pre", { class: "spec" }, app, J.spec);
  document.body.setAttribute("data-ready", "1");
})();
