// Flight page: zoomable time series drawn with uPlot from server-decimated windows.
// The server sends min/max per pixel column for wide views and the samples when they fit;
// QC-flagged intervals come as [start, end) pairs and are shaded behind the lines.
"use strict";
(function () {
  const root = document.getElementById("charts");
  if (!root || !window.uPlot) return;
  const flight = root.dataset.flight;
  const COLOURS = ["#1f4e9c", "#b3261e", "#1b6e20"];
  const LABELS = {u_ms: "u", v_ms: "v", w_ms: "w", tas_ms: "TAS", alt_m: "altitude",
    static_temperature_c: "corrected", static_temperature_uncorrected_c: "uncorrected"};
  const charts = [];
  const windowText = document.getElementById("window");
  const dlStart = document.getElementById("dl-start");
  const dlEnd = document.getElementById("dl-end");
  let full = null;  // the whole flight [start, end] in Unix seconds
  let view = null;  // the window shown
  let seq = 0;

  function utc(ts) {
    return uPlot.tzDate(new Date(ts * 1e3), "Etc/UTC");
  }

  function iso(ts) {
    return new Date(ts * 1e3).toISOString().replace(/\.\d+Z$/, (m) => m === ".000Z" ? "Z" : m);
  }

  function shade(u) {
    const qc = u.fm.qc || [];
    const c = u.ctx;
    c.save();
    c.fillStyle = "rgba(179, 38, 30, 0.16)";
    const top = u.bbox.top, h = u.bbox.height, left = u.bbox.left, right = left + u.bbox.width;
    for (const [a, b] of qc) {
      const x0 = Math.max(left, u.valToPos(a, "x", true));
      const x1 = Math.min(right, u.valToPos(b, "x", true));
      if (x1 >= left && x0 <= right) c.fillRect(x0, top, Math.max(1, x1 - x0), h);
    }
    c.restore();
  }

  function makeChart(el) {
    const vars = el.dataset.vars.split(",");
    const width = Math.max(300, el.clientWidth || root.clientWidth - 20);
    const opts = {
      width: width, height: 220, tzDate: utc,
      scales: {x: {time: true}},
      series: [{label: "UTC"}].concat(vars.map((v, i) => ({
        label: LABELS[v] || v, stroke: COLOURS[i % COLOURS.length], width: 1.3,
        dash: i === 1 ? [6, 3] : (i === 2 ? [2, 2] : undefined)}))),
      cursor: {drag: {x: true, y: false, setScale: false}, sync: {key: "flight"}},
      axes: [{stroke: "#222"}, {stroke: "#222", size: 60}],
      hooks: {drawClear: [shade], setSelect: [function (u) {
        if (u.select.width < 3) return;
        const a = u.posToVal(u.select.left, "x"), b = u.posToVal(u.select.left + u.select.width, "x");
        u.setSelect({left: 0, top: 0, width: 0, height: 0}, false);
        load(a, b);
      }]},
    };
    const u = new uPlot(opts, [[]].concat(vars.map(() => [])), el);
    u.fm = {el: el, product: el.dataset.product, vars: vars, qc: []};
    charts.push(u);
  }

  async function fetchProduct(product, a, b, px) {
    const q = new URLSearchParams({px: String(px)});
    if (a !== null) q.set("start", String(a - offset));
    if (b !== null) q.set("end", String(b - offset));
    const r = await fetch("/flights/" + encodeURIComponent(flight) + "/series/" + product + "?" + q,
      {credentials: "same-origin", headers: {Accept: "application/json"}});
    if (r.status === 401) { window.location = "/login?next=" + encodeURIComponent(location.pathname); }
    if (!r.ok) throw new Error("series " + product + ": HTTP " + r.status);
    return r.json();
  }

  let offset = 0;  // Unix minus GPS seconds, from the server
  async function load(a, b) {
    const mine = ++seq;
    const px = Math.max(...charts.map((u) => Math.round(u.bbox.width / devicePixelRatio) || u.width));
    const products = [...new Set(charts.map((u) => u.fm.product))];
    windowText.textContent = "loading...";
    let got;
    try {
      got = Object.fromEntries(await Promise.all(products.map(async (p) => [p, await fetchProduct(p, a, b, px)])));
    } catch (e) {
      windowText.textContent = "could not load the series: " + e.message;
      return;
    }
    if (mine !== seq) return;  // a newer zoom is on its way
    if (Object.values(got).some((d) => d.samples === 0)) {
      windowText.textContent = "no samples in this window; choose Whole flight";
      return;
    }
    for (const u of charts) {
      const d = got[u.fm.product];
      offset = d.offset_s;
      u.fm.qc = d.qc;
      const lo = d.start_gps_s + d.offset_s, hi = d.end_gps_s + d.offset_s;
      u.setData([d.t].concat(u.fm.vars.map((v) => d.series[v])), false);
      u.setScale("x", {min: lo, max: hi});
      u.fm.el.dataset.points = String(d.t.length);
      u.fm.el.dataset.samples = String(d.samples);
      u.fm.el.dataset.decimated = String(d.decimated);
      u.fm.el.dataset.qcIntervals = String(d.qc.length);
      view = [lo, hi];
      if (full === null) full = [lo, hi];
    }
    const span = view[1] - view[0];
    const d0 = got[products[0]];
    windowText.textContent = iso(view[0]) + " to " + iso(view[1]) + " (" + span.toFixed(span < 60 ? 1 : 0) +
      " s; " + (d0.decimated ? "min/max of " + d0.samples + " samples" : d0.samples + " samples") + ")";
    root.dataset.window = view[0].toFixed(3) + "," + view[1].toFixed(3);
    root.dataset.loaded = String(mine);
    if (dlStart && dlEnd) { dlStart.value = iso(view[0]); dlEnd.value = iso(view[1]); }
  }

  function zoom(factor, shift) {
    if (!view) return;
    const mid = (view[0] + view[1]) / 2 + shift * (view[1] - view[0]);
    const half = Math.max(0.5, (view[1] - view[0]) * factor / 2);
    let a = mid - half, b = mid + half;
    if (full) { a = Math.max(full[0], a); b = Math.min(full[1], b); }
    if (b > a) load(a, b);
  }

  root.querySelectorAll("[data-product]").forEach(makeChart);
  document.getElementById("zoom-all").addEventListener("click", () => load(null, null));
  document.getElementById("zoom-in").addEventListener("click", () => zoom(0.25, 0));
  document.getElementById("zoom-out").addEventListener("click", () => zoom(4, 0));
  document.getElementById("pan-left").addEventListener("click", () => zoom(1, -0.5));
  document.getElementById("pan-right").addEventListener("click", () => zoom(1, 0.5));
  load(null, null);
})();
