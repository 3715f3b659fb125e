// One asset: 3D view, previews, per-collider metrics (offending values highlighted), issues,
// downloads, and approve / reject (bearer token kept in sessionStorage).
import {
  api, el, poll, formatTime, relativeTime, formatBytes, stateBadge, severityBadge, setLive,
  token, reviewerName, ProblemError, STATE_LABELS,
} from "/qa/static/common.js";

const POLL_MS = 3000;
const asset = decodeURIComponent(location.pathname.replace(/\/+$/, "").split("/").pop());
const params = new URLSearchParams(location.search);
let jobId = params.get("job");
let detail = null;
let viewer = null;
let viewerJob = null;
let selected = null;
const issueFilter = { error: true, warning: true, info: false };
const $ = (id) => document.getElementById(id);

// Which cells an issue code is about (the metric that crossed its threshold).
const CODE_CELLS = {
  QA_LOW_COVERAGE: ["inside"],
  QA_CAPSULE_MISSES_PART: ["inside"],
  QA_OUTSIDE_FAR: ["p90"],
  QA_OVERLAP: ["overlap"],
  QA_ANIMATION_OUTSIDE: ["anim"],
  QA_ANIMATION_OVERLAP: ["anim_overlap"],
  QA_CAPSULE_OUTSIDE_MESH: ["outmesh"],
  QA_ASYMMETRIC: ["radius"],
  FIT_TOO_FEW_VERTICES: ["verts"],
  FIT_DEGENERATE_SEGMENT: ["radius"],
  FIT_RADIUS_NOT_POSITIVE: ["radius"],
};

const cm = (m) => (m === null || m === undefined ? "—" : `${(m * 100).toFixed(1)} cm`);
const pct = (f) => (f === null || f === undefined ? "—" : `${(f * 100).toFixed(0)} %`);
const short = (name) => String(name).split(/[:|]/).pop();  // joint name without its namespace
const rel = (r) => (r === null || r === undefined ? "—" : `${r.toFixed(2)} r`);

/** Parts an issue names: pointers "part A, part B" and messages "part 'A'". */
function partsOf(item) {
  const found = new Set();
  for (const m of (item.pointer || "").matchAll(/(?:^|,\s*)part ([^,]+)/g)) found.add(m[1].trim());
  for (const m of (item.message || "").matchAll(/parts? '([^']+)'(?: and '([^']+)')?/g)) {
    found.add(m[1]);
    if (m[2]) found.add(m[2]);
  }
  return [...found];
}

function url() {
  const base = `/qa/api/assets/${encodeURIComponent(asset)}`;
  return jobId ? `${base}?job=${encodeURIComponent(jobId)}` : base;
}

// ---------------------------------------------------------------------------------------------

function renderHeader() {
  const { row, job, report } = detail;
  document.title = `capfit QA · ${asset}`;
  $("title").textContent = asset;
  $("state-badge").replaceChildren(stateBadge(row.state));
  $("worst-badge").replaceChildren(row.worst ? severityBadge(row.worst) : "");
  const facts = [
    ["profile", row.profile],
    ["input", row.input],
    [job.finished_at ? "fitted" : "checked in", `${formatTime(row.time)} (${relativeTime(row.time)})`],
    ["issues", `${row.errors} errors · ${row.warnings} warnings · ${row.infos} notes`],
    ["job", job.id.slice(0, 12)],
    ["content key", row.key],
  ];
  if (report) facts.splice(2, 0, ["colliders", String(report.colliders.length)]);
  $("facts").replaceChildren(...facts.map(([k, v]) => el("span", {}, `${k} `, el("b", {}, v))));
}

function renderBanners() {
  const { job, row, is_latest, latest_job_id, report } = detail;
  const banners = [];
  if (!is_latest) {
    banners.push(el("div", { class: "banner", id: "not-latest" }, "This is an older fit of the asset; a decision here applies to this fit only. ",
      el("a", { href: `/qa/asset/${encodeURIComponent(asset)}?job=${latest_job_id}` }, "Show the latest fit →")));
  }
  if (row.state === "queued" || row.state === "running") {
    const p = job.progress || {};
    banners.push(el("div", { class: "banner info" }, `This fit is ${row.state}: ${p.stage || ""} ${Math.round((p.fraction || 0) * 100)} %. The page updates when it ends.`));
  }
  if (!report && (job.state === "failed" || job.state === "cancelled")) {
    const first = job.issues.find((i) => i.severity === "error");
    banners.push(el("div", { class: "banner" }, `This check-in ${job.state} before an asset was written`,
      first ? [": ", el("code", {}, first.code), " ", first.message] : "."));
  }
  $("banners").replaceChildren(...banners);
}

function renderPreviews() {
  const box = $("previews");
  const labels = { front: "front", side: "side", frames: "animation contact sheet" };
  const entries = Object.entries(detail.previews || {});
  if (!entries.length) {
    box.replaceChildren(el("p", { class: "muted" }, "No previews for this fit."));
    return;
  }
  entries.sort(([a], [b]) => ["front", "side", "frames"].indexOf(a) - ["front", "side", "frames"].indexOf(b));
  box.replaceChildren(...entries.map(([view, src]) => el("figure", {},
    el("img", { src, alt: `${labels[view] || view} preview`, "data-preview": view, onclick: () => lightbox(src) }),
    el("figcaption", {}, labels[view] || view))));
}

function lightbox(src) {
  const box = el("div", { class: "lightbox", onclick: () => box.remove() }, el("img", { src, alt: "" }));
  document.body.append(box);
}

async function initViewer() {
  const status = $("viewer-status");
  if (viewerJob === detail.job.id) return;
  $("stage").classList.toggle("empty", !detail.glb);
  if (!detail.glb) {
    status.textContent = detail.row.state === "queued" || detail.row.state === "running"
      ? "The 3D view appears when the fit has finished." : "No fitted asset to show.";
    return;
  }
  if (!detail.three) {
    status.replaceChildren("3D view unavailable: three.js is not installed on the server. Run ",
      el("code", {}, "npm ci"), " in ", el("code", {}, "worker/qa_web"), " (scripts/demo.sh does).");
    window.capfitViewer = { error: "three.js missing" };
    return;
  }
  viewerJob = detail.job.id;
  try {
    const { createViewer } = await import("/qa/static/viewer.js");
    viewer = await createViewer($("stage"), $("viewer-bar"), detail.glb, {
      onSelect: (part) => selectPart(part, "viewer"),
      onStatus: (text) => { status.textContent = text; status.hidden = !text; },
    });
    window.capfitViewer = viewer;
    if (selected) viewer.select(selected);
  } catch (err) {
    status.hidden = false;
    status.textContent = `The 3D view could not load: ${err.message || err}`;
    window.capfitViewer = { error: String(err.message || err) };
  }
}

function selectPart(part, from) {
  selected = part;
  for (const tr of document.querySelectorAll("#metrics tbody tr")) {
    const on = tr.dataset.part === part;
    tr.classList.toggle("selected", on);
    if (on && from === "viewer") tr.scrollIntoView({ block: "nearest", behavior: "smooth" });
  }
  if (viewer && from !== "viewer") viewer.select(part);
}

function jumpTo(clip, frame, part) {
  if (!viewer || !viewer.setClip) return;
  viewer.pause();
  viewer.setClip(clip);
  viewer.setFrame(frame);
  selectPart(part, "table");
  $("stage").scrollIntoView({ block: "nearest", behavior: "smooth" });
}

// ---------------------------------------------------------------------------------------------

function renderMetrics() {
  const table = $("metrics");
  const report = detail.report;
  if (!report) {
    table.replaceChildren();
    $("metrics-note").textContent = "no report";
    return;
  }
  const qa = report.qa || {};
  const base = qa.thresholds || {};
  const severityOf = (code) => detail.catalogue[code] || "warning";
  const issuesByPart = new Map();
  for (const item of report.issues) {
    for (const part of partsOf(item)) {
      if (!issuesByPart.has(part)) issuesByPart.set(part, []);
      issuesByPart.get(part).push(item);
    }
  }
  // Deepest overlap on a sampled frame, per part.
  const animOverlap = new Map();
  for (const clip of qa.clips || []) {
    for (const o of clip.overlaps || []) {
      for (const [me, other] of [[o.part, o.other], [o.other, o.part]]) {
        const seen = animOverlap.get(me);
        if (!seen || o.depth_rel > seen.depth_rel) animOverlap.set(me, { ...o, other });
      }
    }
  }
  const headers = [
    ["Part"], ["Joints"], ["Radius", "num", "Radius; below it the shaft length (UsdGeom.Capsule height, caps excluded)"],
    ["Verts", "num", "Member vertices used for the fit"],
    ["Inside", "num", "Share of member vertices inside the capsule (bind pose)"],
    ["Outside p90", "num", "How far member vertices stick out at p90, in radii (bind pose)"],
    ["Outside mesh", "num", "Share of the capsule's volume outside the mesh"],
    ["Overlap at bind", "", "Deepest overlap with a non-adjacent capsule at bind pose, in the smaller radius"],
    ["Worst frame", "", "The sampled animation frame where vertices stick out most (click to see it)"],
    ["Overlap in clips", "", "Deepest overlap with a non-adjacent capsule on a sampled frame (click to see it)"],
    ["Codes"],
  ];
  const head = el("thead", {}, el("tr", {}, headers.map(([h, cls, title]) => el("th", { class: cls || "", title: title || null }, h))));
  const rows = report.colliders.map((c) => {
    const m = c.qa || {};
    const bind = m.bind || { inside_fraction: c.inside_fraction, outside_p50_rel: null, outside_p90_rel: null, outside_max_rel: null,
      outside_p50_m: c.outside_p50_m, outside_p90_m: c.outside_p90_m, outside_max_m: c.outside_max_m };
    const limits = { ...base, ...((qa.part_thresholds || {})[c.part] || {}) };
    const partIssues = issuesByPart.get(c.part) || [];
    const codes = new Set([...(m.codes || []), ...partIssues.filter((i) => i.code.startsWith("FIT_") && i.severity !== "info").map((i) => i.code)]);
    const flagged = {};
    for (const code of codes) {
      for (const cell of CODE_CELLS[code] || []) {
        const sev = severityOf(code);
        const messages = partIssues.filter((i) => i.code === code).map((i) => `${code}: ${i.message}`);
        const prev = flagged[cell];
        flagged[cell] = { sev: prev && prev.sev === "error" ? "error" : sev, title: [...(prev ? [prev.title] : []), ...(messages.length ? messages : [code])].join("\n") };
      }
    }
    const td = (key, content, sub, title, cls = "num") => {
      const flag = flagged[key];
      return el("td", { class: `${cls} nowrap${flag ? ` hl-${flag.sev}` : ""}`, "data-cell": key,
        "data-flag": flag ? flag.sev : null, title: flag ? `${flag.title}${title ? `\n(${title})` : ""}` : title || null },
      content, sub ? el("span", { class: "sub" }, sub) : "");
    };
    const jump = (text, clip, frame) => el("a", { href: "#", class: "jump", title: `Show ${clip} frame ${frame} in the 3D view`,
      onclick: (e) => { e.preventDefault(); e.stopPropagation(); jumpTo(clip, frame, c.part); } }, text);
    const ov = m.bind_overlap;
    const overlapOther = ov ? (ov.part === c.part ? ov.other : ov.part) : null;
    const anim = m.animation;
    const ao = animOverlap.get(c.part);
    const sev = m.severity || "ok";
    const colours = { ok: "var(--ok)", warning: "var(--warning)", error: "var(--error)" };
    const p50 = bind.outside_p50_rel > 0.005 ? bind.outside_p50_rel : 0;
    let growth = anim && bind.outside_p90_rel !== null ? anim.outside_p90_rel - bind.outside_p90_rel : null;
    if (growth !== null && Math.abs(growth) < 0.005) growth = 0;
    return el("tr", { "data-part": c.part, "data-severity": sev, onclick: () => selectPart(c.part, "table") },
      el("td", { class: "nowrap" }, el("span", { class: "sevdot", style: `background:${colours[sev]}` }), el("b", {}, c.part),
        c.adjusted ? el("span", { class: "sub", title: "an override or profile option changed this fit" }, "adjusted") : ""),
      el("td", { class: "small nowrap", title: `${c.head_joint} → ${c.tail_joint}` }, short(c.head_joint), el("span", { class: "sub" }, `→ ${short(c.tail_joint)}`)),
      td("radius", cm(c.radius_m), `len ${cm(c.height_m)}`),
      td("verts", String(c.vertex_count)),
      td("inside", pct(bind.inside_fraction), p50 ? `median ${rel(p50)} out` : "",
        `minimum ${pct(limits.inside_fraction_min)}; missed when under ${pct(limits.miss_inside_fraction_max)} with the median over ${rel(limits.miss_outside_p50_rel_min)} out`),
      td("p90", rel(bind.outside_p90_rel), `${cm(bind.outside_p90_m)} · max ${rel(bind.outside_max_rel)}`,
        `maximum ${rel(limits.outside_p90_rel_max)}`),
      td("outmesh", pct(m.outside_mesh_fraction), "", `maximum ${pct(limits.capsule_outside_mesh_max)}`),
      td("overlap", ov ? rel(ov.depth_rel) : "—", ov ? `with ${overlapOther}` : "", `maximum ${rel(limits.overlap_rel_max)}`, ""),
      td("anim", anim ? jump(`${anim.clip} @ ${anim.frame}`, anim.clip, anim.frame) : "—",
        anim ? `p90 ${rel(anim.outside_p90_rel)}${growth === null ? "" : `, ${growth >= 0 ? "+" : ""}${growth.toFixed(2)} vs bind`}` : "",
        `growth over the bind pose: maximum ${rel(limits.animation_outside_growth_max)}`, ""),
      td("anim_overlap", ao ? jump(`${rel(ao.depth_rel)} with ${ao.other}`, ao.clip, ao.frame) : "—",
        ao ? `${ao.clip} @ ${ao.frame}` : "", `maximum ${rel(limits.animation_overlap_rel_max)}`, ""),
      el("td", { class: "small mono" }, [...codes].map((code) => el("div", {}, code.replace(/^QA_/, "")))),
    );
  });
  for (const missing of qa.missing_parts || []) {
    rows.push(el("tr", { class: "missing", "data-part": missing.part, "data-missing": "1" },
      el("td", {}, el("b", {}, missing.part)),
      el("td", { colspan: headers.length - 2 }, `no collider: ${missing.reason}${missing.required ? " (required part)" : ""}`),
      el("td", { class: "small mono" }, "MISSING_PART")));
  }
  table.replaceChildren(head, el("tbody", {}, rows));
  $("limits").textContent = `Limits: inside ≥ ${pct(base.inside_fraction_min)} · outside p90 ≤ ${rel(base.outside_p90_rel_max)} · outside mesh ≤ ${pct(base.capsule_outside_mesh_max)} · overlap ≤ ${rel(base.overlap_rel_max)} at bind, ≤ ${rel(base.animation_overlap_rel_max)} in clips · p90 growth in clips ≤ ${rel(base.animation_outside_growth_max)}${Object.keys(qa.part_thresholds || {}).length ? " · some parts have their own limits (hover a value)" : ""}. r = the capsule's radius.`;
  const flaggedCount = table.querySelectorAll("td[data-flag]").length;
  $("metrics-note").textContent = `${report.colliders.length} capsules · ${flaggedCount} offending value${flaggedCount === 1 ? "" : "s"} highlighted · click a row to find the capsule`;
  if (selected) selectPart(selected, "table");
}

function renderIssues() {
  const list = $("issues");
  const items = detail.job.issues;
  const tally = { error: 0, warning: 0, info: 0 };
  for (const i of items) tally[i.severity] += 1;
  const filters = $("issue-filters");
  const shown = issueFilter;
  filters.replaceChildren(...["error", "warning", "info"].map((sev) => el("button", {
    class: `chip${shown[sev] ? " active" : ""}`, title: `Show or hide the ${sev === "info" ? "notes" : sev + "s"}`,
    "data-filter": sev, onclick: () => { issueFilter[sev] = !issueFilter[sev]; renderIssues(); },
  }, severityBadge(sev), el("b", {}, tally[sev]))));
  const visible = items.filter((i) => shown[i.severity]);
  visible.sort((a, b) => ({ error: 0, warning: 1, info: 2 }[a.severity] - { error: 0, warning: 1, info: 2 }[b.severity]));
  if (!visible.length) {
    list.replaceChildren(el("li", { class: "muted", style: "display:block" }, items.length ? "Only notes (show them above)." : "No issues."));
    return;
  }
  list.replaceChildren(...visible.map((item) => {
    const parts = partsOf(item);
    return el("li", { class: parts.length ? "clickable" : "", "data-code": item.code, "data-severity": item.severity,
      onclick: parts.length ? () => selectPart(parts[0], "issue") : null, title: parts.length ? `Find ${parts.join(", ")}` : null },
    severityBadge(item.severity),
    el("a", { class: "mono", href: `/v1/issues/${item.code}`, target: "_blank", onclick: (e) => e.stopPropagation() }, item.code),
    el("span", {}, item.message, item.pointer || item.file ? el("span", { class: "pointer" }, [item.pointer, item.file].filter(Boolean).join(" · ")) : ""));
  }));
}

function renderCharacter() {
  const report = detail.report;
  const box = $("character");
  if (!report) { box.replaceChildren(el("p", { class: "muted" }, "No report.")); return; }
  const qa = report.qa || {};
  const t = qa.thresholds || {};
  const stage = report.stage;
  const rows = [
    ["Profile", [el("b", {}, report.profile.name), report.profile.reason ? el("div", { class: "small muted" }, report.profile.reason) : ""]],
    ["Stage", `${stage.up_axis}-up · ${+stage.meters_per_unit.toPrecision(6)} m/unit · ${(stage.height * stage.meters_per_unit).toFixed(2)} m tall`],
    ["Rig", `${stage.joint_count} joints · ${stage.mesh_count} mesh${stage.mesh_count === 1 ? "" : "es"} · ${stage.vertex_count.toLocaleString()} vertices`],
    ["Clips", stage.clips.length ? stage.clips.map((c) => `${c.name} (${c.frames} f)`).join(", ") : "none"],
  ];
  if (qa.volume) {
    const v = qa.volume;
    const bad = v.ratio < t.volume_ratio_min || v.ratio > t.volume_ratio_max;
    rows.push(["Volume", el("span", { "data-volume": v.ratio.toFixed(3) },
      el("span", { class: bad ? "warn" : "" }, `capsules ${v.ratio.toFixed(2)}× the mesh`),
      el("div", { class: "small muted" }, `expected ${t.volume_ratio_min}–${t.volume_ratio_max} (${v.method})`))]);
  }
  if (qa.symmetry && qa.symmetry.length) {
    const limit = t.symmetry_ratio_max || 1.15;
    const spread = (s) => Math.max(s.radius_ratio, 1 / s.radius_ratio, s.length_ratio ? Math.max(s.length_ratio, 1 / s.length_ratio) : 1);
    const off = qa.symmetry.filter((s) => spread(s) > limit);
    rows.push(["Symmetry", el("div", { title: qa.symmetry.map((s) => `${s.left} / ${s.right}: radius ${s.radius_ratio.toFixed(3)}${s.length_ratio ? `, length ${s.length_ratio.toFixed(3)}` : ""}`).join("\n") },
      off.length ? off.map((s) => el("div", { class: "warn" }, `${s.left} / ${s.right}: r ${s.radius_ratio.toFixed(2)}${s.length_ratio ? ` · len ${s.length_ratio.toFixed(2)}` : ""}`))
        : `${qa.symmetry.length} mirrored pairs within ${limit}×`)]);
  }
  if (qa.missing_parts && qa.missing_parts.length) {
    rows.push(["Missing", qa.missing_parts.map((m) => `${m.part} (${m.reason})`).join(", ")]);
  }
  if (report.timings && report.timings.total_s) rows.push(["Fit time", `${report.timings.total_s.toFixed(2)} s`]);
  box.replaceChildren(el("dl", { class: "kv" }, rows.flatMap(([k, v]) => [el("dt", {}, k), el("dd", {}, v)])));
}

function renderDownloads() {
  const box = $("downloads");
  if (!detail.files.length) { box.replaceChildren(el("p", { class: "muted" }, "Nothing to download yet.")); return; }
  const links = [];
  if (detail.glb) links.push(el("a", { href: `${detail.glb}?download=1`, "data-download": "glb" }, el("b", {}, `${asset}.glb`), el("span", {}, "mesh + capsules, animated")));
  if (detail.zip) links.push(el("a", { href: detail.zip, "data-download": "zip" }, el("b", {}, `${asset}.zip`), el("span", {}, "the whole asset folder")));
  for (const f of detail.files) {
    links.push(el("a", { href: f.url, "data-download": f.name }, f.name, el("span", {}, formatBytes(f.size))));
  }
  box.replaceChildren(...links);
}

function renderHistory() {
  const table = $("history");
  const head = el("thead", {}, el("tr", {}, ["Checked in", "State", "Content key", "Input", ""].map((h) => el("th", {}, h))));
  const rows = detail.history.map((h) => el("tr", { class: h.job_id === detail.job.id ? "selected" : "" },
    el("td", { title: formatTime(h.created_at) }, `${formatTime(h.created_at)} (${relativeTime(h.created_at)})`),
    el("td", {}, stateBadge(h.display_state)),
    el("td", { class: "mono" }, h.key),
    el("td", {}, h.input),
    el("td", {}, h.job_id === detail.job.id ? el("span", { class: "muted" }, "shown") :
      el("a", { href: `/qa/asset/${encodeURIComponent(asset)}?job=${h.job_id}` }, "view"))));
  table.replaceChildren(head, el("tbody", {}, rows));
}

// ---- review ------------------------------------------------------------------------------

function renderDecision() {
  const box = $("decision");
  const review = detail.review;
  const reviewable = !!detail.report && ["succeeded", "failed"].includes(detail.job.state);
  if (review) {
    box.replaceChildren(el("div", { class: `decision ${review.status}`, "data-review": review.status },
      el("div", { class: "what" }, review.status === "approved" ? "✓ Approved" : "✗ Rejected"),
      el("div", { class: "small" }, `by ${review.reviewer} · ${formatTime(review.time)}`),
      review.comment ? el("div", { class: "comment" }, review.comment) : ""));
  } else {
    box.replaceChildren(el("div", { class: `decision ${reviewable ? "none" : "na"}`, "data-review": "none" },
      el("div", { class: "what" }, reviewable ? "Needs review" : STATE_LABELS[detail.row.state] || detail.row.state),
      el("div", { class: "small" }, reviewable ? "No decision yet for this fit." : "There is no fitted asset to review yet.")));
  }
  for (const id of ["approve", "reject"]) $(id).disabled = !reviewable;
  $("review-form").hidden = !reviewable;
  const saved = !!token.get();
  $("token-row").hidden = saved;
  $("token-saved").hidden = !saved;
}

async function decide(status) {
  const message = $("review-message");
  message.className = "";
  message.textContent = "";
  const reviewer = $("reviewer").value.trim();
  const comment = $("comment").value.trim();
  const typed = $("token").value.trim();
  if (!reviewer) { message.className = "error"; message.textContent = "Enter your name."; $("reviewer").focus(); return; }
  if (status === "rejected" && !comment) { message.className = "error"; message.textContent = "Say what is wrong to reject."; $("comment").focus(); return; }
  if (typed) token.set(typed);
  reviewerName.set(reviewer);
  const headers = { "Content-Type": "application/json" };
  if (token.get()) headers.Authorization = `Bearer ${token.get()}`;
  for (const id of ["approve", "reject"]) $(id).disabled = true;
  try {
    const got = await api(`/qa/api/jobs/${encodeURIComponent(detail.job.id)}/review`, {
      method: "POST", headers, body: JSON.stringify({ status, reviewer, comment }),
    });
    detail.review = got.doc.review;
    detail.row = got.doc.row;
    $("token").value = "";
    $("comment").value = "";
    renderDecision();
    renderHeader();
    message.className = "ok";
    message.textContent = `${status === "approved" ? "Approved" : "Rejected"}: recorded in colliders.usda and the job record.`;
    pollHandle.refresh();
  } catch (err) {
    message.className = "error";
    if (err instanceof ProblemError && err.status === 401) {
      token.clear();
      message.textContent = "The API token is missing or wrong. Enter it and try again.";
      renderDecision();
      $("token").focus();
    } else {
      message.textContent = err instanceof ProblemError ? `${err.code}: ${err.message}` : `Could not record the decision: ${err.message}`;
      renderDecision();
    }
  }
}

$("reviewer").value = reviewerName.get();
$("approve").addEventListener("click", () => decide("approved"));
$("reject").addEventListener("click", () => decide("rejected"));
$("forget-token").addEventListener("click", (e) => { e.preventDefault(); token.clear(); renderDecision(); });

// ---- load and follow ----------------------------------------------------------------------

let lastJobState = null;
function onDetail(doc) {
  const first = !detail;
  const jobChanged = detail && detail.job.id !== doc.job.id;
  const ended = lastJobState && lastJobState !== doc.job.state;
  detail = doc;
  if (!jobId) jobId = doc.job.id;  // pin the fit shown; a newer one gets a banner
  lastJobState = doc.job.state;
  renderHeader();
  renderBanners();
  renderDecision();
  if (first || jobChanged || ended) {
    renderPreviews();
    renderMetrics();
    renderIssues();
    renderCharacter();
    renderDownloads();
    initViewer();
  }
  renderHistory();
  document.body.dataset.loaded = "1";
}

const live = $("live");
const pollHandle = poll(url, POLL_MS, onDetail, (status, err) => {
  setLive(live, status);
  $("live-text").textContent = status === "ok" ? "live" : (err && err.status === 404 ? "no such asset" : "server unreachable");
  if (err && err.status === 404 && !detail) {
    $("title").textContent = asset;
    $("banners").replaceChildren(el("div", { class: "banner" }, `No asset named ${asset}. `, el("a", { href: "/qa/" }, "All assets")));
    $("viewer-status").textContent = "";
  }
});
