// The service jog page.  Joint units: zeta m (shown mm), theta and phi rad (shown deg).
import { api, EP, DEG, fmt, freshness, startClockProbe, staleWords, requireLogin, logout, stopWithWords, isTyping, say, holdsLease, leaseWords, loginLease, startTelemetryWorker, acquireBody, commandSeq, jointValue,
  renderAlarms, ApiError } from "./api.js";

const $ = (id) => document.getElementById(id);
const JOG_ROLES = ["service"];                          // jog, experiments (CONTRACT.md)
const LEASE_ROLES = ["clinician", "service", "admin"];  // take control, reset after STOP
const PERIOD_MS = 100;      // a velocity jog lasts 200 ms unless repeated (CONTRACT.md)
const WINDOW_S = 10;        // live plot window

const S = {
  stepping: false,  // a step jog on its way
  me: null, cfg: null, state: null, fresh: freshness(), stale: null,
  jog: null, worker: null, buf: { t: [], pos: [], err: [], tq: [] }, plots: {}, jogsSent: 0, jogsSkipped: 0,
  releasing: false,
};
window.__mnsJog = S;

const sel = () => ({ m: $("manipulator").value, j: $("joint").value });
const scale = (j) => (j === "zeta" ? 1000 : DEG);           // SI -> display
const unitOf = (j) => (j === "zeta" ? "mm" : "°");
const canJog = () => S.me && JOG_ROLES.includes(S.me.role) && !loginLease.ended;
const canHoldLease = () => S.me && LEASE_ROLES.includes(S.me.role) && !loginLease.ended;
const jcfg = (j) => S.cfg && S.cfg.joints && S.cfg.joints[j];

// The buttons whose job runs: one job per button at a time (a second click would start
// a second job, and the two would write their progress over each other's words).
const busy = new Set();

function speedSI() {
  const c = jcfg(sel().j);
  const vmax = c ? c.jog_velocity_max : (sel().j === "zeta" ? 0.02 : 0.15);
  return vmax * Number($("speed").value) / 100;
}

function refreshControls() {
  const blocked = S.stale !== false || !canJog();
  for (const el of document.querySelectorAll("[data-jog]")) el.disabled = blocked || busy.has(el.id);
  for (const el of document.querySelectorAll("[data-lease]")) el.disabled = S.stale !== false || !canHoldLease();
  $("stop").disabled = false;
  if (blocked && S.jog) endJog("controls disabled");
  if (S.jog || S.stepping) holdSelection(true);
}

function showError(el, e) { say(el, e instanceof ApiError ? `${e.message} (${e.code})` : String(e.message || e), "err"); }

async function ensureLease() {
  if (holdsLease(S.state, S.me) && !S.releasing) return;
  await api(EP.acquire, { method: "POST", body: acquireBody(S.me, false, S.state) });
  loginLease.other = false;
  S.releasing = false;
  S.worker.postMessage({ cmd: "lease", held: true });
}

// ------------------------------------------------------------------------- hold to jog
async function beginJog(sign, btn, ev) {
  if (btn.disabled || S.jog) return;
  if (ev && ev.pointerId !== undefined) { try { btn.setPointerCapture(ev.pointerId); } catch { /* ok */ } }
  const { m, j } = sel();
  const jog = { m, j, v: sign * speedSI(), btn, timer: null, alive: true, inFlight: false, abort: new AbortController() };
  S.jog = jog;
  btn.classList.add("active");
  holdSelection(true);
  try { await ensureLease(); } catch (e) { showError($("jog-msg"), e); endJog(); return; }
  if (!jog.alive) return;
  // One repeat on its way at a time (a slow server does not get a pile of them, nor the
  // browser's few connections, which STOP needs); each numbered, so one that arrives
  // after the release's velocity 0 is refused as stale; the server ends a velocity jog
  // 200 ms after its last repeat, whatever the page does.
  const send = () => {
    if (!jog.alive) return;
    if (jog.inFlight) { S.jogsSkipped += 1; return; }
    jog.inFlight = true;
    S.jogsSent += 1;
    api(EP.jog, { method: "POST", body: { manipulator: m, joint: j, velocity: jog.v },
      headers: { "X-Command-Seq": String(commandSeq()) }, signal: jog.abort.signal })
      .catch((e) => { if (jog.alive) { showError($("jog-msg"), e); endJog(); } })
      .finally(() => { jog.inFlight = false; });
  };
  send();
  jog.timer = setInterval(send, PERIOD_MS);
  say($("jog-msg"), `Jogging ${m} ${j} at ${fmt(jog.v * scale(j), 1)} ${unitOf(j)}/s.`);
}

// While a jog runs, the joint it moves is the one the page shows: the manipulator and
// joint selects are held (review 2026-12-21: ArrowUp on the select, focused before the
// hold, changed the readouts and plots to zeta while theta went on moving).
function holdSelection(held) {
  if (!held) { refreshControls(); return; }  // as the page's state has them
  for (const id of ["manipulator", "joint"]) $(id).disabled = true;
}

function endJog(why = "") {
  const jog = S.jog;
  if (!jog) return;
  jog.alive = false;
  clearInterval(jog.timer);
  jog.abort.abort();  // a repeat not yet answered is not waited for
  jog.btn.classList.remove("active");
  S.jog = null;
  if (!S.stepping) holdSelection(false);
  api(EP.jog, { method: "POST", body: { manipulator: jog.m, joint: jog.j, velocity: 0 }, keepalive: true,
    headers: { "X-Command-Seq": String(commandSeq()) } }).catch(() => {});
  say($("jog-msg"), "Released: stopped" + (why ? ` (${why})` : "") + ".");
}

// A step is a move at jog speed without a hand on the button: bounded here, so a slip of
// the keyboard (250 for 2.5) is said and sent nowhere (the server's bound is 10 rad).
const STEP_MIN = 0.1, STEP_MAX = 10;  // ° or mm, as the field's min and max in jog.html

async function stepJog(sign) {
  // one step at a time: a held Enter's repeats or quick clicks do not pile steps up (each
  // adds its delta to the reference: ten 10° steps are 100°)
  if (S.stepping || S.jog) return;
  const { m, j } = sel();
  const field = $("step-size");
  const raw = field.value.trim(), size = Number(raw);
  if (field.validity.badInput || raw === "" || !Number.isFinite(size) || size < STEP_MIN || size > STEP_MAX) {
    // a number the field cannot read (a decimal comma where it takes a point) reads as ""
    const got = field.validity.badInput ? "not a number as typed: use a decimal point" : `got "${raw}"`;
    say($("jog-msg"), `Step size: give a number from ${STEP_MIN} to ${STEP_MAX} ${unitOf(j)} (${got}). Nothing sent.`, "err");
    return;
  }
  const delta = sign * size / scale(j);
  S.stepping = true;
  holdSelection(true);
  try {
    await ensureLease();
    await api(EP.jog, { method: "POST", body: { manipulator: m, joint: j, delta },
      headers: { "X-Command-Seq": String(commandSeq()) } });
    say($("jog-msg"), `Step of ${fmt(delta * scale(j), 2)} ${unitOf(j)} on ${m} ${j}.`);
  } catch (e) { showError($("jog-msg"), e); }
  finally { S.stepping = false; if (!S.jog) holdSelection(false); }
}

// ------------------------------------------------------------------------- telemetry
function onState(st, receivedUnixMs) {
  const now = performance.now();
  S.fresh.update(st, receivedUnixMs);
  S.state = st;
  const { m, j } = sel();
  const k = scale(j);
  const pos = jointValue(st, m, j) * k, err = jointValue(st, m, j, "following_error") * k;
  const tq = jointValue(st, m, j, "motor_torque");
  $("position").textContent = fmt(pos, 2);
  $("following-error").textContent = fmt(err, 3);
  $("torque").textContent = fmt(tq, 2);
  const t = st.time_s ?? now / 1000;
  const b = S.buf;
  b.t.push(t); b.pos.push(pos); b.err.push(err); b.tq.push(tq);
  while (b.t.length && b.t[0] < t - WINDOW_S) { b.t.shift(); b.pos.shift(); b.err.shift(); b.tq.shift(); }
  const mode = st.mode || "–";
  const me = $("mode"); me.textContent = mode; me.className = "mode " + mode;
  $("lease-status").textContent = leaseWords(st, S.me);
  const held = holdsLease(st, S.me);
  if (!held) S.releasing = false;  // a state from after the release
  S.worker.postMessage({ cmd: "lease", held: held && !S.releasing });
  renderAlarms($("alarms"), st.alarms);
  const latched = st.stop_latched || mode === "stopped" || mode === "fault";
  $("latched-banner").classList.toggle("hidden", !latched);
  $("latch-reason").textContent = st.latch_reason || (mode === "fault" ? "fault" : "STOP pressed");
  drawLimitBar(j, jointValue(st, m, j));
}

function drawLimitBar(j, q) {
  const c = jcfg(j);
  if (!c) return;
  const [h0, h1] = c.hard, [s0, s1] = c.soft, span = h1 - h0;
  const bar = $("limitbar");
  const soft = bar.querySelector(".soft");
  soft.style.left = `${(100 * (s0 - h0)) / span}%`;
  soft.style.width = `${(100 * (s1 - s0)) / span}%`;
  const pos = bar.querySelector(".pos");
  pos.classList.toggle("hidden", !isFinite(q));  // not known (a failed encoder): no marker
  if (isFinite(q)) pos.style.left = `${Math.max(0, Math.min(100, (100 * (q - h0)) / span))}%`;
}

function onJointChange() {
  const { m, j } = sel();
  const c = jcfg(j), k = scale(j), u = unitOf(j);
  for (const el of document.querySelectorAll(".unit")) el.textContent = u;
  if (c) {
    $("soft").textContent = `${fmt(c.soft[0] * k, 1)} … ${fmt(c.soft[1] * k, 1)} ${u}`;
    $("hard").textContent = `${fmt(c.hard[0] * k, 1)} … ${fmt(c.hard[1] * k, 1)} ${u}`;
  }
  $("speed-value").textContent = `${fmt(speedSI() * k, 1)} ${u}/s`;
  $("plot-title").textContent = `${m} ${j}`;
  S.buf = { t: [], pos: [], err: [], tq: [] };
  makeLivePlots();
}

// ------------------------------------------------------------------------- plots
function plotWidth(id) { return Math.max(320, $(id).parentElement.clientWidth - 24); }

function makePlot(id, title, series, data, opts = {}) {
  const el = $(id);
  el.replaceChildren();
  return new uPlot({
    title, width: plotWidth(id), height: opts.height || 180,
    scales: { x: { time: false, ...(opts.xlog ? { distr: 3 } : {}) } },
    axes: [{ label: opts.xlabel || "time (s)" }, { label: opts.ylabel || "" }],
    series: [{}, ...series.map((s, i) => ({ label: s, stroke: ["#0b5fd6", "#ff8c00", "#1c7c3c", "#c83cc8"][i % 4], width: 2 }))],
  }, data, el);
}

function makeLivePlots() {
  const { j } = sel();
  const u = unitOf(j);
  S.plots.pos = makePlot("plot-pos", `position (${u})`, ["position"], [[], []], { ylabel: u });
  S.plots.err = makePlot("plot-err", `following error (${u})`, ["following error"], [[], []], { ylabel: u });
  S.plots.tq = makePlot("plot-torque", "motor torque (N·m)", ["torque"], [[], []], { ylabel: "N·m" });
}

function refreshPlots() {
  if (document.hidden || !S.plots.pos) return;
  const b = S.buf;
  S.plots.pos.setData([b.t.slice(), b.pos.slice()]);
  S.plots.err.setData([b.t.slice(), b.err.slice()]);
  S.plots.tq.setData([b.t.slice(), b.tq.slice()]);
}

// ------------------------------------------------------------------------- experiments
async function oneAtATime(buttonId, run) {
  if (busy.has(buttonId)) return;
  busy.add(buttonId);
  refreshControls();
  try { await run(); } finally { busy.delete(buttonId); refreshControls(); }
}

async function runJob(path, body, msgEl) {
  say(msgEl, "Running…");
  let r = await api(path, { method: "POST", body });
  const id = r && (r.job_id || (r.status && r.id));
  while (id && r && r.status !== "done" && r.status !== "failed" && !r.result && !r.samples) {
    await new Promise((res) => setTimeout(res, 500));
    r = await api(EP.jobs + encodeURIComponent(id));
    say(msgEl, `Running… (${r.status || "pending"})`);
  }
  if (r && r.status === "failed") throw new Error(r.error || r.message || "the job failed");
  return (r && r.result) || r;
}

async function runExperiment() {
  const { m, j } = sel();
  const kind = $("exp-kind").value;
  const body = { kind, manipulator: m, joint: j, controller: $("exp-controller").value, target: "sim" };
  body[j === "zeta" ? "amplitude_mm" : "amplitude_deg"] = Number($("exp-amplitude").value);
  if (kind === "sine") body.frequency_hz = Number($("exp-frequency").value);
  try {
    const r = await runJob(EP.experiments, body, $("exp-msg"));
    say($("exp-msg"), `${r.kind || kind} on ${m} ${j} done.`, "ok");
    const met = r.metrics || {};
    const s = r.samples || {};
    const k = r.unit === "m" || j === "zeta" ? 1000 : DEG, u = k === 1000 ? "mm" : "°";
    // in the page's units, as the spec states them (SI in the answer): the errors in mm
    // or deg, the times in ms, the torques in N·m, the overshoot in %
    const shown = (name, v) => {
      if (v === null || v === undefined || !isFinite(v)) return "n/a";
      if (/error/.test(name)) return `${Number(v * k).toPrecision(3)} ${u}`;
      if (name.endsWith("_s")) return `${fmt(v * 1000, 1)} ms`;
      if (name.endsWith("_Nm")) return `${Number(v).toPrecision(3)} N·m`;
      if (name.endsWith("_pct")) return `${fmt(v, 2)} %`;
      return Number(v).toPrecision(4);
    };
    $("exp-metrics").textContent = Object.entries(met).map(([n, v]) => `${n}: ${shown(n, v)}`).join(" · ");
    const cv = (a) => (a || []).map((x) => x * k);
    makePlot("exp-plot", `${r.kind || kind}: position (${u})`, ["reference", "planned", "load", "motor"],
      [s.t_s || [], cv(s.reference), cv(s.reference_planned), cv(s.position_load), cv(s.position_motor)], { ylabel: u });
    makePlot("exp-plot-torque", "motor torque (N·m)", ["command", "delivered"],
      [s.t_s || [], s.torque_command_Nm || [], s.torque_motor_Nm || []], { ylabel: "N·m" });
  } catch (e) { showError($("exp-msg"), e); }
}

// Sec. III's rigs are the fixture's (one manipulator, Theta and Phi): a simulated
// identification runs there, on the chosen joint.
// What an identification found, in words and the units the paper uses (the JSON is SI
// and complete, under "All values"; review 2026-12-21: the page showed it raw).
function idSummary(kind, j, r) {
  const pm = (o, d = 2) => o ? `+${fmt(o.positive, d)} / −${fmt(o.negative, d)} %` : "–";
  const mean = () => r.directions_split === false ? " (both: their mean; the joint carried a load)" : "";
  if (kind === "gain") {
    const t = r.table_ratio || [];
    return `Amplifier-motor gain (delivered / commanded torque) on ${j}: ${t.map((x) => fmt(x, 3)).join(", ")} over ${fmt(Math.min(...r.torque_command_Nm), 1)}–${fmt(Math.max(...r.torque_command_Nm), 1)} N·m measured.`;
  }
  if (kind === "compliance") return `Compliance of ${j}: ${fmt(r.compliance_deg_per_Nm, 4)} °/N·m of motor torque (fit residual ${fmt(r.residual_rms_deg, 4)} °).`;
  if (kind === "frequency-response") return `Bandwidth ${fmt(r.bandwidth_hz, 1)} Hz; cable resonance ${fmt(r.resonance_hz, 1)} Hz; closed-loop peak ${fmt(r.peak_db, 2)} dB at ${fmt(r.peak_hz, 1)} Hz.`;
  if (kind === "stiction") {
    const ld = r.load_dependence ? `; load dependence ${fmt(r.load_dependence.coefficient, 4)} N·m per N·m of load` : "";
    return `Breakaway torque of ${j}: ${pm(r.breakaway_pct)} of rated torque${mean()}${ld}.`;
  }
  if (kind === "friction") {
    // a load fitted beside it: the split carries the load's constant (the fragment
    // writes their mean; the JSON keeps the split)
    const loadSplit = r.directions_split === false ? " (a load fitted beside it: the directions' mean is the Coulomb level)" : "";
    return `Friction of ${j}: Coulomb ${pm(r.coulomb_pct)}, viscous ${pm(r.viscous_pct_at_rated_speed, 1)} of rated torque at rated speed${loadSplit}; back-driven ×${fmt(r.backdrive_factor, 2)}.`;
  }
  if (kind === "load") return `Load on ${j}: ${(r.torque_joint_Nm || []).length} points, up to ${fmt(Math.max(...(r.torque_joint_Nm || [0]).map(Math.abs)), 1)} N·m at the joint (fit residual ${fmt(r.residual_rms_Nm, 3)} N·m at the motor).`;
  return "";
}

// Points of y over x, sorted by x (uPlot draws its series over an ordered x); each of
// ``ys`` a series, null where it has no point; markers only unless ``lines``.
function pointsPlot(id, title, x, ys, labels, xlabel, ylabel, lines = false) {
  const order = x.map((_, i) => i).sort((a, b) => x[a] - x[b]);
  const data = [order.map((i) => x[i]), ...ys.map((y) => order.map((i) => y[i]))];
  const el = $(id);
  el.replaceChildren();
  const colors = ["#0b5fd6", "#ff8c00", "#1c7c3c", "#c83cc8"];
  return new uPlot({
    title, width: plotWidth(id), height: 200,
    scales: { x: { time: false } },
    axes: [{ label: xlabel }, { label: ylabel }],
    series: [{}, ...labels.map((l, i) => ({
      label: l, stroke: colors[i % 4], width: lines ? 2 : 0, spanGaps: false,
      ...(lines ? {} : { paths: () => null }), points: { show: true, size: 4, fill: colors[i % 4] },
    }))],
  }, data, el);
}

// The identification's own figure (the paper's Figs. 4 and 5, and the rest's points).
function idPlot(kind, j, r) {
  const deg = 180 / Math.PI, el = $("id-plot");
  el.replaceChildren();
  if (kind === "frequency-response" && Array.isArray(r.frequency_hz)) {
    makePlot("id-plot", "frequency response: magnitude (dB)", ["measured", "nominal (springless)"],
      [r.frequency_hz, r.magnitude_db, (r.nominal && r.nominal.magnitude_db) || []],
      { xlog: true, xlabel: "frequency (Hz)", ylabel: "dB" });
  } else if (kind === "friction" && r.samples && r.samples.velocity_motor_rad_s.length) {
    const sm = r.samples, v = sm.velocity_motor_rad_s;
    pointsPlot("id-plot", `friction of ${j} against motor speed (Fig. 5)`, v,
      [sm.friction_Nm.map((f, i) => sm.backdriven[i] ? null : f), sm.friction_Nm.map((f, i) => sm.backdriven[i] ? f : null)],
      ["motor driving", "load back-driving"], "motor speed (rad/s)", "friction (N·m)");
  } else if (kind === "stiction" && r.by_position) {
    const b = r.by_position;
    pointsPlot("id-plot", `breakaway of ${j} by position`, b.position.map((x) => x * deg),
      [b.positive_pct, b.negative_pct], ["positive", "negative"], `${j} (°)`, "% of rated torque", true);
  } else if (kind === "compliance" && r.points) {
    pointsPlot("id-plot", `${j} motor angle against torque, load locked`, r.points.torque_Nm,
      [r.points.angle_motor_deg], ["settled steps"], "motor torque (N·m)", "motor angle (°)");
  } else if (kind === "gain" && Array.isArray(r.torque_command_Nm)) {
    pointsPlot("id-plot", "amplifier-motor gain", r.torque_command_Nm, [r.ratio],
      ["delivered / commanded"], "commanded torque (N·m)", "ratio", true);
  }
}

async function runIdentify() {
  const { j } = sel();
  const kind = $("id-kind").value;
  if (j === "zeta") { say($("id-msg"), "The identification experiments are Theta's and Phi's (Sec. III): choose one of them.", "err"); return; }
  try {
    const r = await runJob(EP.identify, { experiment: kind, joint: j, target: "sim" }, $("id-msg"));
    say($("id-msg"), `Identification ${kind} done.`, "ok");
    $("id-summary").textContent = idSummary(kind, j, r);
    const shown = { ...r };
    for (const key of ["frequency_hz", "magnitude_db", "phase_deg"]) if (Array.isArray(shown[key])) shown[key] = `[${shown[key].length} values]`;
    $("id-result").textContent = JSON.stringify(shown, null, 2);
    $("id-details").classList.remove("hidden");
    idPlot(kind, j, r);
  } catch (e) { showError($("id-msg"), e); }
}

// ------------------------------------------------------------------------- start
function staleTick() {
  const age = S.fresh.ageMs();
  const limit = ((S.cfg && S.cfg.safety && S.cfg.safety.stale_telemetry_s) || 0.25) * 1000;
  const stale = !(age <= limit);
  staleWords(S, age, stale);
  if (stale !== S.stale) { S.stale = stale; $("stale-banner").classList.toggle("hidden", !stale); refreshControls(); }
}

function wire() {
  $("stop").addEventListener("click", () => { endJog("STOP"); stopWithWords().catch(() => { /* said in #stop-msg */ }); });
  // Escape, and Space as on the console (outside a text field; a jog button jogs on Enter)
  document.addEventListener("keydown", (ev) => {
    if (ev.key === "Escape" || (ev.key === " " && !isTyping(ev.target))) {
      ev.preventDefault();
      if (!ev.repeat) $("stop").click();
    }
  });
  for (const [id, sign] of [["jog-neg", -1], ["jog-pos", 1]]) {
    const b = $(id);
    // the button takes the focus (preventDefault keeps it from doing so by itself): the
    // select or slider used before keeps no keys during the hold, Space is STOP
    b.addEventListener("pointerdown", (ev) => { ev.preventDefault(); b.focus({ preventScroll: true }); beginJog(sign, b, ev); });
    for (const e of ["pointerup", "pointerleave", "pointercancel", "lostpointercapture"]) b.addEventListener(e, () => endJog());
    b.addEventListener("keydown", (ev) => { if (ev.key === "Enter" && !ev.repeat) { ev.preventDefault(); beginJog(sign, b); } });
    b.addEventListener("keyup", (ev) => { if (ev.key === "Enter") endJog(); });
    // pointer capture keeps pointerleave from firing while held: leaving is seen here
    b.addEventListener("pointermove", (ev) => {
      const r = b.getBoundingClientRect();
      if (ev.clientX < r.left || ev.clientX > r.right || ev.clientY < r.top || ev.clientY > r.bottom) endJog("pointer left the button");
    });
    b.addEventListener("blur", () => endJog("focus lost"));
    b.addEventListener("contextmenu", (ev) => ev.preventDefault());
  }
  window.addEventListener("blur", () => endJog("window lost focus"));
  document.addEventListener("visibilitychange", () => { if (document.hidden) endJog("page hidden"); });
  for (const [id, sign] of [["step-neg", -1], ["step-pos", 1]]) {
    $(id).addEventListener("click", () => stepJog(sign));
    // a held key's repeats are not more steps
    $(id).addEventListener("keydown", (ev) => { if (ev.repeat && ev.key === "Enter") ev.preventDefault(); });
  }
  $("speed").addEventListener("input", () => { const { j } = sel(); $("speed-value").textContent = `${fmt(speedSI() * scale(j), 1)} ${unitOf(j)}/s`; });
  $("manipulator").addEventListener("change", onJointChange);
  $("joint").addEventListener("change", onJointChange);
  $("reset").addEventListener("click", async () => {
    try { await ensureLease(); await api(EP.reset, { method: "POST", body: {} }); say($("jog-msg"), "Reset: ready.", "ok"); }
    catch (e) { showError($("jog-msg"), e); if (e.status === 409) $("lease-takeover").classList.remove("hidden"); }
  });
  $("lease-take").addEventListener("click", async () => {
    S.releasing = false;
    try { await api(EP.acquire, { method: "POST", body: acquireBody(S.me, false, S.state) }); loginLease.other = false; S.worker.postMessage({ cmd: "lease", held: true }); say($("jog-msg"), "You are in control.", "ok"); }
    catch (e) { showError($("jog-msg"), e); if (e.status === 409) $("lease-takeover").classList.remove("hidden"); }
  });
  $("lease-takeover").addEventListener("click", async () => {
    S.releasing = false;
    try { await api(EP.acquire, { method: "POST", body: { takeover: true } }); loginLease.other = false; S.worker.postMessage({ cmd: "lease", held: true }); $("lease-takeover").classList.add("hidden"); }
    catch (e) { showError($("jog-msg"), e); }
  });
  $("lease-release").addEventListener("click", async () => {
    endJog();
    S.releasing = true;
    S.worker.postMessage({ cmd: "lease", held: false });
    try { await api(EP.release, { method: "POST", body: {} }); say($("jog-msg"), "Control released."); }
    catch (e) { S.releasing = false; showError($("jog-msg"), e); }
  });
  $("exp-run").addEventListener("click", () => oneAtATime("exp-run", runExperiment));
  $("id-run").addEventListener("click", () => oneAtATime("id-run", runIdentify));
  $("logout").addEventListener("click", (e) => { e.preventDefault(); logout(); });
}

async function main() {
  wire();
  setInterval(staleTick, 50);  // from the start: no telemetry yet is stale, banner up (review)
  startClockProbe(S.fresh);  // a server clock stepped back is not hours of stale banner
  refreshControls();
  S.me = await requireLogin();
  $("user-name").textContent = `${S.me.name} (${S.me.role})`;
  if (!canJog()) { $("role-note").classList.remove("hidden"); $("role-name").textContent = S.me.role; }
  try { S.cfg = await api(EP.uiConfig); } catch { S.cfg = null; }
  if (S.cfg) {
    $("hidden-limit").textContent = fmt(S.cfg.hidden_heartbeat_limit_s, 0);
    $("alive-limit").textContent = fmt(S.cfg.page_alive_limit_s, 0);
  }
  onJointChange();
  S.worker = startTelemetryWorker(S.cfg, {
    me: S.me,
    onLoginChange: refreshControls,
    onState,
    onLapse: (words) => say($("jog-msg"), words, "err"),
    holds: () => holdsLease(S.state, S.me),
    onOtherLogin: () => {
      say($("jog-msg"), "Another login of yours is in control; take over to move control here.", "err");
      $("lease-takeover").classList.remove("hidden");
    },
    // a refused heartbeat is said here too (the lease then lapses and a jog stops)
    onRefused: (status) => say($("jog-msg"), `Heartbeat refused (HTTP ${status}): you may lose control.`, "err"),
  });
  setInterval(refreshPlots, 100);
  refreshControls();
}

main().catch((e) => { S.startError = String((e && e.message) || e); console.error(e); });
