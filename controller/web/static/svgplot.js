// evdispatch: a small SVG time-series plot (the project's own; no third-party code).
// plot(svg, {series, tz, yLabel, xMin, xMax}) draws lines (or steps) of [t_s, value] points
// with a local-time axis of the site's time zone.
"use strict";

const SVGNS = "http://www.w3.org/2000/svg";

function el(name, attrs, parent) {
  const node = document.createElementNS(SVGNS, name);
  for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, v);
  if (parent) parent.appendChild(node);
  return node;
}

function niceTicks(lo, hi, n) {
  const span = hi - lo || 1;
  const raw = span / n;
  const mag = Math.pow(10, Math.floor(Math.log10(raw)));
  const step = [1, 2, 5, 10].map((m) => m * mag).find((s) => span / s <= n) || 10 * mag;
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + 1e-9; v += step) out.push(+v.toFixed(10));
  return out;
}

const TIME_STEPS_S = [60, 300, 900, 1800, 3600, 7200, 10800, 21600, 43200, 86400];

function timeFormatter(tz, withDay) {
  const opts = { timeZone: tz, hour: "2-digit", minute: "2-digit", hour12: false };
  if (withDay) Object.assign(opts, { month: "2-digit", day: "2-digit" });
  return new Intl.DateTimeFormat("en-GB", opts);
}

function plot(svg, opts) {
  const W = svg.clientWidth || 800;
  const H = svg.clientHeight || 260;
  const m = { l: 56, r: 12, t: 10, b: 26 };
  while (svg.firstChild) svg.removeChild(svg.firstChild);
  svg.setAttribute("viewBox", `0 0 ${W} ${H}`);
  const series = opts.series.filter((s) => s.points && s.points.length);
  let xMin = opts.xMin, xMax = opts.xMax;
  let yMin = Infinity, yMax = -Infinity;
  for (const s of series) {
    for (const [t, v] of s.points) {
      if (v === null || !isFinite(v)) continue;
      if (opts.xMin !== undefined && (t < opts.xMin - 600 || t > opts.xMax)) continue;
      if (xMin === undefined || opts.xMin === undefined) xMin = Math.min(xMin ?? t, t);
      if (xMax === undefined || opts.xMax === undefined) xMax = Math.max(xMax ?? t, t);
      yMin = Math.min(yMin, v);
      yMax = Math.max(yMax, v);
    }
  }
  if (!isFinite(yMin)) { yMin = 0; yMax = 1; }
  if (opts.yMin !== undefined) yMin = Math.min(yMin, opts.yMin);
  if (opts.yMax !== undefined) yMax = Math.max(yMax, opts.yMax);
  if (yMax - yMin < 1e-6) { yMin -= 1; yMax += 1; }
  const pad = 0.06 * (yMax - yMin);
  yMin -= pad; yMax += pad;
  if (xMin === undefined || xMax === undefined || xMax <= xMin) {
    const now = Date.now() / 1000;
    xMin = xMin ?? now - 3600; xMax = Math.max(xMin + 60, xMax ?? now);
  }
  const X = (t) => m.l + ((t - xMin) / (xMax - xMin)) * (W - m.l - m.r);
  const Y = (v) => H - m.b - ((v - yMin) / (yMax - yMin)) * (H - m.t - m.b);
  const grid = el("g", { class: "grid" }, svg);
  for (const v of niceTicks(yMin, yMax, 5)) {
    el("line", { x1: m.l, x2: W - m.r, y1: Y(v), y2: Y(v) }, grid);
    const tx = el("text", { x: m.l - 6, y: Y(v) + 4, "text-anchor": "end" }, grid);
    tx.textContent = String(+v.toFixed(3));
  }
  const span = xMax - xMin;
  const step = TIME_STEPS_S.find((s) => span / s <= 8) || 86400;
  const fmt = timeFormatter(opts.tz || "UTC", span > 2 * 86400);
  for (let t = Math.ceil(xMin / step) * step; t <= xMax; t += step) {
    el("line", { x1: X(t), x2: X(t), y1: m.t, y2: H - m.b }, grid);
    const tx = el("text", { x: X(t), y: H - 8, "text-anchor": "middle" }, grid);
    tx.textContent = fmt.format(new Date(t * 1000));
  }
  if (opts.yLabel) {
    const tx = el("text", { x: 12, y: m.t + 2, class: "ylabel",
      transform: `rotate(-90 12 ${m.t + 2})`, "text-anchor": "end" }, svg);
    tx.textContent = opts.yLabel;
  }
  if (yMin < 0 && yMax > 0) {
    el("line", { x1: m.l, x2: W - m.r, y1: Y(0), y2: Y(0), class: "zero" }, svg);
  }
  // Lines are clipped to the plot area (a window shows part of a day's plan).
  const clipId = "clip-" + (svg.id || "plot");
  const defs = el("defs", {}, svg);
  const clip = el("clipPath", { id: clipId }, defs);
  el("rect", { x: m.l, y: m.t, width: W - m.l - m.r, height: H - m.t - m.b }, clip);
  for (const s of series) {
    let d = "";
    let prev = null;
    const end = s.stepEnd;
    s.points.forEach(([t, v], i) => {
      if (v === null || !isFinite(v)) { prev = null; return; }
      if (prev === null) d += `M${X(t).toFixed(1)},${Y(v).toFixed(1)}`;
      else if (s.step) d += `H${X(t).toFixed(1)}V${Y(v).toFixed(1)}`;
      else d += `L${X(t).toFixed(1)},${Y(v).toFixed(1)}`;
      prev = v;
      if (s.step && i === s.points.length - 1 && end !== undefined) d += `H${X(end).toFixed(1)}`;
    });
    el("path", { d, class: `line ${s.cls || ""}`, "data-name": s.name,
      "clip-path": `url(#${clipId})`,
      "data-points": String(s.points.length) }, svg);
  }
  const legend = el("g", { class: "legend" }, svg);
  series.forEach((s, i) => {
    const x = m.l + 10 + i * 170;
    el("line", { x1: x, x2: x + 18, y1: m.t + 8, y2: m.t + 8, class: `line ${s.cls || ""}` },
      legend);
    const tx = el("text", { x: x + 22, y: m.t + 12 }, legend);
    tx.textContent = s.name;
  });
  return { X, Y };
}

window.svgplot = { plot };
