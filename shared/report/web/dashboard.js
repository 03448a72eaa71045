// bpicert dashboard page: polls api/state and draws it (docs/report.md §4). Read-only.
"use strict";
(() => {
  const { h, fmt } = BP;
  const app = document.getElementById("app");
  const up = (s) => String(s).toUpperCase();
  let selected = null;
  let failures = 0;

  const head = h("header", {}, app);
  h("h1", {}, head, "bpicert dashboard");
  const status = h("p", { class: "meta", id: "status" }, head, "connecting…");
  h("h2", {}, app, "Jobs");
  const jobsEl = h("div", { id: "jobs" }, app);
  const jobEl = h("section", { id: "job" }, app);
  h("h2", {}, app, "Workers");
  const workersEl = h("div", { id: "workers" }, app);
  h("h2", {}, app, "Activity");
  const logEl = h("div", { id: "log", class: "log" }, app);

  function dur(s) {
    if (s === null || s === undefined || !Number.isFinite(s)) return "—";
    s = Math.max(0, Math.round(s));
    if (s < 60) return `${s} s`;
    if (s < 3600) return `${Math.floor(s / 60)} min ${s % 60} s`;
    return `${Math.floor(s / 3600)} h ${Math.floor((s % 3600) / 60)} min`;
  }
  const clock = (t) => (t ? new Date(t * 1000).toLocaleTimeString() : "—");

  function bar(c, total) {
    const b = h("span", { class: "bar", title: `queued ${c.queued}, leased ${c.leased}, done ${c.done}, failed ${c.failed}` });
    for (const k of ["done", "leased", "failed", "queued"]) {
      const w = total ? (100 * (c[k] || 0)) / total : 0;
      if (w > 0) h("i", { class: k, style: `width:${w}%` }, b);
    }
    return b;
  }

  function renderJobs(S) {
    jobsEl.replaceChildren();
    if (!S.jobs.length) { h("p", { class: "hint" }, jobsEl, "No jobs in the coordinator's ledger."); return; }
    const t = h("table", { class: "grid jobs" }, jobsEl);
    const hr = h("tr", {}, h("thead", {}, t));
    for (const c of ["job", "name", "state", "units", "queued", "leased", "done", "failed", "samples", "samples/s", "ETA", "re-queued", "report"]) h("th", {}, hr, c);
    const tb = h("tbody", {}, t);
    for (const j of S.jobs) {
      const tr = h("tr", { "data-job": j.job_id, class: j.job_id === selected ? "sel" : "" }, tb);
      const a = h("a", { href: "#", "data-select": j.job_id }, h("td", {}, tr), j.job_id);
      a.addEventListener("click", (ev) => { ev.preventDefault(); selected = j.job_id; draw(S); });
      h("td", {}, tr, j.name);
      h("td", { "data-k": "state", class: `state-${j.state}` }, tr, j.state + (j.reason ? `: ${j.reason}` : ""));
      h("td", {}, tr).appendChild(bar(j.counts, j.units_total));
      for (const k of ["queued", "leased", "done", "failed"]) h("td", { "data-k": k }, tr, String(j.counts[k]));
      h("td", { "data-k": "samples" }, tr, `${j.samples_done}/${j.samples_total}`);
      h("td", { "data-k": "rate" }, tr, j.samples_per_s === null ? "—" : fmt(j.samples_per_s, 3));
      h("td", { "data-k": "eta" }, tr, j.state === "running" ? dur(j.eta_s) : "—");
      const rq = j.requeued !== null && j.requeued !== undefined ? String(j.requeued)
        : j.requeued_at_least ? `≥ ${j.requeued_at_least}` : "0";
      h("td", { "data-k": "requeued" }, tr, rq);
      const rc = h("td", { "data-k": "report" }, tr);
      if (j.report) h("a", { href: j.report, target: "_blank" }, rc, "report.html");
      else rc.textContent = j.state === "done" ? "not readable here" : "—";
    }
  }

  function liveMap(parent, j) {
    const cells = j.cells;
    const groups = {};
    for (const c of cells) (groups[`${c.fidelity}/${c.controller}`] ||= []).push(c);
    const panels = h("div", { class: "panels" }, parent);
    for (const [key, cs] of Object.entries(groups)) {
      const card = h("div", { class: "panel", "data-live": key }, panels);
      const [fid, ctrl] = key.split("/");
      h("h3", {}, card, `${up(fid)} × ${up(ctrl)}`);
      const axes = cs[0].axes;
      const lo = (d) => Math.min(...cs.map((c) => c.b[d][0])), hi = (d) => Math.max(...cs.map((c) => c.b[d][1]));
      const units = cs[0].units;
      const label = (d) => axes[d] + (units[d] ? ` [${units[d]}]` : "");
      const x = axes.length ? { label: label(0), lo: lo(0), hi: hi(0) } : { label: "", lo: 0, hi: 1 };
      const y = axes.length > 1 ? { label: label(1), lo: lo(1), hi: hi(1) } : null;
      BP.cellMap(card, {
        x, y, width: 460, height: 300,
        cells: cs.map((c, i) => {
          const frac = Math.min(1, c.n / Math.max(1, c.needed));
          // a failure is a counterexample: the cell is violated whatever comes next
          // (docs/statistics.md); no failure in n_required samples certifies it
          let fill = `rgba(31,119,180,${0.12 + 0.7 * frac})`;
          if (c.k > 0) fill = BP.COLOURS.violated;
          else if (c.n >= c.n_required) fill = BP.COLOURS.certified;
          return {
            key: `${key}/${i}`, fill, text: `${c.n}/${c.needed}`,
            box: [c.b[0] ? c.b[0][0] : 0, c.b[0] ? c.b[0][1] : 1, c.b[1] ? c.b[1][0] : 0, c.b[1] ? c.b[1][1] : 1], c,
          };
        }),
        onEnter: (cell, ev) => BP.tip(ev, (el) => {
          const c = cell.c;
          const name = c.cell_id && c.cell_id.includes(".") ? c.cell_id : String(c.cell);
          h("div", { class: "tip-title" }, el, `cell ${name} · ${up(c.fidelity)} × ${up(c.controller)}`);
          BP.kv(el, [
            ...c.axes.map((a, d) => [a, a, `${fmt(c.b[d][0])} – ${fmt(c.b[d][1])}${c.units[d] ? " " + c.units[d] : ""}`]),
            ["n", "samples done", `${c.n} of ${c.needed} (${c.n_required} needed to certify)`],
            ["failures", "failures", String(c.k)],
            ["bound", "failure rate bound", `${fmt(c.hi, 4)} vs ε = ${fmt(c.epsilon)}`],
          ]);
        }),
        onLeave: () => BP.untip(),
      });
      const legend = h("div", { class: "legend" }, card);
      for (const [col, text] of [["rgba(31,119,180,0.5)", "running: shade = samples done of planned"],
        [BP.COLOURS.violated, "violated (a failure)"], [BP.COLOURS.certified, "certified (no failure in the samples needed)"]]) {
        const s = h("span", {}, legend);
        h("i", { class: "swatch", style: `background:${col}` }, s);
        s.appendChild(document.createTextNode(text));
      }
    }
  }

  function renderJob(S) {
    const j = S.jobs.find((x) => x.job_id === selected) || S.jobs.find((x) => x.state === "running") || S.jobs[0];
    if (!j) { jobEl.replaceChildren(); return; }
    jobEl.replaceChildren();
    h("h2", {}, jobEl, `Job ${j.job_id}`);
    const c = j.counts;
    h("p", { id: "counts" }, jobEl,
      `${j.state} · ${c.done} done, ${c.leased} leased, ${c.queued} queued, ${c.failed} failed of ${j.units_total} units` +
      (c.stopped ? `, ${c.stopped} not run` : "") +
      ` · ${j.samples_done}/${j.samples_total} samples` +
      (j.samples_per_s !== null ? ` at ${fmt(j.samples_per_s, 3)}/s` : "") +
      (j.state === "running" && j.eta_s !== null ? `, ETA ${dur(j.eta_s)}` : ""));
    h("h3", {}, jobEl, "Failed units");
    if (j.failed_units === null) {
      h("p", { class: "hint", id: "failed-units" }, jobEl, j.reason
        ? `The job says: ${j.reason}`
        : "This coordinator (progress schema 1) does not publish failed units (docs/report.md §5).");
    } else if (!j.failed_units.length) {
      h("p", { class: "hint", id: "failed-units" }, jobEl, "None.");
    } else {
      BP.table(jobEl, ["unit", "attempts", "failures", "then", "error"],
        j.failed_units.map((f) => [f.unit_id, f.attempts ?? "—", f.failures ?? "—",
          f.final === null || f.final === undefined ? "—" : f.final ? "failed the job" : "re-queued", f.error]), "grid failed");
    }
    h("h3", {}, jobEl, "Cells: samples done of those needed, failures, bound vs ε");
    if (j.cells) liveMap(jobEl, j);
    else h("p", { class: "hint", id: "cells" }, jobEl, j.state === "running"
      ? "No per-cell progress yet (the aggregator publishes it as results are persisted; the map needs the spec, which the coordinator sends every 10 s)."
      : j.report ? "Finished: see its report." : "No per-cell progress published.");
  }

  function renderWorkers(S) {
    workersEl.replaceChildren();
    const present = S.workers.filter((w) => w.gone === null);
    h("p", { id: "workers-connected" }, workersEl, `${present.length} connected`);
    if (!S.workers.length) return;
    BP.table(workersEl, ["worker", "connected", "gone", "holds"], S.workers.map((w) => [
      w.worker_id, clock(w.since), w.gone ? clock(w.gone) : "",
      w.holds ? (w.holds.length ? w.holds.join(", ") : "nothing") : w.gone ? "" : "not published",
    ]), "grid workers");
  }

  function renderLog(S) {
    logEl.replaceChildren();
    for (const e of S.log.slice(0, 80)) h("div", {}, logEl, `${clock(e.t)}  ${e.text}`);
  }

  function draw(S) {
    const age = S.last_status ? S.now - S.last_status : null;
    status.textContent = `router ${S.endpoint} · namespace ${S.namespace} · ` +
      (S.connected ? "connected" : "not connected") +
      ` · services: ${S.services.length ? S.services.join(", ") : "none seen"}` +
      ` · ${S.workers_connected} worker(s) · status ${age === null ? "never answered" : `${fmt(age, 2)} s ago`}` +
      (S.status_error ? ` · ${S.status_error}` : "");
    status.className = "meta" + (S.status_error || !S.connected ? " warn" : "");
    renderJobs(S);
    renderJob(S);
    renderWorkers(S);
    renderLog(S);
    document.body.setAttribute("data-ready", "1");
  }

  async function tick() {
    try {
      const r = await fetch("api/state", { cache: "no-store" });
      if (!r.ok) throw new Error(`HTTP ${r.status}`);
      draw(await r.json());
      failures = 0;
    } catch (e) {
      failures += 1;
      status.textContent = `dashboard server unreachable (${e.message}); retrying`;
      status.className = "meta warn";
    }
    setTimeout(tick, failures ? Math.min(5000, 1000 * failures) : 1000);
  }
  tick();
})();
