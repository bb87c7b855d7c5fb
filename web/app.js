// The dashboard: reads the REST API and follows the live event stream. Read-only.
"use strict";

const $ = (id) => document.getElementById(id);
const fmt = (v, digits = 2) =>
  v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(digits);

function cell(text) {
  const td = document.createElement("td");
  td.textContent = text;
  return td;
}

function linkCell(href, text) {
  const td = document.createElement("td");
  const a = document.createElement("a");
  a.href = href;
  a.textContent = text;
  td.appendChild(a);
  return td;
}

function fill(tbody, rows) {
  tbody.replaceChildren(...rows);
}

async function getJSON(path) {
  const r = await fetch(path);
  if (!r.ok) throw new Error(`${path}: ${r.status}`);
  return r.json();
}

async function refresh() {
  try {
    const h = await getJSON("/api/health");
    $("health").textContent =
      `${h.status} · up ${fmt(h.uptime_s, 0)} s · ${h.ticks} ticks, ` +
      `${h.missed_ticks} missed · rig ${h.rig}` + (h.token_required ? " · token required" : "");
    if (h.viser_url) $("studio-link").href = h.viser_url;

    const s = await getJSON("/api/sessions");
    $("sessions-count").textContent = `(${s.sessions.length})`;
    fill($("sessions"), s.sessions.map((x) => {
      const tr = document.createElement("tr");
      tr.append(cell(x.id), cell(x.kind), cell(x.source), cell(x.outcome),
        cell(`${fmt(x.duration_s, 1)} s`), cell(`${fmt(x.force_n_mean, 1)} N`),
        linkCell(`/api/sessions/${encodeURIComponent(x.id)}/download`, "MCAP"));
      return tr;
    }));
    $("problems").textContent = s.problems.length ? `skipped: ${s.problems.join("; ")}` : "";

    const m = await getJSON("/api/models");
    fill($("models"), m.models.map((x) => {
      const tr = document.createElement("tr");
      tr.append(cell(x.id), cell(x.kind), cell(new Date(x.modified_s * 1000).toLocaleString()));
      return tr;
    }));

    const j = await getJSON("/api/jobs");
    fill($("jobs"), j.jobs.map((x) => {
      const tr = document.createElement("tr");
      tr.append(cell(x.title), cell(x.state), cell(`${fmt(100 * x.progress, 0)} %`),
        cell(x.error || x.message));
      return tr;
    }));

    const sc = await getJSON("/api/scans");
    fill($("scans"), sc.scans.map((x) => {
      const tr = document.createElement("tr");
      tr.append(cell(x.id), cell(x.outcome || x.state), cell(x.options.strategy),
        cell(x.options.placement), linkCell(`/api/scans/${encodeURIComponent(x.id)}`, "JSON"));
      return tr;
    }));
  } catch (err) {
    $("health").textContent = `cannot reach the API: ${err.message}`;
  }
}

function follow() {
  const source = new EventSource("/api/events?rate_hz=5");
  source.addEventListener("live", (e) => {
    const x = JSON.parse(e.data);
    $("live-mode").textContent = x.estopped ? "STOPPED (emergency stop)" : x.mode;
    $("live-stage").textContent = x.stage || "–";
    $("live-phase").textContent = fmt(x.phase, 3);
    $("live-force").textContent = `${fmt(x.force_n, 1)} N` + (x.in_contact ? " (contact)" : "");
    $("live-recording").textContent =
      x.recording === "idle" ? "no" : `${x.recording} (${x.recorded_ticks} ticks)`;
    $("live-control").textContent = x.controller === null ? "free" : `browser ${x.controller}`;
  });
}

refresh();
setInterval(refresh, 3000);
follow();
