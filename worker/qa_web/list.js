// The asset list: latest fit per asset; filter, sort, live updates (polling with ETags).
import { el, poll, relativeTime, formatTime, stateBadge, severityBadge, setLive, STATE_LABELS } from "/qa/static/common.js";

const POLL_MS = 2000;
const STATE_ORDER = { fitted: 0, failed: 1, rejected: 2, running: 3, queued: 4, approved: 5, cancelled: 6 };
const WORST_ORDER = { error: 0, warning: 1, ok: 2 };
const DEFAULT_DIR = { asset: 1, profile: 1, state: 1, worst: 1, issues: -1, time: -1, fits: -1 };

const body = document.querySelector("#assets tbody");
const query = document.getElementById("q");
const stateSelect = document.getElementById("state");
const severitySelect = document.getElementById("severity");
const counts = document.getElementById("counts");
const live = document.getElementById("live");
const liveText = document.getElementById("live-text");
const shown = document.getElementById("shown");
const empty = document.getElementById("empty");

const params = new URLSearchParams(location.hash.slice(1));
const view = {
  q: params.get("q") || "",
  state: params.get("state") || "",
  severity: params.get("severity") || "",
  sort: params.get("sort") || "time",
  dir: Number(params.get("dir") || DEFAULT_DIR[params.get("sort") || "time"] || -1),
};
query.value = view.q;
stateSelect.value = view.state;
severitySelect.value = view.severity;

let items = [];
let lastState = new Map();  // job id -> state, to flash rows that changed
let lastUpdate = 0;
let firstLoad = true;

function saveView() {
  const p = new URLSearchParams();
  for (const key of ["q", "state", "severity"]) if (view[key]) p.set(key, view[key]);
  if (view.sort !== "time" || view.dir !== -1) { p.set("sort", view.sort); p.set("dir", view.dir); }
  history.replaceState(null, "", p.toString() ? `#${p}` : location.pathname);
}

function sortValue(row, key) {
  switch (key) {
    case "state": return STATE_ORDER[row.state] ?? 9;
    case "worst": return WORST_ORDER[row.worst] ?? 3;
    case "issues": return row.errors * 100000 + row.warnings;
    case "time": return row.time || "";
    case "fits": return row.fits;
    default: return String(row[key] || "").toLowerCase();
  }
}

function visible() {
  const needle = view.q.trim().toLowerCase();
  const rows = items.filter((row) => {
    if (view.state && row.state !== view.state) return false;
    if (view.severity && row.worst !== view.severity) return false;
    if (needle && ![row.asset, row.profile, row.input].some((v) => String(v || "").toLowerCase().includes(needle))) return false;
    return true;
  });
  rows.sort((a, b) => {
    const x = sortValue(a, view.sort), y = sortValue(b, view.sort);
    if (x < y) return -view.dir;
    if (x > y) return view.dir;
    return a.asset.localeCompare(b.asset);
  });
  return rows;
}

function issuesCell(row) {
  if (row.state === "queued" || row.state === "running") return el("td", { class: "num muted" }, "—");
  const parts = [];
  if (row.errors) parts.push(el("span", { class: "e" }, `${row.errors} error${row.errors > 1 ? "s" : ""}`));
  if (row.warnings) parts.push(el("span", { class: "w" }, `${row.warnings} warning${row.warnings > 1 ? "s" : ""}`));
  if (!parts.length) parts.push(el("span", { class: "muted" }, "none"));
  return el("td", { class: "num counts", "data-issues": row.issues }, parts);
}

function stateCell(row) {
  const cell = el("td", { class: "nowrap" });
  let title = "";
  if (row.review) title = `${STATE_LABELS[row.review.status]} by ${row.review.reviewer} · ${formatTime(row.review.time)}${row.review.comment ? "\n" + row.review.comment : ""}`;
  cell.append(stateBadge(row.state, title));
  if (row.state === "running") {
    const fraction = Math.round((row.progress?.fraction || 0) * 100);
    cell.append(el("span", { class: "progress", title: `${row.progress?.stage} ${fraction}%` },
      el("i", { style: `width:${fraction}%` })));
    cell.append(el("span", { class: "muted small" }, ` ${row.progress?.stage || ""}`));
  }
  if (row.review) cell.append(el("div", { class: "muted small" }, `by ${row.review.reviewer}`));
  return cell;
}

function render() {
  const rows = visible();
  body.replaceChildren(...rows.map((row) => {
    const href = `/qa/asset/${encodeURIComponent(row.asset)}`;
    const changed = !firstLoad && lastState.has(row.job_id) && lastState.get(row.job_id) !== row.state;
    const fresh = !firstLoad && !lastState.has(row.job_id);
    return el("tr", { class: changed || fresh ? "flash" : null, "data-asset": row.asset, "data-state": row.state, "data-job": row.job_id },
      el("td", { class: "thumb" }, row.thumb ? el("a", { href }, el("img", { src: row.thumb, alt: "", loading: "lazy" })) : ""),
      el("td", { class: "name" }, el("a", { href }, row.asset),
        el("div", { class: "muted small" }, row.input)),
      el("td", {}, row.profile, row.requested_profile && row.requested_profile !== row.profile
        ? el("div", { class: "muted small" }, `requested: ${row.requested_profile}`) : ""),
      stateCell(row),
      el("td", {}, severityBadge(row.worst)),
      issuesCell(row),
      el("td", { class: "nowrap", title: formatTime(row.time), "data-time": row.time }, relativeTime(row.time),
        el("div", { class: "muted small" }, formatTime(row.time))),
      el("td", { class: "num" }, row.fits),
    );
  }));
  lastState = new Map(items.map((row) => [row.job_id, row.state]));
  firstLoad = false;
  empty.hidden = items.length > 0;
  shown.textContent = items.length ? `${rows.length} of ${items.length} assets` : "";
  for (const th of document.querySelectorAll("th.sortable")) {
    th.querySelector(".arrow")?.remove();
    if (th.dataset.sort === view.sort) th.append(el("span", { class: "arrow" }, view.dir > 0 ? "▲" : "▼"));
  }
  renderCounts();
}

function renderCounts() {
  const tally = {};
  for (const row of items) tally[row.state] = (tally[row.state] || 0) + 1;
  const order = ["fitted", "failed", "rejected", "approved", "running", "queued"];
  counts.replaceChildren(...order.map((state) => el("button", {
    class: `chip${view.state === state ? " active" : ""}`, "data-count": state, title: `Show ${STATE_LABELS[state].toLowerCase()} only`,
    onclick: () => { view.state = view.state === state ? "" : state; stateSelect.value = view.state; saveView(); render(); },
  }, el("span", { class: `badge st-${state}` }, STATE_LABELS[state]), el("b", {}, tally[state] || 0))));
}

for (const th of document.querySelectorAll("th.sortable")) {
  th.addEventListener("click", () => {
    const key = th.dataset.sort;
    view.dir = view.sort === key ? -view.dir : DEFAULT_DIR[key];
    view.sort = key;
    saveView();
    render();
  });
}
query.addEventListener("input", () => { view.q = query.value; saveView(); render(); });
stateSelect.addEventListener("change", () => { view.state = stateSelect.value; saveView(); render(); });
severitySelect.addEventListener("change", () => { view.severity = severitySelect.value; saveView(); render(); });

poll("/qa/api/assets", POLL_MS, (doc) => {
  items = doc.items;
  render();
  document.body.dataset.loaded = "1";
}, (status) => {
  setLive(live, status);
  if (status === "ok") {
    lastUpdate = Date.now();
    liveText.textContent = "live · updated now";
  }
});

setInterval(() => {
  if (!lastUpdate) return;
  const age = Math.round((Date.now() - lastUpdate) / 1000);
  const down = live.dataset.status === "down";
  liveText.textContent = down ? `server unreachable · last update ${age} s ago` : `live · updated ${age < 2 ? "now" : age + " s ago"}`;
  live.classList.toggle("stale", !down && age > 10);
  // Relative times age too.
  for (const cell of body.querySelectorAll("td[data-time]")) {
    cell.firstChild.textContent = relativeTime(cell.dataset.time);
  }
}, 1000);
