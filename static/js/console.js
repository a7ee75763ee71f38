// The navigation console (clinician).  Directions in the world frame of CONTRACT.md:
// +x patient right, +y anterior, +z head.  The API is SI; the page shows deg and mT.
import { api, EP, DEG, fmt, freshness, startClockProbe, staleWords, requireLogin, logout, stopWithWords, isTyping, ownsArrows, say, holdsLease, leaseWords, loginLease, startTelemetryWorker, acquireBody, commandSeq, idempotencyKey, fieldVector,
  renderAlarms, unit, norm, angleBetween, ApiError } from "./api.js";

const $ = (id) => document.getElementById(id);
const AXIAL = {
  anterior: [0, 1, 0], posterior: [0, -1, 0], left: [-1, 0, 0], right: [1, 0, 0],
  "anterior-left": [-1, 1, 0], "anterior-right": [1, 1, 0],
  "posterior-left": [-1, -1, 0], "posterior-right": [1, -1, 0],
};
const MOTION_ROLES = ["clinician"];                  // field targets (CONTRACT.md)
const LEASE_ROLES = ["clinician", "service", "admin"]; // take control, reset after STOP

const S = {
  vectors: null, replaceAsked: null,  // the saved vectors by name; a name asked to replace
  me: null, cfg: null, state: null, fresh: freshness(), stale: null, latched: null,
  chosen: [0, 1, 0], tiltDeg: 0, axial: "anterior", plan: null, planFor: null,
  move: null, choiceSeq: null, worker: null,
  planSeq: 0, planKey: null, going: false, releasing: false, sceneStops: 0,
  metrics: { presetClickAt: null, previewAt: null, goClickAt: null, goAnsweredAt: null, firstMotionAt: null },
};
window.__mns = S; // for the browser tests and for debugging

// ---------------------------------------------------------------------------- direction
function fromAngles(azDeg, elDeg) {
  const a = azDeg / DEG, e = elDeg / DEG;
  return [-Math.cos(e) * Math.sin(a), Math.cos(e) * Math.cos(a), Math.sin(e)];
}
function toAngles(d) {
  const u = unit(d);
  return [Math.atan2(-u[0], u[1]) * DEG, Math.asin(Math.max(-1, Math.min(1, u[2]))) * DEG];
}
const magnitude = () => {
  const r = document.querySelector("input[name=magnitude]:checked") || document.querySelector("input[name=magnitude]");
  r.checked = true;  // one is always chosen
  return Number(r.value);
};

function choose(d, { fromGizmo = false, source = "", keepPreset = false } = {}) {
  if (!d || !(norm(d) > 0)) return;
  S.chosen = unit(d);
  S.replaceAsked = null;  // a replace asked for another choice is not this one's
  const [az, el] = toAngles(S.chosen);
  $("azimuth").value = Math.round(az);
  $("elevation").value = Math.round(el);
  $("chosen").textContent = `az ${fmt(az, 0)}°, el ${fmt(el, 0)}°  (x ${fmt(S.chosen[0], 2)}, y ${fmt(S.chosen[1], 2)}, z ${fmt(S.chosen[2], 2)})`;
  invalidatePlan(source ? `Direction from ${source}; preview it before Go.` : "");
  // a preset's button shows its direction only while it is the choice (review)
  if (!keepPreset) {
    for (const o of document.querySelectorAll("[data-preset]")) o.setAttribute("aria-pressed", "false");
  }
  if (!fromGizmo) sceneSend(EP.sceneChoice, { direction: S.chosen });
}

// The scene's posts (the gizmo's direction, the ghost): one at a time per endpoint, the
// newest waiting (latest wins, in order). A held arrow key makes about 30 choices a
// second; unbounded, their posts filled the browser's six connections to the console on
// a slow link and a STOP queued behind them (review). The ghost's posts in order also
// keep an old plan from being shown after its null.
const sceneSlots = {};
function sceneSend(ep, body, onError = null) {
  const slot = sceneSlots[ep] || (sceneSlots[ep] = { busy: false, next: null });
  slot.next = { body, onError };
  if (slot.busy) return;
  slot.busy = true;
  (async () => {
    while (slot.next) {
      const { body: b, onError: f } = slot.next;
      slot.next = null;
      try { await api(ep, { method: "POST", body: b }); } catch (e) { if (f) f(e); }
    }
    slot.busy = false;
  })();
}

function presetDirection(name) {
  if (name === "head") return [0, 0, 1];
  if (name === "feet") return [0, 0, -1];
  const a = unit(AXIAL[name]);
  const t = S.tiltDeg / DEG;
  return [Math.cos(t) * a[0], Math.cos(t) * a[1] + 0, Math.cos(t) * a[2] + Math.sin(t)];
}

function invalidatePlan(text = "") {
  if (S.plan) sceneSend(EP.scenePlan, { plan: null });
  S.planSeq += 1;  // a preview still on its way is for the old choice: it is dropped
  S.plan = null; S.planFor = null; S.planKey = null;
  $("eta").textContent = "–";
  if (text) say($("plan-msg"), text);
  refreshControls();
}

// ---------------------------------------------------------------------------- controls
function canCommand() { return S.me && MOTION_ROLES.includes(S.me.role) && !loginLease.ended; }
function canHoldLease() { return S.me && LEASE_ROLES.includes(S.me.role) && !loginLease.ended; }
function holdLease() { return holdsLease(S.state, S.me); }

function refreshControls() {
  const blocked = S.stale !== false || !canCommand();
  for (const el of document.querySelectorAll("[data-motion]")) el.disabled = blocked;
  for (const el of document.querySelectorAll("[data-lease]")) el.disabled = S.stale !== false || !canHoldLease();
  // latched (a STOP or a fault awaits its reset): the server refuses a move (423), so Go
  // waits for the reset; a preview may still be looked at
  $("go").disabled = blocked || !!S.latched || !S.plan || !!S.move || S.going;
  const why = (S.state && S.state.latch_reason) || "STOP pressed";
  $("go").title = S.latched && !blocked ? `Latched (${why}): Reset first (take control first).` : "";
  $("stop").disabled = false; // never
}

function showError(el, e) {
  let t = e instanceof ApiError ? `${e.message} (${e.code})` : String(e.message || e);
  const n = e instanceof ApiError && e.detail && e.detail.nearest_feasible_direction;
  if (n) {
    const [az, el2] = toAngles(n);
    t += ` Nearest reachable: az ${fmt(az, 0)}°, el ${fmt(el2, 0)}°.`;
  }
  const weaker = e instanceof ApiError && e.detail && e.detail.reachable_magnitude_T;
  say(el, t, "err");
  if (el.id !== "plan-msg") return;
  // one click to adopt the offer; the clinician still previews it (ghost and ETA) before Go
  if (n) {
    const b = document.createElement("button");
    b.id = "aim-nearest"; b.type = "button"; b.textContent = "Aim there";
    b.addEventListener("click", () => choose(n, { source: "the nearest reachable direction" }));
    el.append(" ", b);
  }
  const radio = weaker && [...document.querySelectorAll("input[name=magnitude]")]
    .find((r) => Math.abs(Number(r.value) - weaker) < 1e-6);
  if (radio) {
    const b = document.createElement("button");
    b.id = "use-weaker"; b.type = "button"; b.textContent = `Use ${fmt(weaker * 1000, 0)} mT`;
    b.addEventListener("click", () => { radio.checked = true; invalidatePlan(`Strength ${fmt(weaker * 1000, 0)} mT; preview again.`); });
    el.append(" ", b);
  }
}

async function preview() {
  S.metrics.previewAt = performance.now();
  say($("plan-msg"), "Planning…");
  await pollChoice();  // a gizmo turn not yet polled is the choice this preview is for
  const seq = ++S.planSeq;
  const body = { direction: S.chosen, magnitude_T: magnitude() };
  try {
    const plan = await api(EP.plan, { method: "POST", body });
    if (seq !== S.planSeq) return;  // the choice changed, or a newer preview: not this one
    if (plan && plan.success === false) throw new ApiError(422, "unreachable", plan.reason || "unreachable", plan);
    S.plan = plan; S.planFor = body; S.planKey = idempotencyKey();
    const eta = plan.duration_s ?? plan.eta_s;
    $("eta").textContent = fmt(eta, 1);
    const rest = plan.stop_first_s > 0 ? ` The magnets come to rest first (${fmt(plan.stop_first_s, 2)} s), then turn.` : "";
    const words = `Planned: ${fmt(eta, 1)} s to ${fmt(body.magnitude_T * 1000, 0)} mT.${rest}`;
    say($("plan-msg"), `${words} Check the pale blue ghost, then Go.`, "ok");
    sceneSend(EP.scenePlan, { plan }, (e) => {
      if (seq === S.planSeq) say($("plan-msg"), `${words} The 3D ghost could not be shown (${e.message}): the numbers above are the plan.`, "err");
    });
  } catch (e) {
    if (seq !== S.planSeq) return;
    S.plan = null;
    sceneSend(EP.scenePlan, { plan: null });  // no stale ghost
    $("eta").textContent = "–";
    showError($("plan-msg"), e);
  }
  refreshControls();
}

async function ensureLease() {
  if (holdLease() && !S.releasing) return;
  const r = await api(EP.acquire, { method: "POST", body: acquireBody(S.me, false, S.state) });
  loginLease.other = false;
  S.releasing = false;
  S.worker.postMessage({ cmd: "lease", held: true });
  return r;
}

// Go sends what was previewed, once: the plan's body and key are taken at the click; a
// second click (or a held Enter) while it is on its way does nothing, and a choice changed
// meanwhile (while control is being taken) sends nothing.
async function go() {
  if (!S.plan || S.going) return;
  const clickAt = performance.now();
  await pollChoice();  // a gizmo turn not yet polled changes the choice: then no Go (review)
  if (S.going) return;  // a second click while the poll was on its way
  if (!S.plan) { say($("plan-msg"), "The choice changed: preview it again.", "err"); return; }
  const planFor = S.planFor, key = S.planKey;
  S.going = true;
  refreshControls();
  S.metrics.goClickAt = clickAt;
  try {
    await ensureLease();
    if (S.planFor !== planFor || S.stale !== false) {
      say($("plan-msg"), S.stale !== false ? "Telemetry is stale: nothing sent." : "The choice changed: preview it again.", "err");
      return;
    }
    const plan = await api(EP.target, { method: "POST", body: planFor,
      headers: { "Idempotency-Key": key, "X-Command-Seq": String(commandSeq()) } });
    S.metrics.goAnsweredAt = performance.now();
    const dur = plan.duration_s ?? plan.eta_s ?? (S.plan.duration_s || 1);
    S.move = { t0: S.state ? S.state.time_s : null, dur, wall0: performance.now(), direction: planFor.direction, seenMoving: false };
    say($("plan-msg"), `Moving: ETA ${fmt(dur, 1)} s.`);
  } catch (e) {
    showError($("plan-msg"), e);
  } finally {
    S.going = false;
  }
  refreshControls();
}

async function stop() {
  try { await stopWithWords(); } catch { /* said beside the STOP button (#stop-msg) */ }
}

// ---------------------------------------------------------------------------- lease
async function takeLease(takeover = false) {
  S.releasing = false;
  try {
    await api(EP.acquire, { method: "POST", body: acquireBody(S.me, takeover, S.state) });
    loginLease.other = false;
    S.worker.postMessage({ cmd: "lease", held: true });
    say($("lease-msg"), "You are in control. Heartbeats go every 150 ms from a background worker.", "ok");
    $("lease-takeover").classList.add("hidden");
  } catch (e) {
    showError($("lease-msg"), e);
    if (e.status === 409) $("lease-takeover").classList.remove("hidden");
  }
}
async function releaseLease() {
  S.releasing = true;
  S.worker.postMessage({ cmd: "lease", held: false });
  try {
    await api(EP.release, { method: "POST", body: {} });
    say($("lease-msg"), "Control released.");
  } catch (e) { S.releasing = false; showError($("lease-msg"), e); }
}

// ---------------------------------------------------------------------------- telemetry
function onState(st, receivedUnixMs) {
  const now = performance.now();
  S.fresh.update(st, receivedUnixMs);
  const prev = S.state;
  S.state = st;
  // The first motion after a Go: joints changing or mode "moving".
  if (S.metrics.goClickAt !== null && S.metrics.firstMotionAt === null && prev) {
    if (st.mode === "moving" || jointsMoved(prev, st)) S.metrics.firstMotionAt = now;
  }
  render(st);
}

function jointsMoved(a, b) {
  for (const m of ["left", "right"]) for (const j of ["zeta", "theta", "phi"]) {
    const va = a.joints?.[m]?.[j], vb = b.joints?.[m]?.[j];
    const pa = va !== null && typeof va === "object" ? va.position : va;
    const pb = vb !== null && typeof vb === "object" ? vb.position : vb;
    // a position that is not known (null: a failed encoder) says nothing of a motion
    if (Number.isFinite(pa) && Number.isFinite(pb) && Math.abs(pb - pa) > 1e-5) return true;
  }
  return false;
}

// Whether the reference of a state's joints (position + following_error: where the
// servo holds them; the encoders differ by its steady-state error, up to 0.75 deg) left
// the one a plan starts from by more than 0.1 mm or 0.1 mrad.
function movedSince(start, joints) {
  if (!start || !joints) return false;
  for (const m of Object.keys(start)) {
    for (const j of Object.keys(start[m] || {})) {
      const js = joints[m] && joints[m][j];
      if (!js || !Number.isFinite(js.position) || !Number.isFinite(js.following_error)) continue;
      const ref = js.position + js.following_error;
      if (Math.abs(ref - start[m][j]) > 1e-4) return true;
    }
  }
  return false;
}

function render(st) {
  const mode = st.mode || "–";
  const me = $("mode"); me.textContent = mode; me.className = "mode " + mode;
  $("lease-status").textContent = leaseWords(st, S.me);
  const held = holdsLease(st, S.me);
  if (!held) S.releasing = false;  // a state from after the release
  // a state from before a release still names this login: not a reason to beat again
  S.worker && S.worker.postMessage({ cmd: "lease", held: held && !S.releasing });
  const b = fieldVector(st);
  const tgt = (st.target && (st.target.direction || st.target.direction_unit)) || (S.move && S.move.direction);
  if (b) {
    $("field-magnitude").textContent = fmt(norm(b) * 1000, 1);
    const [az, el] = toAngles(b);
    $("field-dir").textContent = `az ${fmt(az, 0)}°, el ${fmt(el, 0)}°`;
    $("field-error").textContent = tgt ? fmt(angleBetween(b, tgt) * DEG, 2) : "–";
  } else {  // not known (a failed sensor sends null): no old numbers left as if current
    $("field-magnitude").textContent = "–";
    $("field-dir").textContent = "field not measured";
    $("field-error").textContent = "–";
  }
  renderAlarms($("alarms"), st.alarms);
  if (S.plan && !S.move && !S.going && mode !== "moving" && movedSince(S.plan.start_joints, st.joints)) {
    // Go plans again from where the magnets are: a preview from elsewhere is not it
    invalidatePlan("The magnets moved since the preview (a jog, or another console): preview again.");
  }
  const latched = st.stop_latched || mode === "stopped" || mode === "fault";
  $("latched-banner").classList.toggle("hidden", !latched);
  // what the server refuses a move for (423) until a reset: Go waits for it
  if (!!st.stop_latched !== S.latched) { S.latched = !!st.stop_latched; refreshControls(); }
  $("latch-reason").textContent = st.latch_reason || (mode === "fault" ? "fault" : "STOP pressed");
  if (S.move) {
    const t0 = S.move.t0, dur = Math.max(S.move.dur, 1e-3);
    const frac = t0 !== null && st.time_s !== undefined ? (st.time_s - t0) / dur : (performance.now() - S.move.wall0) / 1000 / dur;
    $("progress").value = Math.max(0, Math.min(1, frac));
    if (mode === "moving") S.move.seenMoving = true;
    if ((S.move.seenMoving || frac > 0.2) && mode !== "moving") {
      const ok = mode === "ready";
      say($("plan-msg"), ok ? "Move complete." : `Move ended: ${mode}.`, ok ? "ok" : "err");
      if (ok) $("progress").value = 1;
      S.move = null;
      invalidatePlan();
    }
  }
}

function staleTick() {
  const age = S.fresh.ageMs();
  const limit = ((S.cfg && S.cfg.safety && S.cfg.safety.stale_telemetry_s) || 0.25) * 1000;
  const stale = !(age <= limit);
  $("telemetry-age").textContent = isFinite(age) ? fmt(age, 0) : "–";
  staleWords(S, age, stale);
  if (stale !== S.stale) {
    S.stale = stale;
    $("stale-banner").classList.toggle("hidden", !stale);
    refreshControls();
  }
}

// One poll at a time: on a slow link overlapping polls filled the browser's few
// connections to the host, and a STOP waited behind them (review).
let choicePoll = null;
function pollChoice() {
  if (document.hidden) return Promise.resolve();
  if (choicePoll) return choicePoll;
  choicePoll = (async () => {
    try {
      const c = await api(EP.sceneChoice);
      if (S.choiceSeq !== null && c.seq > S.choiceSeq && c.direction) choose(c.direction, { fromGizmo: true, source: "the 3D gizmo" });
      S.choiceSeq = c.seq;
    } catch { /* the scene is optional */ } finally { choicePoll = null; }
  })();
  return choicePoll;
}

// ---------------------------------------------------------------------------- vectors
async function loadVectors() {
  try {
    const r = await api(EP.vectors);
    const list = Array.isArray(r) ? r : (r && (r.vectors || r.items)) || [];
    S.vectors = new Map(list.map((v) => [v.name, v]));
    const sel = $("vector-list");
    sel.replaceChildren(Object.assign(document.createElement("option"), { value: "", textContent: list.length ? "choose…" : "none saved" }));
    for (const v of list) {
      const o = document.createElement("option");
      o.value = JSON.stringify(v);
      const [az, el] = toAngles(v.direction);
      o.textContent = `${v.name}: az ${fmt(az, 0)}°, el ${fmt(el, 0)}°` + (v.magnitude_T ? `, ${fmt(v.magnitude_T * 1000, 0)} mT` : "");
      sel.append(o);
    }
  } catch (e) { say($("vector-msg"), "Saved vectors unavailable: " + e.message, "err"); }
}
async function saveVector() {
  const name = $("vector-name").value.trim();
  if (!name) { say($("vector-msg"), "Give the vector a name.", "err"); return; }
  // the vectors are everyone's: one of that name is replaced only when asked twice
  // (review 2026-12-21: another clinician's was overwritten without a word)
  await loadVectors();  // the list as it stands now (another may have saved one since)
  const old = S.vectors && S.vectors.get(name);
  if (old && S.replaceAsked !== name) {
    S.replaceAsked = name;
    const by = old.created_by ? ` (saved by ${old.created_by})` : "";
    say($("vector-msg"), `"${name}" exists${by}: press Save again to replace it, or give another name.`, "err");
    return;
  }
  S.replaceAsked = null;
  try {
    await api(EP.vectors + "/" + encodeURIComponent(name), { method: "PUT", body: { direction: S.chosen, magnitude_T: magnitude() } });
    say($("vector-msg"), `Saved "${name}".`, "ok");
    loadVectors();
  } catch (e) { showError($("vector-msg"), e); }
}
function recallVector() {
  const v = $("vector-list").value;
  if (!v) return;
  const vec = JSON.parse(v);
  const radio = vec.magnitude_T && [...document.querySelectorAll("input[name=magnitude]")]
    .find((r) => Math.abs(Number(r.value) - vec.magnitude_T) < 1e-6);
  if (radio) radio.checked = true;
  choose(vec.direction, { source: `saved vector "${vec.name}"` });
  if (vec.magnitude_T && !radio) {
    say($("vector-msg"), `"${vec.name}" was saved at ${fmt(vec.magnitude_T * 1000, 0)} mT, which this console does not offer: ${fmt(magnitude() * 1000, 0)} mT kept.`, "err");
  }
}

// ---------------------------------------------------------------------------- start

function wire() {
  $("stop").addEventListener("click", stop);
  document.addEventListener("keydown", (ev) => {
    if (ev.key === "Escape" || (ev.key === " " && !isTyping(ev.target))) { ev.preventDefault(); if (!ev.repeat) stop(); return; }
    if (ownsArrows(ev.target)) return;
    if (ev.target && ev.target.type === "radio") return;  // its arrows choose the strength
    const step = { ArrowLeft: [-1, 0], ArrowRight: [1, 0], ArrowUp: [0, 1], ArrowDown: [0, -1] }[ev.key];
    if (step) {
      ev.preventDefault();
      // from the choice itself, not its rounded fields: a nudge is 1° from where it points
      const [az0, el0] = toAngles(S.chosen);
      const az = az0 + step[0], el = Math.max(-90, Math.min(90, el0 + step[1]));
      choose(fromAngles(((az + 540) % 360) - 180, el), { source: "a 1° nudge" });
    }
  });
  for (const b of document.querySelectorAll("[data-preset]")) {
    b.addEventListener("click", () => {
      S.metrics = { presetClickAt: performance.now(), previewAt: null, goClickAt: null, goAnsweredAt: null, firstMotionAt: null };
      if (AXIAL[b.dataset.preset]) S.axial = b.dataset.preset;
      choose(presetDirection(b.dataset.preset), { source: `preset ${b.textContent.trim()}`, keepPreset: true });
      for (const o of document.querySelectorAll("[data-preset]")) o.setAttribute("aria-pressed", String(o === b));
    });
  }
  for (const b of document.querySelectorAll("[data-tilt]")) {
    b.addEventListener("click", () => {
      S.tiltDeg = Number(b.dataset.tilt);
      for (const o of document.querySelectorAll("[data-tilt]")) o.setAttribute("aria-pressed", String(o === b));
      choose(presetDirection(S.axial), { source: "the tilt", keepPreset: true });
    });
  }
  const fromInputs = () => choose(fromAngles(Number($("azimuth").value), Number($("elevation").value)), { source: "azimuth/elevation" });
  $("azimuth").addEventListener("change", fromInputs);
  $("elevation").addEventListener("change", fromInputs);
  for (const r of document.querySelectorAll("input[name=magnitude]")) r.addEventListener("change", () => invalidatePlan("Strength changed; preview again."));
  $("preview").addEventListener("click", preview);
  $("go").addEventListener("click", go);
  $("reset").addEventListener("click", async () => {
    try { await ensureLease(); await api(EP.reset, { method: "POST", body: {} }); say($("plan-msg"), "Reset: ready.", "ok"); }
    catch (e) { showError($("plan-msg"), e); if (e.status === 409) $("lease-takeover").classList.remove("hidden"); }
  });
  $("lease-take").addEventListener("click", () => takeLease(false));
  $("lease-takeover").addEventListener("click", () => takeLease(true));
  $("lease-release").addEventListener("click", releaseLease);
  $("vector-save").addEventListener("click", saveVector);
  $("vector-name").addEventListener("input", () => { S.replaceAsked = null; });
  $("vector-recall").addEventListener("click", recallVector);
  // a ghost is this page's plan: it goes with the page (review 2026-12-21: it stayed in
  // every scene after a logout or a closed tab, the ETA with it)
  const dropGhost = () => S.plan ? api(EP.scenePlan, { method: "POST", body: { plan: null }, keepalive: true }).catch(() => {}) : Promise.resolve();
  window.addEventListener("pagehide", dropGhost);
  // the ghost first: once logged out the request would be refused
  $("logout").addEventListener("click", async (e) => { e.preventDefault(); await dropGhost(); logout(); });
}

// The scene from an origin of its own (another port of this host), so that its work runs
// outside this page's thread and cannot freeze its STOP button (app/scene_origin.py);
// from this origin when the server serves it only here, or when the page was reached by
// an IPv6 address (which CSP, and so the scene's framing rule, cannot name).
function sceneUrl(cfg) {
  const port = cfg && cfg.scene_port;
  if (!port || location.hostname.startsWith("[")) return "/viser/";
  return `${location.protocol}//${location.hostname}:${port}/viser/`;
}

// The STOP keys inside the 3D scene's frame: its page (served through the proxy) posts
// {type: "mns-stop"} on Escape or Space, since keys there never reach this page.
function wireSceneStop() {
  window.addEventListener("message", (ev) => {
    if (ev.source === $("twin").contentWindow && ev.data && ev.data.type === "mns-stop") {
      S.sceneStops += 1;
      stop();
    }
  });
}

async function main() {
  wire();
  setInterval(staleTick, 50);  // from the start: no telemetry yet is stale, banner up (review)
  startClockProbe(S.fresh);  // a server clock stepped back is not hours of stale banner
  wireSceneStop();
  refreshControls();
  S.me = await requireLogin();
  $("user-name").textContent = `${S.me.name} (${S.me.role})`;
  if (!canCommand()) say($("plan-msg"), `Your role (${S.me.role}) can watch and STOP; commanding the field needs a clinician.`);
  try { S.cfg = await api(EP.uiConfig); } catch { S.cfg = null; }
  $("twin").src = sceneUrl(S.cfg);
  if (S.cfg) {
    $("hidden-limit").textContent = fmt(S.cfg.hidden_heartbeat_limit_s, 0);
    $("hb-timeout").textContent = fmt(S.cfg.safety.heartbeat_timeout_s, 1);
    $("alive-limit").textContent = fmt(S.cfg.page_alive_limit_s, 0);
  }
  S.worker = startTelemetryWorker(S.cfg, {
    me: S.me,
    onLoginChange: refreshControls,
    onState,
    onLapse: (words) => say($("lease-msg"), words, "err"),
    holds: holdLease,
    onOtherLogin: () => {
      say($("lease-msg"), "Another login of yours is in control; take over to move control here.", "err");
      $("lease-takeover").classList.remove("hidden");
    },
    onRefused: (status) => say($("lease-msg"), `Heartbeat refused (HTTP ${status}).`, "err"),
  });
  setInterval(pollChoice, 300);
  choose(S.chosen);
  loadVectors();
}

main().catch((e) => { S.startError = String((e && e.message) || e); console.error(e); });
