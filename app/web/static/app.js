// cogrl dashboard: the little JavaScript the pages need. Writes go to the API itself with the
// session cookie and the CSRF header; live parts of a page are HTML fragments polled from the
// server while something runs (no framework, nothing fetched from elsewhere).
"use strict";

const CSRF = {"X-Cogrl-Csrf": "1"};

async function api(method, url, body) {
  const init = {method, headers: {...CSRF}, credentials: "same-origin"};
  if (body !== undefined) { init.headers["Content-Type"] = "application/json"; init.body = JSON.stringify(body); }
  const resp = await fetch(url, init);
  let data = null;
  try { data = await resp.json(); } catch (e) { data = null; }
  if (resp.status === 401 && !url.startsWith("/v1/session")) {
    location.href = "/login?next=" + encodeURIComponent(location.pathname + location.search);
  }
  return {status: resp.status, ok: resp.ok, data};
}

function message(data) {
  if (!data) return "request failed";
  if (typeof data.message === "string") return data.message;
  if (typeof data.detail === "string") return data.detail;
  return JSON.stringify(data.detail || data);
}

// A swap between a button's mousedown and mouseup would turn the click into a click on the
// container: no swap while the pointer was pressed in the last second.
let lastPress = 0;
document.addEventListener("pointerdown", () => { lastPress = Date.now(); }, true);

// Poll an element's data-poll URL and swap its content while data-live is "1" inside it.
function poll(el) {
  const every = parseInt(el.dataset.every || "1500", 10);
  async function tick() {
    if (!el.querySelector("[data-live='1']")) return;  // nothing running: stop
    if (Date.now() - lastPress < 1000) { setTimeout(tick, 300); return; }
    try {
      const resp = await fetch(el.dataset.poll, {credentials: "same-origin", headers: {"Accept": "text/html"}});
      if (resp.redirected && resp.url.includes("/login")) { location.href = resp.url; return; }
      const html = resp.ok ? await resp.text() : null;
      if (html !== null && Date.now() - lastPress >= 1000) el.innerHTML = html;
    } catch (e) { /* the server is briefly away: try again */ }
    setTimeout(tick, every);
  }
  setTimeout(tick, every);
}

document.addEventListener("click", async (ev) => {
  const btn = ev.target.closest("[data-cancel-job]");
  if (btn) {
    ev.preventDefault();
    btn.disabled = true;
    const r = await api("POST", `/v1/jobs/${btn.dataset.cancelJob}/cancel`);
    btn.textContent = r.ok ? "cancelling…" : message(r.data);
    const live = btn.closest("[data-poll]");
    if (live && !live.querySelector("[data-live='1']")) location.reload();
  }
  const out = ev.target.closest("[data-logout]");
  if (out) {
    ev.preventDefault();
    await api("DELETE", "/v1/session");
    location.href = "/login";
  }
});

window.addEventListener("DOMContentLoaded", () => {
  document.querySelectorAll("[data-poll]").forEach(poll);
  const login = document.getElementById("login-form");
  if (login) login.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const err = document.getElementById("login-error");
    err.textContent = "";
    const r = await api("POST", "/v1/session", {key: login.elements.key.value.trim()});
    if (r.ok) location.href = login.dataset.next || "/cases";
    else err.textContent = message(r.data);
  });
  const cycle = document.getElementById("cycle-form");
  if (cycle) cycle.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const body = {};
    const f = cycle.elements;
    if (f.env_steps.value) body.budget = {env_steps: Number(f.env_steps.value)};
    for (const k of ["restarts", "cases", "candidates_per_case", "candidate_env_steps"]) if (f[k].value) body[k] = Number(f[k].value);
    const err = document.getElementById("cycle-error");
    err.textContent = "";
    const r = await api("POST", "/v1/self-learning/runs", body);
    if (r.ok) location.reload(); else err.textContent = `${r.status}: ${message(r.data)}`;
  });
  document.querySelectorAll("[data-cancel-cycle]").forEach((b) => b.addEventListener("click", async () => {
    b.disabled = true;
    const r = await api("POST", `/v1/self-learning/runs/${b.dataset.cancelCycle}/cancel`);
    if (r.ok) location.reload(); else b.textContent = message(r.data);
  }));
  const job = document.getElementById("job-form");
  if (job) setupJobForm(job);
});

// --- the new-job form ------------------------------------------------------------------------

function setupJobForm(form) {
  const presets = JSON.parse(document.getElementById("presets").textContent);
  const preset = form.elements.preset;
  const algorithm = form.elements.algorithm;

  function applyPreset() {
    const p = presets[preset.value] || {};
    form.querySelectorAll("[data-scenario]").forEach((input) => {
      const v = p[input.dataset.name];
      input.dataset.preset = v === undefined ? "" : String(v);
      input.value = v === undefined ? "" : String(v);
    });
  }
  function showHyperparameters() {
    const name = algorithm.value === "auto" ? form.dataset.defaultAlgorithm : algorithm.value;
    form.querySelectorAll("fieldset[data-algorithm]").forEach((fs) => {
      const on = fs.dataset.algorithm === name;
      fs.hidden = !on;
      fs.disabled = !on;
    });
    form.querySelectorAll(".auto-note").forEach((n) => { n.hidden = algorithm.value !== "auto"; });
  }
  preset.addEventListener("change", applyPreset);
  algorithm.addEventListener("change", showHyperparameters);
  applyPreset();
  showHyperparameters();

  function value(input) {
    const raw = input.value.trim();
    if (raw === "") return undefined;
    if (input.dataset.type === "bool") return raw === "true";
    if (input.dataset.type === "int" || input.dataset.type === "float") {
      const n = Number(raw);
      return Number.isFinite(n) ? n : raw;  // not a number: the API says so, next to the field
    }
    if (input.dataset.type === "categorical") { const n = Number(raw); return Number.isFinite(n) ? n : raw; }
    return raw;
  }

  function body() {
    // A blank budget is left out: cognitive control proposes one (selection.budget).
    const out = {};
    if (preset.value) out.preset = preset.value;
    form.querySelectorAll("[data-path]").forEach((input) => {
      if (input.closest("fieldset") && input.closest("fieldset").disabled) return;
      let v = value(input);
      if (v === undefined) return;
      // With a preset, send only what differs from it: the preset stands for the rest.
      if (preset.value && input.dataset.scenario !== undefined && input.value.trim() === input.dataset.preset) return;
      const path = input.dataset.path.split(".");
      let node = out;
      for (const p of path.slice(0, -1)) node = node[p] = node[p] || {};
      node[path[path.length - 1]] = v;
    });
    // "none" in the target field is the API's `"target": "none"`: train to the cap.
    if (out.target && String(out.target.success_rate).toLowerCase() === "none") out.target = "none";
    return out;
  }

  function clearErrors() {
    form.querySelectorAll(".field.invalid").forEach((f) => f.classList.remove("invalid"));
    form.querySelectorAll(".field .error").forEach((e) => { e.textContent = ""; });
    document.getElementById("form-error").textContent = "";
  }

  // A union's errors name each member it tried (target.TargetIn.success_rate beside
  // target.literal['none']): the field is the path without those names, and the refusal of a
  // member the value was not meant for is noise when another error names the same field.
  const MEMBER = /^(literal\[.*\]|[A-Z]\w*)$/;
  const fieldPath = (loc) => (loc || []).filter((p) => p !== "body" && !MEMBER.test(String(p))).join(".");
  function relevant(items) {
    return items.filter((e) => !(
      e.type === "literal_error" && (e.loc || []).some((p) => String(p).startsWith("literal["))
      && items.some((o) => o !== e && fieldPath(o.loc).startsWith(fieldPath(e.loc)))));
  }

  function showErrors(data) {
    const general = [];
    const items = relevant(Array.isArray(data && data.errors) ? data.errors : []);
    for (const e of items) {
      const path = fieldPath(e.loc);
      // A field's own error, or the nearest field above it (task.kind → task.kind; hyperparameters.lr).
      let el = null;
      const parts = path.split(".");
      // Every algorithm has its own fieldset (several have an `lr`): only the one shown counts.
      const shown = (sel) => Array.from(form.querySelectorAll(sel)).find((x) => !x.closest("fieldset[disabled]")) || null;
      for (let i = parts.length; i > 0 && !el; i--) el = shown(`[data-error-for="${parts.slice(0, i).join(".")}"]`);
      if (el) { el.textContent = (el.textContent ? el.textContent + "; " : "") + e.msg; el.closest(".field").classList.add("invalid"); }
      else general.push(`${path || "body"}: ${e.msg}`);
    }
    if (!items.length) general.push(message(data));
    document.getElementById("form-error").textContent = general.join("; ");
    const first = form.querySelector(".field.invalid input, .field.invalid select");
    if (first) first.focus();
  }

  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    clearErrors();
    const submit = form.querySelector("button[type=submit]");
    submit.disabled = true;
    try {
      const r = await api("POST", "/v1/jobs", body());
      if (r.status === 202) { location.href = `/jobs/${r.data.id}`; return; }
      showErrors(r.data);
    } finally { submit.disabled = false; }
  });
}
