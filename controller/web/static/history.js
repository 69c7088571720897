// evdispatch history page: one day of the store (plan, GCP, tracking error, SoC, sessions).
"use strict";

const $ = (id) => document.getElementById(id);
const fmt = (v, d = 1) => (v === null || v === undefined ? "-" : Number(v).toFixed(d));
let tz = "UTC";
let info = null;
let span = {};

function timeOf(iso) {
  if (!iso) return "-";
  return new Intl.DateTimeFormat("en-GB", { timeZone: tz, hour: "2-digit", minute: "2-digit",
    hour12: false }).format(new Date(iso));
}

async function getJson(url) {
  const r = await fetch(url);
  return { ok: r.ok, status: r.status, body: await r.json() };
}

const pts = (s) => s.t_s.map((t, i) => [t, s.values[i]]);

function dayRange(day) {
  // The plan's own t0 and length give the local day in UTC (23, 24 or 25 h).
  return [day.t0, new Date(Date.parse(day.t0) + day.slots * day.dt_s * 1000).toISOString()];
}

function setCsv(id, series, from, to, step) {
  $(id).href = `/api/v1/timeseries?series=${series}&from=${encodeURIComponent(from)}` +
    `&to=${encodeURIComponent(to)}&format=csv` + (step ? `&step=${step}` : "");
}

async function show(dayText) {
  const pr = await getJson("/api/v1/plan?day=" + dayText);
  if (!pr.ok) return;
  const plan = pr.body;
  const [from, to] = dayRange(plan);
  $("csv-from").value = from;
  $("csv-to").value = to;
  const t0 = Date.parse(plan.t0) / 1000, t1 = t0 + plan.slots * plan.dt_s;
  const bess = info.bess.map((b) => `bess_soc:${b.id}`);
  const q = ["gcp_p_kw", "tracking_error_kw", ...bess].join(",");
  const hasData = span.data_from && Date.parse(span.data_from) / 1000 < t1 &&
    Date.parse(span.data_to) / 1000 >= t0;
  const tr = !hasData ? { ok: false } : await getJson(`/api/v1/timeseries?series=${q}&from=${encodeURIComponent(from)}` +
    `&to=${encodeURIComponent(to)}&step=60`);
  const series = tr.ok ? tr.body.series : [];
  const get = (n) => series.find((s) => s.name === n);
  const planPts = plan.p_plan_kw.map((v, k) => [t0 + k * plan.dt_s, v]);
  const band = (vals) => (vals || []).map((v, k) => [t0 + k * plan.dt_s, v]);
  svgplot.plot($("chart-plan"), { tz, yLabel: "kW", xMin: t0, xMax: t1, series: [
    { name: "scenarios: lowest", cls: "band", step: true, stepEnd: t1,
      points: band(plan.p_band_lo_kw) },
    { name: "scenarios: highest", cls: "band", step: true, stepEnd: t1,
      points: band(plan.p_band_hi_kw) },
    { name: "plan (5 min)", cls: "plan", step: true, stepEnd: t1, points: planPts },
    { name: "GCP (1-min mean)", cls: "gcp", points: get("gcp_p_kw") ? pts(get("gcp_p_kw")) : [] },
  ] });
  $("chart-plan").dataset.planPoints = String(plan.slots);
  const errPts = get("tracking_error_kw") ? pts(get("tracking_error_kw")) : [];
  svgplot.plot($("chart-err"), { tz, yLabel: "kW", xMin: t0, xMax: t1, series: [
    { name: "tracking error", cls: "err", step: true, points: errPts,
      stepEnd: errPts.length ? errPts[errPts.length - 1][0] + plan.dt_s : undefined }] });
  svgplot.plot($("chart-soc"), { tz, yLabel: "SoC", xMin: t0, xMax: t1, yMin: 0, yMax: 1,
    series: bess.filter(get).map((n) => ({ name: n.split(":")[1], cls: "soc", points: pts(get(n)) })) });
  const refresh = () => {
    const f = $("csv-from").value, t = $("csv-to").value;
    setCsv("csv-gcp", "gcp_p_kw", f, t, 60);
    setCsv("csv-plan", "plan_p_kw", f, t);
    setCsv("csv-err", "tracking_error_kw", f, t);
    $("csv-sessions").href = `/api/v1/ev/sessions?from=${encodeURIComponent(f)}` +
      `&to=${encodeURIComponent(t)}&format=csv`;
  };
  refresh();
  $("csv-from").onchange = refresh;
  $("csv-to").onchange = refresh;
  const sr = !hasData ? { ok: false } : await getJson(`/api/v1/ev/sessions?from=${encodeURIComponent(from)}&to=${encodeURIComponent(to)}`);
  const rows = sr.ok ? sr.body.sessions : [];
  $("sessions").replaceChildren(...rows.map((r) => {
    const tr = document.createElement("tr");
    for (const c of [`${r.station}/${r.plug}`, r.session_id, timeOf(r.start), timeOf(r.end),
      `${fmt(r.soc_first, 2)} / ${fmt(r.soc_last, 2)}`, fmt(r.soc_target, 2),
      fmt(r.e_delivered_kwh, 2), timeOf(r.departure)]) {
      const td = document.createElement("td");
      td.textContent = c;
      tr.appendChild(td);
    }
    return tr;
  }));
}

async function main() {
  const st = await getJson("/api/v1/state");
  info = st.body;
  tz = info.timezone || "UTC";
  $("site").textContent = info.site || "";
  $("tz").textContent = `(local time, ${tz})`;
  const days = await getJson("/api/v1/plan/days");
  const list = days.ok ? days.body.days : [];
  span = days.ok ? days.body : {};
  const sel = $("day");
  sel.replaceChildren(...list.map((d) => new Option(d, d)));
  const want = new URLSearchParams(location.search).get("day") || list[list.length - 1];
  if (want) { sel.value = want; await show(want); }
  sel.addEventListener("change", () => {
    history.replaceState(null, "", "?day=" + sel.value);
    show(sel.value);
  });
}

main();
