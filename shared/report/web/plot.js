// bpicert plotting: cell maps and line charts as plain SVG (docs/report.md §3).
// Shared by report.html (inlined, works from disk) and the dashboard (served).
"use strict";
const BP = (() => {
  const NS = "http://www.w3.org/2000/svg";
  const COLOURS = { certified: "#2ca02c", violated: "#d62728", inconclusive: "#9e9e9e" };
  const LMI_COLOUR = "#1f3fbf";
  const DASHES = ["", "7 4", "2 3", "9 3 2 3"];

  function svg(tag, attrs, parent) {
    const e = document.createElementNS(NS, tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    if (parent) parent.appendChild(e);
    return e;
  }

  function h(tag, attrs, parent, text) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
    if (text !== undefined) e.textContent = text;
    if (parent) parent.appendChild(e);
    return e;
  }

  // a number as a person reads it: 6 significant digits, no trailing zeros
  function fmt(x, digits) {
    if (x === null || x === undefined || !Number.isFinite(x)) return "—";
    const s = Number(x).toPrecision(digits || 6);
    return String(Number(s));
  }

  function niceTicks(lo, hi, n) {
    const span = hi - lo;
    if (!(span > 0)) return [lo];
    let step = Math.pow(10, Math.floor(Math.log10(span / n)));
    const err = (n / span) * step;
    if (err <= 0.15) step *= 10;
    else if (err <= 0.35) step *= 5;
    else if (err <= 0.75) step *= 2;
    const out = [];
    for (let v = Math.ceil(lo / step - 1e-9) * step; v <= hi + step * 1e-9; v += step) {
      out.push(Math.abs(v) < step * 1e-9 ? 0 : v);
    }
    return out;
  }

  function logTicks(lo, hi) {
    const out = [];
    for (let e = Math.floor(Math.log10(lo)); e <= Math.ceil(Math.log10(hi)); e++) {
      for (const m of [1, 2, 5]) {
        const v = m * Math.pow(10, e);
        if (v >= lo * (1 - 1e-9) && v <= hi * (1 + 1e-9)) out.push(v);
      }
    }
    return out.length >= 2 ? out : niceTicks(lo, hi, 5);
  }

  // data -> pixels on [a, b]; f.ticks() gives tick values
  function scale(lo, hi, a, b, log) {
    if (!(hi > lo)) { lo -= 0.5; hi += 0.5; }
    if (log && lo > 0) {
      const l0 = Math.log(lo), l1 = Math.log(hi);
      const f = (v) => a + ((Math.log(v) - l0) / (l1 - l0)) * (b - a);
      f.ticks = () => logTicks(lo, hi);
      return f;
    }
    const f = (v) => a + ((v - lo) / (hi - lo)) * (b - a);
    f.ticks = (n) => niceTicks(lo, hi, n || 6);
    return f;
  }

  function axis(g, sc, x0, y0, horizontal, label, length) {
    const ticks = sc.ticks(horizontal ? 6 : 5);
    if (horizontal) {
      svg("line", { x1: x0, y1: y0, x2: x0 + length, y2: y0, class: "axis" }, g);
      for (const t of ticks) {
        const x = sc(t);
        svg("line", { x1: x, y1: y0, x2: x, y2: y0 + 5, class: "axis" }, g);
        svg("text", { x, y: y0 + 17, "text-anchor": "middle", class: "tick" }, g).textContent = fmt(t, 4);
      }
      svg("text", { x: x0 + length / 2, y: y0 + 34, "text-anchor": "middle", class: "label" }, g).textContent = label;
    } else {
      svg("line", { x1: x0, y1: y0, x2: x0, y2: y0 - length, class: "axis" }, g);
      for (const t of ticks) {
        const y = sc(t);
        svg("line", { x1: x0 - 5, y1: y, x2: x0, y2: y, class: "axis" }, g);
        svg("text", { x: x0 - 8, y: y + 4, "text-anchor": "end", class: "tick" }, g).textContent = fmt(t, 4);
      }
      const t = svg("text", { x: 0, y: 0, "text-anchor": "middle", class: "label" }, g);
      t.setAttribute("transform", `translate(${x0 - 48},${y0 - length / 2}) rotate(-90)`);
      t.textContent = label;
    }
  }

  const close = (a, b) => Math.abs(a - b) <= 1e-9 * Math.max(1, Math.abs(a), Math.abs(b));

  // [lo, hi] minus a list of intervals
  function subtract(lo, hi, cuts) {
    let parts = [[lo, hi]];
    for (const [c0, c1] of cuts) {
      const next = [];
      for (const [a, b] of parts) {
        if (c1 <= a || c0 >= b) { next.push([a, b]); continue; }
        if (c0 > a) next.push([a, c0]);
        if (c1 < b) next.push([c1, b]);
      }
      parts = next;
    }
    return parts.filter(([a, b]) => b - a > 1e-12 * Math.max(1, Math.abs(a), Math.abs(b)));
  }

  // The outline of a union of boxes [x0, x1, y0, y1]: every box side minus the parts
  // shared with a neighbouring box of the set. Works for boxes of any sizes (adaptive
  // cells). Neighbours are found through an index on each side's coordinate, so the cost
  // is about linear in the number of boxes. Returns [{side, x0, y0, x1, y1}], data units.
  function outline(boxes) {
    const key = (v) => Number(v).toPrecision(10);
    const index = [0, 1, 2, 3].map(() => new Map());
    boxes.forEach((b, i) => b.forEach((v, k) => {
      const m = index[k], kk = key(v);
      if (!m.has(kk)) m.set(kk, []);
      m.get(kk).push(i);
    }));
    // boxes j != i whose coordinate k equals pos: their extent along the side
    const cut = (i, pos, k, alongX) => (index[k].get(key(pos)) || [])
      .filter((j) => j !== i && close(boxes[j][k], pos))
      .map((j) => (alongX ? [boxes[j][0], boxes[j][1]] : [boxes[j][2], boxes[j][3]]));
    const segs = [];
    boxes.forEach((b, i) => {
      const [x0, x1, y0, y1] = b;
      for (const [a, c] of subtract(y0, y1, cut(i, x0, 1, false))) segs.push({ side: "left", x0, x1: x0, y0: a, y1: c });
      for (const [a, c] of subtract(y0, y1, cut(i, x1, 0, false))) segs.push({ side: "right", x0: x1, x1, y0: a, y1: c });
      for (const [a, c] of subtract(x0, x1, cut(i, y0, 3, true))) segs.push({ side: "bottom", x0: a, x1: c, y0, y1: y0 });
      for (const [a, c] of subtract(x0, x1, cut(i, y1, 2, true))) segs.push({ side: "top", x0: a, x1: c, y0: y1, y1 });
    });
    return segs;
  }

  // A map of rectangular cells. opts: {x: {label, lo, hi, log}, y: same or null,
  // cells: [{key, box: [x0, x1, y0, y1], fill, text, title}], outlines: [{boxes, index}],
  // onEnter(cell, event), onLeave(cell), onClick(cell), width, height}
  function cellMap(parent, opts) {
    const W = opts.width || 520, H = opts.height || 360;
    const m = { l: 64, r: 12, t: 10, b: 44 };
    const root = svg("svg", { viewBox: `0 0 ${W} ${H}`, class: "map", role: "img" }, parent);
    const ya = opts.y || { label: "", lo: 0, hi: 1, log: false, none: true };
    const sx = scale(opts.x.lo, opts.x.hi, m.l, W - m.r, opts.x.log);
    const sy = scale(ya.lo, ya.hi, H - m.b, m.t, ya.log);
    const g = svg("g", {}, root);
    for (const c of opts.cells) {
      const [x0, x1, y0, y1] = c.box;
      const px0 = sx(x0), px1 = sx(x1), py0 = sy(y1), py1 = sy(y0);
      const r = svg("rect", {
        x: px0, y: py0, width: Math.max(0.5, px1 - px0), height: Math.max(0.5, py1 - py0),
        fill: c.fill, class: "cell" + (c.cls ? " " + c.cls : ""), "data-key": c.key,
        tabindex: "0",
      }, g);
      if (opts.onEnter) r.addEventListener("mouseenter", (ev) => opts.onEnter(c, ev, r));
      if (opts.onEnter) r.addEventListener("mousemove", (ev) => opts.onEnter(c, ev, r));
      if (opts.onLeave) r.addEventListener("mouseleave", () => opts.onLeave(c, r));
      if (opts.onClick) r.addEventListener("click", () => opts.onClick(c, r));
      if (c.text && px1 - px0 > 34 && py1 - py0 > 14) {
        svg("text", {
          x: (px0 + px1) / 2, y: (py0 + py1) / 2 + 4, "text-anchor": "middle", class: "celltext",
        }, g).textContent = c.text;
      }
    }
    for (const o of opts.outlines || []) {
      const off = 2 + 3 * o.index;
      for (const s of outline(o.boxes)) {
        let x0 = sx(s.x0), x1 = sx(s.x1), y0 = sy(s.y0), y1 = sy(s.y1);
        if (s.side === "left") { x0 += off; x1 += off; }
        if (s.side === "right") { x0 -= off; x1 -= off; }
        if (s.side === "bottom") { y0 -= off; y1 -= off; }
        if (s.side === "top") { y0 += off; y1 += off; }
        svg("line", {
          x1: x0, y1: y0, x2: x1, y2: y1, stroke: LMI_COLOUR, "stroke-width": 2.2,
          "stroke-dasharray": DASHES[o.index % DASHES.length], class: "outline",
          "data-notion": o.notion || "",
        }, root);
      }
    }
    const ga = svg("g", {}, root);
    axis(ga, sx, m.l, H - m.b, true, opts.x.label, W - m.l - m.r);
    if (!ya.none) axis(ga, sy, m.l, H - m.b, false, ya.label, H - m.t - m.b);
    else svg("line", { x1: m.l, y1: H - m.b, x2: m.l, y2: m.t, class: "axis" }, ga);
    return root;
  }

  // A line chart. opts: {x: {label}, y: {label}, series: [{x, y, colour, label}],
  // band: [lo, hi] (shaded), vline: {x, label}, width, height}
  function lineChart(parent, opts) {
    const W = opts.width || 520, H = opts.height || 220;
    const m = { l: 64, r: 12, t: 10, b: 44 };
    const root = svg("svg", { viewBox: `0 0 ${W} ${H}`, class: "chart" }, parent);
    let xlo = Infinity, xhi = -Infinity, ylo = Infinity, yhi = -Infinity;
    for (const s of opts.series) {
      s.x.forEach((v, i) => {
        const y = s.y[i];
        if (v === null || y === null) return;
        xlo = Math.min(xlo, v); xhi = Math.max(xhi, v); ylo = Math.min(ylo, y); yhi = Math.max(yhi, y);
      });
    }
    if (opts.band) { ylo = Math.min(ylo, opts.band[0]); yhi = Math.max(yhi, opts.band[1]); }
    if (!Number.isFinite(xlo)) { xlo = 0; xhi = 1; ylo = -1; yhi = 1; }
    const pad = 0.05 * (yhi - ylo || 1);
    const sx = scale(xlo, xhi, m.l, W - m.r, false);
    const sy = scale(ylo - pad, yhi + pad, H - m.b, m.t, false);
    if (opts.band) {
      svg("rect", {
        x: m.l, width: W - m.l - m.r, y: sy(opts.band[1]), height: Math.max(0, sy(opts.band[0]) - sy(opts.band[1])),
        class: "band",
      }, root);
    }
    if (opts.vline && opts.vline.x >= xlo && opts.vline.x <= xhi) {
      svg("line", { x1: sx(opts.vline.x), x2: sx(opts.vline.x), y1: m.t, y2: H - m.b, class: "vline" }, root);
    }
    for (const s of opts.series) {
      let d = "";
      let pen = "M";
      s.x.forEach((v, i) => {
        const y = s.y[i];
        if (v === null || y === null) { pen = "M"; return; }
        d += `${pen}${sx(v).toFixed(1)},${sy(y).toFixed(1)}`;
        pen = "L";
      });
      svg("path", { d, fill: "none", stroke: s.colour || "#d62728", "stroke-width": 1.5, class: "series" }, root);
    }
    axis(root, sx, m.l, H - m.b, true, opts.x.label, W - m.l - m.r);
    axis(root, sy, m.l, H - m.b, false, opts.y.label, H - m.t - m.b);
    return root;
  }

  // one tooltip per page, placed beside the pointer
  let tipEl = null;
  function tip(ev, fill) {
    if (!tipEl) { tipEl = h("div", { id: "tip", role: "tooltip" }, document.body); }
    tipEl.replaceChildren();
    fill(tipEl);
    tipEl.style.display = "block";
    const pad = 14;
    let x = ev.clientX + pad, y = ev.clientY + pad;
    const r = tipEl.getBoundingClientRect();
    if (x + r.width > window.innerWidth) x = Math.max(0, ev.clientX - r.width - pad);
    if (y + r.height > window.innerHeight) y = Math.max(0, ev.clientY - r.height - pad);
    tipEl.style.left = x + window.scrollX + "px";
    tipEl.style.top = y + window.scrollY + "px";
  }
  function untip() { if (tipEl) tipEl.style.display = "none"; }

  // rows [[key, label, value]] as a two-column table
  function kv(parent, rows) {
    const t = h("table", { class: "kv" }, parent);
    for (const [key, label, value] of rows) {
      const tr = h("tr", { "data-k": key }, t);
      h("th", {}, tr, label);
      h("td", {}, tr, value);
    }
    return t;
  }

  function table(parent, head, rows, cls) {
    const t = h("table", { class: cls || "grid" }, parent);
    const tr = h("tr", {}, h("thead", {}, t));
    for (const c of head) h("th", {}, tr, c);
    const tb = h("tbody", {}, t);
    for (const r of rows) {
      const row = h("tr", {}, tb);
      for (const c of r) {
        if (c instanceof Node) h("td", {}, row).appendChild(c);
        else h("td", {}, row, c);
      }
    }
    return t;
  }

  return { COLOURS, LMI_COLOUR, DASHES, svg, h, fmt, scale, outline, cellMap, lineChart, tip, untip, kv, table };
})();
