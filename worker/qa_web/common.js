// Shared helpers of the capfit QA pages (no dependencies).

export const STATE_LABELS = {
  queued: "Queued",
  running: "Running",
  fitted: "Needs review",
  failed: "Failed",
  approved: "Approved",
  rejected: "Rejected",
  cancelled: "Cancelled",
};

export const SEVERITY_LABELS = { ok: "OK", warning: "Warning", error: "Error", info: "Info" };

/** A problem document (RFC 9457) returned by the API, as an Error. */
export class ProblemError extends Error {
  constructor(status, doc) {
    super((doc && (doc.detail || doc.title)) || `HTTP ${status}`);
    this.status = status;
    this.doc = doc || {};
    this.code = this.doc.code || "";
  }
}

/** fetch + JSON with problem documents turned into ProblemError. */
export async function api(url, options = {}) {
  const response = await fetch(url, options);
  if (response.status === 304) return null;
  const text = await response.text();
  let doc = null;
  try { doc = text ? JSON.parse(text) : null; } catch { doc = null; }
  if (!response.ok) throw new ProblemError(response.status, doc);
  return { doc, etag: response.headers.get("ETag") };
}

/** Poll ``url`` (a string, or a function giving one) every ``ms`` with If-None-Match;
 * ``onData(doc)`` only when the answer changed. */
export function poll(url, ms, onData, onStatus) {
  let etag = null;
  let stopped = false;
  async function tick() {
    if (stopped) return;
    try {
      const headers = etag ? { "If-None-Match": etag } : {};
      const got = await api(typeof url === "function" ? url() : url, { headers, cache: "no-store" });
      if (got) { etag = got.etag; onData(got.doc); }
      onStatus && onStatus("ok");
    } catch (err) {
      onStatus && onStatus("down", err);
    }
    if (!stopped) setTimeout(tick, ms);
  }
  tick();
  return { stop() { stopped = true; }, refresh() { etag = null; } };
}

/** ``el("a", {href: "/", class: "x"}, "text", child)``. */
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs || {})) {
    if (value === null || value === undefined || value === false) continue;
    if (key === "class") node.className = value;
    else if (key === "dataset") Object.assign(node.dataset, value);
    else if (key.startsWith("on") && typeof value === "function") node.addEventListener(key.slice(2), value);
    else if (key === "html") node.innerHTML = value;
    // CSSOM, not a style attribute: the Content-Security-Policy refuses inline style attributes.
    else if (key === "style") node.style.cssText = String(value);
    else node.setAttribute(key, value === true ? "" : String(value));
  }
  for (const child of children.flat()) {
    if (child === null || child === undefined || child === false) continue;
    node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return node;
}

export function stateBadge(state, extra = "") {
  const label = STATE_LABELS[state] || state;
  return el("span", { class: `badge st-${state}`, title: extra || null, "data-state": state }, label);
}

export function severityBadge(severity) {
  if (!severity) return el("span", { class: "badge sev-none plain" }, "—");
  return el("span", { class: `badge sev-${severity}`, "data-severity": severity },
    SEVERITY_LABELS[severity] || severity);
}

export function formatTime(iso) {
  if (!iso) return "";
  const date = new Date(iso);
  return date.toLocaleString(undefined, {
    year: "numeric", month: "short", day: "2-digit", hour: "2-digit", minute: "2-digit",
    second: "2-digit",
  });
}

export function relativeTime(iso, now = Date.now()) {
  if (!iso) return "";
  const seconds = Math.round((now - new Date(iso).getTime()) / 1000);
  if (seconds < 5) return "just now";
  if (seconds < 60) return `${seconds} s ago`;
  const minutes = Math.round(seconds / 60);
  if (minutes < 60) return `${minutes} min ago`;
  const hours = Math.round(minutes / 60);
  if (hours < 48) return `${hours} h ago`;
  return `${Math.round(hours / 24)} d ago`;
}

export function formatBytes(n) {
  if (n < 1024) return `${n} B`;
  if (n < 1024 * 1024) return `${(n / 1024).toFixed(1)} KiB`;
  return `${(n / 1024 / 1024).toFixed(1)} MiB`;
}

// The bearer token lives in sessionStorage (this tab only); the reviewer's name in localStorage.
const TOKEN_KEY = "capfit.qa.token";
const REVIEWER_KEY = "capfit.qa.reviewer";
// The asset files (/qa/files/...) may need the token too (CAPFIT_READ_TOKEN_REQUIRED): <img>
// and download links cannot send a header, so a saved token is also a cookie for that path only
// (SameSite=Strict: no other site's page sends it; the server never takes it for a write).
const READ_COOKIE = "capfit_token";
function setReadCookie(value) {
  const attrs = "; path=/qa/files; SameSite=Strict" + (location.protocol === "https:" ? "; Secure" : "");
  document.cookie = value ? `${READ_COOKIE}=${encodeURIComponent(value)}${attrs}`
    : `${READ_COOKIE}=; Max-Age=0${attrs}`;
}
export const token = {
  get: () => sessionStorage.getItem(TOKEN_KEY) || "",
  set: (value) => { sessionStorage.setItem(TOKEN_KEY, value); setReadCookie(value); },
  clear: () => { sessionStorage.removeItem(TOKEN_KEY); setReadCookie(""); },
};
export const reviewerName = {
  get: () => localStorage.getItem(REVIEWER_KEY) || "",
  set: (value) => localStorage.setItem(REVIEWER_KEY, value),
};

export function setLive(node, status) {
  if (!node) return;
  node.classList.toggle("down", status === "down");
  node.dataset.status = status;
}
