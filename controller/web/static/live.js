// evdispatch live page: one server-sent event stream per tab (/api/v1/stream), a fresh
// snapshot on every (re)connect, a watchdog that reopens the stream after sleep or a cut.
"use strict";

const $ = (id) => document.getElementById(id);
const fmt = (v, d = 1) => (v === null || v === undefined ? "-" : Number(v).toFixed(d));
const pct = (v) => (v === null || v === undefined ? "-" : (100 * v).toFixed(1) + " %");

window.live = {
  state: null, tz: "UTC", gcp: [], lastGcpTs: null, plan: null, planDay: null,
  historyLoaded: false, historyAt: 0, lastCycle: undefined, events: [], es: null, lastMsg: 0,
  writable: false,
};

function timeOf(iso, withSec = true) {
  if (!iso) return "-";
  return new Intl.DateTimeFormat("en-GB", { timeZone: live.tz, hour: "2-digit",
    minute: "2-digit", second: withSec ? "2-digit" : undefined, hour12: false })
    .format(new Date(iso));
}

function row(cells, cls) {
  const tr = document.createElement("tr");
  if (cls) tr.className = cls;
  for (const c of cells) {
    const td = document.createElement("td");
    if (c instanceof Node) td.appendChild(c); else td.textContent = c;
    tr.appendChild(td);
  }
  return tr;
}

function badge(text, kind) {
  const s = document.createElement("span");
  s.className = "badge " + (kind || "");
  s.textContent = text;
  return s;
}

function fill(id, rows) {
  const body = $(id);
  body.replaceChildren(...rows);
}

// -- the stream --------------------------------------------------------------------------

function connect() {
  if (live.es) live.es.close();
  const es = new EventSource("/api/v1/stream");
  live.es = es;
  live.lastMsg = Date.now();
  es.addEventListener("open", () => { $("conn").textContent = "live"; $("conn").className = "live"; });
  es.addEventListener("state", (ev) => {
    live.lastMsg = Date.now();
    $("conn").textContent = "live";
    $("conn").className = "live";
    render(JSON.parse(ev.data));
  });
  es.addEventListener("error", () => {
    $("conn").textContent = "reconnecting";
    $("conn").className = "down";
  });
}

// A stream that stays silent (a laptop's sleep, a proxy that dropped it) is reopened.
setInterval(() => {
  const silent = Date.now() - live.lastMsg;
  if (silent > 5000 && (!live.state || live.state.source === "daemon")) {
    $("conn").textContent = "reconnecting";
    $("conn").className = "down";
    connect();
  }
}, 1000);

// -- rendering -----------------------------------------------------------------------------

function render(s) {
  live.state = s;
  live.tz = s.timezone || "UTC";
  $("site").textContent = s.site || "";
  $("clock").textContent = timeOf(s.ts) + " " + live.tz;
  $("source").textContent = s.source === "store" ? "read-only (store)" : "";
  const g = s.gcp;
  $("gcp-p-kw").textContent = fmt(g.p_kw);
  $("gcp-p-kw").dataset.ts = g.ts || "";
  if (g.ts && g.ts !== live.lastGcpTs && g.p_kw !== null) {
    live.lastGcpTs = g.ts;
    live.gcp.push([Date.parse(g.ts) / 1000, g.p_kw]);
    if (live.gcp.length > 4000) live.gcp.splice(0, live.gcp.length - 4000);
  }
  const sl = s.slot;
  $("plan-p-kw").textContent = sl ? fmt(sl.p_plan_kw) : "-";
  $("slot-label").textContent = sl ? `#${sl.index} from ${timeOf(sl.start, false)}` : "no plan slot";
  $("e-meas-kwh").textContent = sl ? fmt(sl.e_measured_kwh, 3) : "-";
  $("e-plan-sofar-kwh").textContent = sl ? fmt(sl.e_plan_so_far_kwh, 3) : "-";
  $("e-plan-kwh").textContent = sl ? fmt(sl.e_plan_kwh, 3) : "-";
  $("t-left-s").textContent = sl ? fmt(sl.t_left_s, 0) : "-";
  if (sl && sl.e_plan_kwh) {
    const full = Math.max(Math.abs(sl.e_plan_kwh), Math.abs(sl.e_measured_kwh || 0), 1e-9);
    $("bar-plan").style.width = (100 * Math.abs(sl.e_plan_so_far_kwh) / full).toFixed(1) + "%";
    $("bar-meas").style.width = (100 * Math.abs(sl.e_measured_kwh || 0) / full).toFixed(1) + "%";
  }
  $("plan-label").textContent = s.plan ? `${s.plan.day}, ${s.plan.slots} slots` : "none";
  renderCycle(s.cycle);
  fill("bess", s.bess.map((b) => row([b.id, fmt(b.p_kw), pct(b.soc), pct(b.soc_plan),
    `${pct(b.soc_min)} .. ${pct(b.soc_max)}`,
    `${fmt(b.p_charge_max_kw, 0)} / ${fmt(b.p_discharge_max_kw, 0)}`, fmt(b.p_setpoint_kw)],
    b.stale ? "stale" : "")));
  fill("plugs", s.plugs.map((p) => row([`${p.station}/${p.plug}`, p.status || "-",
    fmt(p.p_kw), fmt(p.limit_kw), `${pct(p.soc)} / ${pct(p.soc_target)}`,
    p.departure ? timeOf(p.departure, false) : "-"], p.stale ? "stale" : "")));
  fill("devices", s.devices.map((d) => {
    const bad = d.stale || d.valid === false;
    const tr = row([d.id, d.driver,
      d.alive === null || d.alive === undefined ? "?" : d.alive ? "yes" : "no",
      d.age_s === null ? "no data" : fmt(d.age_s, 1) + " s",
      d.valid === null ? "-" : d.valid ? "yes" : "no",
      badge(d.health || "-", d.health === "ok" ? "ok" : d.health ? "warn" : ""),
      d.restarts === null ? "-" : String(d.restarts),
      d.fail_safe ? badge("fail-safe", "bad") : "no",
      d.stale ? badge("stale", "bad") : d.valid === false ? badge("invalid", "bad")
        : d.health_detail || ""], bad ? "stale" : "");
    tr.dataset.device = d.id;
    tr.dataset.stale = bad ? "1" : "0";
    return tr;
  }));
  renderOverrides(s.overrides);
  if (s.plan && s.plan.day !== live.planDay) {
    // The day's GCP history from the plan's start, once the plan is known.
    loadPlan(s.plan.day).then(() => { if (g.ts) loadHistory(); });
  } else if (!live.historyLoaded && g.ts && Date.now() - live.historyAt > 10000) {
    loadHistory();
  }
  const cyc = s.cycle ? s.cycle.ts : null;
  if (cyc !== live.lastCycle) { live.lastCycle = cyc; loadEvents(); }
  drawGcp();
}

function renderCycle(c) {
  if (!c) { $("mpc-ts").textContent = "no cycle yet"; return; }
  $("mpc-ts").textContent = timeOf(c.ts) + (live.state.cycle_age_s !== null
    ? ` (${fmt(live.state.cycle_age_s, 0)} s ago)` : "");
  $("mpc-controller").textContent = c.controller;
  $("mpc-status").replaceChildren(badge(c.status, c.status === "ok" ? "ok" : "warn"));
  $("mpc-solve-ms").textContent = c.solve_s === null ? "-" : (1000 * c.solve_s).toFixed(1);
  $("mpc-fallback").replaceChildren(c.fallback ? badge("fallback: " + c.fallback_reason, "warn")
    : badge("no", "ok"));
  const sps = (c.override_setpoints || []).concat(c.setpoints || []);
  const seen = new Set();
  fill("mpc-setpoints", sps.filter((sp) => !seen.has(sp.device) && seen.add(sp.device))
    .map((sp) => row([sp.device, sp.p_kw !== undefined
      ? `${fmt(sp.p_kw)} kW, ${fmt(sp.q_kvar)} kvar`
      : Object.entries(sp.limits_kw).map(([k, v]) => `${k} ${fmt(v)} kW`).join(", "),
    timeOf(sp.valid_until)])));
}

function renderOverrides(list) {
  fill("overrides", list.map((o) => {
    const what = o.kind === "mode" ? `mode ${o.mode}` : o.kind === "bess"
      ? `${o.device} ${fmt(o.p_kw)} kW` : `${o.device}/${o.plug} max ${fmt(o.p_kw)} kW`;
    const end = document.createElement("button");
    end.textContent = "end";
    end.addEventListener("click", () => endOverride(o.id));
    const tr = row([String(o.id), what, o.by, fmt(o.ttl_left_s, 0) + " s", end]);
    tr.dataset.override = String(o.id);
    return tr;
  }));
}

function drawGcp() {
  const s = live.state;
  const series = [];
  let xMin, xMax;
  if (live.plan) {
    const p = live.plan, t0 = Date.parse(p.t0) / 1000;
    const stepEnd = t0 + p.slots * p.dt_s;
    if (p.p_band_lo_kw && p.p_band_lo_kw.length) {  // the plan's scenario band
      for (const [name, vals] of [["scenarios: lowest", p.p_band_lo_kw],
                                  ["scenarios: highest", p.p_band_hi_kw]]) {
        series.push({ name, cls: "band", step: true, stepEnd,
          points: vals.map((v, k) => [t0 + k * p.dt_s, v]) });
      }
    }
    series.push({ name: "plan (5 min)", cls: "plan", step: true, stepEnd,
      points: p.p_plan_kw.map((v, k) => [t0 + k * p.dt_s, v]) });
    xMin = t0; xMax = t0 + p.slots * p.dt_s;
  }
  series.push({ name: "GCP (1 s)", cls: "gcp", points: live.gcp });
  const win = Number($("gcp-window").value);
  const now = s ? Date.parse(s.ts) / 1000 : Date.now() / 1000;
  if (win < 86400 || !live.plan) {  // the last part of the window behind now, a sixth ahead
    xMin = now - (5 * win) / 6;
    xMax = now + win / 6;
  }
  svgplot.plot($("chart-gcp"), { series, tz: live.tz, yLabel: "kW", xMin, xMax });
  $("chart-gcp").dataset.planPoints = live.plan ? String(live.plan.slots) : "0";
}

// -- fetches ---------------------------------------------------------------------------------

async function getJson(url) {
  const r = await fetch(url, { credentials: "same-origin" });
  return { ok: r.ok, status: r.status, body: await r.json() };
}

async function loadPlan(day) {
  live.planDay = day;
  const r = await getJson("/api/v1/plan?day=" + encodeURIComponent(day));
  if (r.ok) { live.plan = r.body; drawGcp(); }
}

async function loadHistory() {
  live.historyAt = Date.now();
  const s = live.state;
  const from = live.plan ? live.plan.t0 : new Date(Date.parse(s.ts) - 3600e3).toISOString();
  // About 3000 points whatever the span (the server refuses more than 5000).
  const spanS = Math.max(60, (Date.parse(s.ts) - Date.parse(from)) / 1000);
  const step = Math.max(5, Math.ceil(spanS / 3000));
  // The span the step was chosen for: without `to` an empty store reads a whole day.
  const r = await getJson(`/api/v1/timeseries?series=gcp_p_kw&step=${step}` +
    `&from=${encodeURIComponent(from)}&to=${encodeURIComponent(s.ts)}`);
  if (!r.ok) return;
  live.historyLoaded = true;
  const ser = r.body.series[0];
  const old = ser.t_s.map((t, i) => [t, ser.values[i]]);
  const first = live.gcp.length ? live.gcp[0][0] : Infinity;
  live.gcp = old.filter(([t]) => t < first).concat(live.gcp);
  drawGcp();
}

async function loadEvents() {
  const r = await getJson("/api/v1/events?limit=300");
  if (!r.ok) return;
  live.events = r.body.events;
  for (const [id, key] of [["ev-kind", "kind"], ["ev-comp", "component"]]) {
    const sel = $(id), have = new Set([...sel.options].map((o) => o.value));
    for (const e of live.events) {
      if (!have.has(e[key])) { have.add(e[key]); sel.add(new Option(e[key], e[key])); }
    }
  }
  renderEvents();
}

function renderEvents() {
  const k = $("ev-kind").value, c = $("ev-comp").value;
  fill("events", live.events.filter((e) => (!k || e.kind === k) && (!c || e.component === c))
    .map((e) => row([timeOf(e.ts), e.kind, e.component, e.reason])));
}

// -- overrides -------------------------------------------------------------------------------

async function post(url, body, method = "POST") {
  const r = await fetch(url, { method, credentials: "same-origin",
    headers: { "Content-Type": "application/json" }, body: body ? JSON.stringify(body) : undefined });
  let j = {};
  try { j = await r.json(); } catch (e) { j = {}; }
  return { ok: r.ok, status: r.status, body: j };
}

function targets() {
  const s = live.state, kind = $("ov-kind").value, sel = $("ov-target");
  const want = kind === "bess" ? s.bess.map((b) => b.id)
    : kind === "plug" ? s.plugs.map((p) => `${p.station}/${p.plug}`) : [];
  if ([...sel.options].map((o) => o.value).join() !== want.join()) {
    sel.replaceChildren(...want.map((v) => new Option(v, v)));
  }
  sel.hidden = kind === "mode";
  $("ov-value").hidden = kind === "mode";
  $("ov-mode").hidden = kind !== "mode";
}

async function endOverride(id) {
  const r = await post("/api/v1/overrides/" + id, null, "DELETE");
  $("ov-msg").textContent = r.ok ? `override #${id} ended` : (r.body.error || r.status);
}

async function setup() {
  const r = await getJson("/api/v1/overrides");
  live.writable = r.ok && r.body.writable;
  $("ov-write").hidden = !live.writable;
  $("ev-kind").addEventListener("change", renderEvents);
  $("ev-comp").addEventListener("change", renderEvents);
  $("ov-kind").addEventListener("change", targets);
  $("ov-form").addEventListener("focusin", targets);
  $("login-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const res = await post("/api/v1/login", { token: $("token").value });
    $("token").value = "";
    $("login-state").textContent = res.ok ? `signed in as ${res.body.name}` : "refused";
  });
  $("ov-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    targets();
    const kind = $("ov-kind").value, body = { kind, ttl_s: Number($("ov-ttl").value) };
    if (kind === "mode") body.mode = $("ov-mode").value;
    else if (kind === "bess") { body.device = $("ov-target").value; body.p_kw = Number($("ov-value").value); }
    else {
      const [st, plug] = $("ov-target").value.split("/");
      Object.assign(body, { device: st, plug, p_max_kw: Number($("ov-value").value) });
    }
    const res = await post("/api/v1/overrides", body);
    $("ov-msg").textContent = res.ok ? "applied" : `${res.status}: ${res.body.error || ""}`
      + (res.body.field ? ` (${res.body.field})` : "");
  });
  connect();
}

window.addEventListener("resize", () => live.state && drawGcp());
document.getElementById("gcp-window").addEventListener("change", () => live.state && drawGcp());
setup();
