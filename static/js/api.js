// Shared by the console and the jog page: REST calls with the session cookie and the
// CSRF header, errors in words, units.  The API is SI; pages show mm, deg and mT.
export const API = "/api/v1";
export const EP = {
  password: API + "/auth/password",  // POST {old_password, new_password}: every login of the user ends
  login: API + "/auth/login",        // POST {username, password} -> HttpOnly cookie + csrf_token
  logout: API + "/auth/logout",
  me: API + "/auth/me",              // {user, role, expires_in}
  state: API + "/state",
  telemetry: API + "/telemetry",     // WebSocket
  acquire: API + "/control/acquire",
  release: API + "/control/release",
  heartbeat: API + "/control/heartbeat",
  plan: API + "/field/plan",
  target: API + "/field/target",
  jog: API + "/jog",
  stop: API + "/stop",
  reset: API + "/reset",
  vectors: API + "/vectors",         // GET list; PUT /vectors/{name} {direction, magnitude_T}
  experiments: API + "/experiments",
  identify: API + "/identify",
  jobs: API + "/jobs/",
  uiConfig: API + "/ui/config",
  sceneChoice: API + "/scene/choice",
  scenePlan: API + "/scene/plan",
};

export const DEG = 180 / Math.PI;
export const fmt = (v, d = 1) => (v === null || v === undefined || !isFinite(v)) ? "–" : Number(v).toFixed(d);

function readCookie(name) {
  const m = document.cookie.split(/;\s*/).find((c) => c.startsWith(name + "="));
  return m ? decodeURIComponent(m.slice(name.length + 1)) : "";
}

// The session's CSRF token: the cookie first (a newer login in another tab replaces it
// there, and this tab's copy would be refused), the copy from the login answer if the
// cookie is not readable.
export function csrfToken() {
  return readCookie("mns_csrf") || readCookie("csrf_token") || sessionStorage.getItem("mns_csrf") || "";
}

export function setCsrf(token) { if (token) sessionStorage.setItem("mns_csrf", token); }

export class ApiError extends Error {
  constructor(status, code, message, detail) { super(message); this.status = status; this.code = code; this.detail = detail; }
}

export function errorWords(status, body) {
  const d = body && body.detail;
  if (d && typeof d === "object" && !Array.isArray(d)) return [d.code || String(status), d.message || JSON.stringify(d)];
  if (Array.isArray(d)) return ["invalid", d.map((e) => (e.loc || []).join(".") + ": " + e.msg).join("; ")];
  if (typeof d === "string") return [String(status), d];
  return [String(status), `HTTP ${status}`];
}

// fetch with the cookie; state-changing requests carry X-CSRF-Token.  `headers` adds
// more (Idempotency-Key, X-Command-Seq); `signal` aborts.
export async function api(path, { method = "GET", body, keepalive = false, form = false, headers: more = {}, signal } = {}) {
  const headers = { Accept: "application/json", ...more };
  if (method !== "GET") headers["X-CSRF-Token"] = csrfToken();
  let payload;
  if (body !== undefined) {
    if (form) { payload = new URLSearchParams(body); headers["Content-Type"] = "application/x-www-form-urlencoded"; }
    else { payload = JSON.stringify(body); headers["Content-Type"] = "application/json"; }
  }
  const r = await fetch(path, { method, headers, body: payload, credentials: "same-origin", keepalive, cache: "no-store", signal });
  let data = null;
  const text = await r.text();
  try { data = text ? JSON.parse(text) : null; } catch { data = text; }
  if (!r.ok) {
    const [code, msg] = errorWords(r.status, data);
    throw new ApiError(r.status, code, msg, data && data.detail);
  }
  return data;
}

// The logged-in user or null (and the CSRF token, when the server gives it here).
export async function whoami() {
  try {
    const me = await api(EP.me);
    if (me && me.csrf_token) setCsrf(me.csrf_token);
    if (me && !me.name) me.name = me.user; // GET /auth/me answers {user, role}
    return me;
  } catch (e) {
    if (e.status === 401 || e.status === 403) return null;
    throw e;
  }
}

export async function requireLogin() {
  const me = await whoami();
  if (!me) { location.replace("/login?next=" + encodeURIComponent(location.pathname)); throw new Error("not logged in"); }
  return me;
}

export async function logout() {
  try { await api(EP.logout, { method: "POST" }); } catch { /* gone anyway */ }
  sessionStorage.removeItem("mns_csrf");
  location.replace("/login");
}

// A motion command's number (X-Command-Seq): increasing across this origin's tabs and
// reloads (one login may hold the lease over a reload), so a request that arrives late,
// after a newer one, is refused by the server as stale instead of executed.
// The page's own last number too: where localStorage cannot be used (a private window),
// two commands within a millisecond (a jog's repeat and its release) stay in order.
let lastSeq = 0;
export function commandSeq() {
  let last = lastSeq;
  try { last = Math.max(last, Number(localStorage.getItem("mns_seq")) || 0); } catch { /* private mode */ }
  const seq = Math.max(Date.now() * 1000, last + 1);
  lastSeq = seq;
  try { localStorage.setItem("mns_seq", String(seq)); } catch { /* private mode */ }
  return seq;
}

// A fresh Idempotency-Key (crypto.randomUUID needs a secure context; this does not).
export function idempotencyKey() {
  const b = new Uint8Array(16);
  crypto.getRandomValues(b);
  return Array.from(b, (x) => x.toString(16).padStart(2, "0")).join("");
}

// STOP: any role, never blocked by the page; keepalive so it leaves even while unloading.
export async function sendStop(signal) {
  return api(EP.stop, { method: "POST", body: {}, keepalive: true, signal });
}

// STOP with the page's word on it (#stop-msg beside the button, which nothing else
// writes): said the moment it is pressed; each try bounded (the server may wait up to
// 30 s on a live loop that went silent); sent again on a failure that may pass (no
// answer, the network, 5xx, 429: STOP is idempotent); and a STOP not confirmed says so,
// with what to do, until the next one.  Resolves with the answer, rejects if none came.
export const STOP_TRY_MS = 3000;
export const STOP_TRIES = 3;
// the pauses before the second and the third try of a STOP refused at once, ms
export const STOP_RETRY_PAUSE_MS = [300, 1000];
let stopRun = 0;

function stopWords(e) {
  if (e && e.name === "AbortError") return `no answer in ${STOP_TRY_MS / 1000} s`;
  return (e && e.message) || String(e);
}

// The STOP also goes over the telemetry socket (the page's Web Worker holds it), at the
// same time as the first POST: the first of the two answers confirms it, and the POST
// is not sent again once the socket has confirmed it.
export async function stopWithWords() {
  const run = ++stopRun;
  const el = document.getElementById("stop-msg");
  const now = () => new Date().toLocaleTimeString();
  const show = (text, kind) => { if (el && run === stopRun) say(el, text, kind); };
  show(`STOP sent at ${now()}…`, "err");
  let confirmed = null;
  const accepted = (r, way) => {
    if (confirmed) return;
    confirmed = r;
    if (r && r.carried_over) {
      show(`STOP accepted at ${now()}${way}: the live loop is restarting, so nothing runs; `
        + "it comes up latched, this STOP with it.", "err");
      return;
    }
    show(`STOP accepted at ${now()}${way}: at rest within ${fmt(r && r.planned_stopping_time_s, 2)} s.`, "err");
  };
  const socket = stopOverSocket(STOP_TRY_MS).then((r) => { if (r) accepted(r, " (over the telemetry socket)"); return r; });
  let last = null;
  for (let k = 1; k <= STOP_TRIES && !confirmed; k++) {
    const ctl = new AbortController();
    const timer = setTimeout(() => ctl.abort(), STOP_TRY_MS);
    try {
      const r = await sendStop(ctl.signal);
      accepted(r, "");
      return r;
    } catch (e) {
      last = e;
      const passing = (e && e.name === "AbortError") || !e.status || e.status >= 500 || e.status === 429;
      if (!passing) break;
      if (k < STOP_TRIES && !confirmed) {
        show(`STOP not confirmed (${stopWords(e)}): sending it again (${k + 1} of ${STOP_TRIES})…`, "err");
        // a refusal that came back at once is tried again after a pause, so the tries
        // span a server's moment of trouble, not a few milliseconds of it (review)
        if (e && e.name !== "AbortError") await new Promise((ok) => setTimeout(ok, STOP_RETRY_PAUSE_MS[k - 1] || 0));
      }
    } finally {
      clearTimeout(timer);
    }
  }
  const r = confirmed || await socket;  // the socket's answer may still be on its way
  if (r) return r;
  show(`STOP NOT CONFIRMED (${stopWords(last)}). Stop the machine another way: from another console, `
    + "or with the emergency stop at the table.", "stop-failed");
  throw last;
}

// STOP over the telemetry socket: resolves with its answer, or null (no page worker, no
// socket open, refused, or no answer within `ms`).  The server executes a STOP that
// comes while one is executed once more after it and answers the newest seq: an answer
// settles every STOP sent before it.
let telemetryWorker = null;
let stopSeq = 0;
const stopWaiters = new Map();
function stopOverSocket(ms) {
  if (!telemetryWorker) return Promise.resolve(null);
  const seq = ++stopSeq;
  return new Promise((resolve) => {
    const timer = setTimeout(() => { stopWaiters.delete(seq); resolve(null); }, ms);
    stopWaiters.set(seq, (answer) => { clearTimeout(timer); resolve(answer); });
    telemetryWorker.postMessage({ cmd: "stop", seq });
  });
}

function stopAnswered(m) {
  for (const [seq, settle] of [...stopWaiters]) {
    if (m.why ? seq !== m.seq : seq > m.seq) continue;  // "no socket": that STOP only
    stopWaiters.delete(seq);
    settle(m.ok ? m.answer : null);
  }
}

// The stale banner's words (in an alert): rewritten once a second at most, or when the
// staleness changes, or a screen reader reads them 20 times a second (review); ``S`` is
// the page's state (its startError, the time of the last words).
export function staleWords(S, age, stale) {
  const now = performance.now();
  if (stale === S.stale && now - (S.staleWordsAt || 0) < 1000) return;
  S.staleWordsAt = now;
  document.getElementById("stale-age").textContent = isFinite(age) ? `is ${fmt(age, 0)} ms old`
    : S.startError ? `not received: the page could not start (${S.startError}); reload it` : "not received yet";
}

// A key typed into a text field is the field's: Space is STOP everywhere else on the
// pages, on a select or a slider too (review 2026-12-21: a jog held with the mouse after
// choosing the joint in its select left Space no STOP).
const NOT_TEXT = new Set(["radio", "checkbox", "range", "button", "submit", "reset", "color", "file", "image"]);
export function isTyping(t) {
  return Boolean(t && ((t.tagName === "INPUT" && !NOT_TEXT.has(t.type)) || t.tagName === "TEXTAREA" || t.isContentEditable));
}

// The arrow keys of a control that takes them (a text field, a select, a slider) are its
// own: the console's nudges leave them alone.
export function ownsArrows(t) {
  return isTyping(t) || Boolean(t && (t.tagName === "SELECT" || (t.tagName === "INPUT" && t.type === "range")));
}

export function say(el, text, kind = "") {
  el.textContent = text;
  el.className = "msg" + (kind ? " " + kind : "");
}

// Lease holder name from a state snapshot (lease may be an object, a name or null).
export function leaseHolder(state) {
  const l = state && state.lease;
  if (!l) return null;
  if (typeof l === "string") return l;
  return l.holder || l.user || null;
}

// The lease is bound to the login, not only to the name (docs/reliability.md): a page
// of the holder's own account that is not that login learns so from a refused heartbeat
// (409), stops claiming the lease (its heartbeats would not count), and offers the
// takeover.  `other` is cleared by a successful acquire, or once the name no longer holds.
// `ended`: this page's login no longer stands (loginClock): the page claims no lease and
// commands nothing until the login is renewed, whatever the states say.
export const loginLease = { other: false, ended: false };

// The body of POST /control/acquire: an admin takes control only by a takeover
// (CONTRACT.md: the lease is the clinician's and the service engineer's; app/lease.py),
// so the admin's page asks for one when the lease is free (as the latest state says);
// when another holds it, none (the server answers 409 and the page offers the explicit
// takeover: review 2026-12-21, an admin's "Take control" or Reset silently took a
// clinician's lease and stopped the move).
export function acquireBody(me, takeover = false, state = null) {
  if (takeover) return { takeover: true };
  return me && me.role === "admin" && !leaseHolder(state) ? { takeover: true } : {};
}

// Start the page's telemetry and heartbeat worker (telemetry-worker.js) with the limits
// of /ui/config (`cfg`, may be null): states go to onState(state, t); a heartbeat refused
// because another login of this user holds the lease (409 while `holds()`) stops this
// page claiming it and calls onOtherLogin(); any other refused heartbeat calls
// onRefused(status).  The page's thread keeps telling the worker it is alive, and its
// visibility, so a frozen or long-hidden page loses the lease.
// Why the server closed the telemetry socket of a login that no longer stands (1008 and
// the code as the reason): the page says so and offers a new login; its STOP still works
// (the server accepts a STOP of an ended or expired login for a while).
const LOGIN_ENDED = {
  token_expired: "it has expired",
  login_ended: "it was ended: logged out, or the password was changed",
  not_authenticated: "the user no longer exists",
  other_user: "another user logged in in this browser",
};

// The two login banners of both pages, in the sticky header before the stale banner:
// the login's end coming (with the password field that renews it) and the login ended.
// Only the words are alerts: the form's answers ("Checking…") are a status of their own,
// not a reason to read the whole banner out again.
const LOGIN_BANNERS = `
  <div id="login-ending" class="banner warn hidden">
    <span role="alert">Your login ends <span id="login-ending-when">–</span>. From then on this page
    cannot move anything: your control is given up and any motion comes to a controlled stop.</span>
    <form id="login-renew" class="renew">
      <input id="login-renew-user" type="text" autocomplete="username" readonly hidden>
      <label>To stay logged in, your password <input id="login-renew-password" type="password"
        autocomplete="current-password" required></label>
      <button type="submit">Stay logged in</button>
      <span id="login-renew-msg" class="msg" role="status"></span>
    </form>
  </div>
  <div id="login-ended" class="banner latched hidden" role="alert">
    Your login no longer stands: <span id="login-ended-why">–</span>. The picture is no longer updated
    and nothing can be moved from this page. Its STOP is accepted only for a while (not after a log out
    in this browser: the page then says "STOP NOT CONFIRMED"): <a id="login-again" href="/login">log in again</a>.
  </div>`;

function mountLoginBanners() {
  if (document.getElementById("login-ended")) return;
  const header = document.querySelector("header.top");
  const tpl = document.createElement("template");
  tpl.innerHTML = LOGIN_BANNERS;
  header.insertBefore(tpl.content, document.getElementById("stale-banner"));
}

// The login's end, said before it comes: `warnS` before the end (/ui/config
// login_warning_s) the banner says when, and that control is then lost; the password
// renews it in place (POST /auth/login with continue_login: the same login goes on, so
// the lease stays held, or nothing changes; the worker then moves the telemetry socket
// to the new cookie).  Every tab of the browser shares the cookie: the tab that renewed
// tells the others at once (a BroadcastChannel), and a tab whose end is near asks the
// server (GET /auth/me: once a minute, every 10 s in the last minute) whether its login
// was renewed.  A socket closed as expired or ended is said to be so unless /auth/me
// shows this user's login standing; a cookie of another user is no renewal, nor is a
// newer login of this user (another `login` in /auth/me: this one was logged out and
// another made in this browser), whose longer end is not this page's.
const LOGIN_WARNING_S = 900;  // if /ui/config did not answer (app/routes/pages.py)
function loginClock(me, cfg, worker, onChange) {
  const warnS = cfg && Number.isFinite(cfg.login_warning_s) ? cfg.login_warning_s : LOGIN_WARNING_S;
  const box = document.getElementById("login-ending");
  const when = document.getElementById("login-ending-when");
  const msg = document.getElementById("login-renew-msg");
  const pw = document.getElementById("login-renew-password");
  const endedBox = document.getElementById("login-ended");
  document.getElementById("login-renew-user").value = me.name;
  let endsAt = Infinity;  // performance.now() of the end (a wall clock step does not move it)
  let askedAt = -Infinity;
  let words = "";
  let ended = null;  // why the login ended, once said (the clock then stops asking)
  const tabs = typeof BroadcastChannel === "function" ? new BroadcastChannel("mns-login") : null;
  const learn = (expiresIn) => {
    if (!Number.isFinite(expiresIn)) return false;
    const at = performance.now() + 1000 * expiresIn;
    const later = at > endsAt + 5000;  // renewed (not the same end read again)
    endsAt = at;
    return later;
  };
  learn(me.expires_in);
  const end = (reason) => {
    if (ended === reason) return;  // said once: the alert is not rewritten
    ended = reason;
    // as the banner says, nothing is moved from here: the page stops claiming the lease
    // (its socket may still carry this login's heartbeats, e.g. when another user's
    // login replaced the cookie), so a lease it holds lapses and any motion stops
    loginLease.ended = true;
    worker.postMessage({ cmd: "lease", held: false });
    if (onChange) onChange();
    box.classList.add("hidden");
    document.getElementById("login-ended-why").textContent = LOGIN_ENDED[reason];
    document.getElementById("login-again").href = "/login?next=" + encodeURIComponent(location.pathname);
    endedBox.classList.remove("hidden");
  };
  const renewed = () => {  // this login goes on: the socket moves to the new cookie
    const was = loginLease.ended;
    loginLease.ended = false;  // it may hold the lease again (take control)
    ended = null;
    if (was && onChange) onChange();
    worker.postMessage({ cmd: "csrf", csrf: csrfToken() });
    worker.postMessage({ cmd: "reconnect" });
    box.classList.add("hidden");
    endedBox.classList.add("hidden");
    words = "";
  };
  // what the server says of this browser's cookie: this user's login, standing (then
  // its end is learned), or null (none; or another user's, said as this login's end),
  // or undefined (no answer)
  const mine = (login) => !me.login || !login || login === me.login;
  const ask = async () => {
    askedAt = performance.now();
    const m = await whoami().catch(() => undefined);
    if (m && m.name !== me.name) { end("other_user"); return null; }
    if (m && !mine(m.login)) return null;  // a newer login in the cookie: not this one
    if (m && learn(m.expires_in)) renewed();
    return m;
  };
  if (tabs) {
    tabs.onmessage = (ev) => {
      const d = ev.data || {};
      if (d.type === "renewed" && d.user === me.name && mine(d.login) && learn(d.expires_in)) renewed();
    };
  }
  const tick = () => {
    if (ended) return;
    const left = (endsAt - performance.now()) / 1000;
    if (!(left <= warnS)) { box.classList.add("hidden"); return; }
    if (left <= 0) {  // past its end: said as ended once the server confirms it
      if (performance.now() - askedAt > 5000) ask().then((m) => { if (m === null && !ended) end("token_expired"); });
      return;
    }
    if (performance.now() - askedAt > (left < 60 ? 10_000 : 60_000)) ask();
    const at = new Date(Date.now() + 1000 * left).toLocaleTimeString([], { hour: "2-digit", minute: "2-digit" });
    const min = Math.floor(left / 60);
    // rewritten when the minute changes, not every second (a screen reader reads it out)
    const w = min >= 1 ? `in ${min} min (at ${at})` : `in less than a minute (at ${at})`;
    if (w !== words) { words = w; when.textContent = w; }
    box.classList.remove("hidden");
  };
  document.getElementById("login-renew").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const password = pw.value;
    pw.value = "";
    say(msg, "Checking…");
    try {
      const r = await api(EP.login, { method: "POST", body: { username: me.name, password, continue_login: true } });
      setCsrf(r.csrf_token);
      if (tabs) tabs.postMessage({ type: "renewed", user: me.name, login: r.login, expires_in: r.expires_in });
      if (!mine(r.login)) {  // the cookie's newer login went on, not this page's
        say(msg, "This browser has a newer login of yours (from another tab), and that one "
          + "was renewed: this page's own login still ends as said. Reload the page to go on "
          + "with the newer one.", "err");
        return;
      }
      learn(r.expires_in);
      renewed();
      say(msg, "");
    } catch (e) {
      say(msg, e.status === 401 ? "Wrong password: the login still ends as said."
        : `Not renewed (${e.message}); the login still ends as said.`, "err");
    }
  });
  setInterval(tick, 1000);
  tick();
  return {
    // the socket closed as expired or ended: so it is, unless the server shows this
    // user's login standing in this browser's cookie (renewed in another tab)
    async ended(reason) {
      const m = await ask();
      if (!m && !ended) end(reason);
    },
  };
}

// Why this page's heartbeats stopped while it held the lease (the worker's policy,
// telemetry-worker.js): the words the page shows, once, when they stop.
function lapseWords(why, at, cfg) {
  const when = new Date(at || Date.now()).toLocaleTimeString();
  const cause = why === "hidden"
    ? `this page was hidden for more than ${fmt(cfg ? cfg.hidden_heartbeat_limit_s : 60, 0)} s`
    : `this page did not respond for more than ${fmt(cfg ? cfg.page_alive_limit_s : 3, 0)} s`;
  return `Control given up at ${when}: ${cause}, so it stopped sending heartbeats, and any motion `
    + "was brought to a controlled stop. Take control again to go on.";
}

export function startTelemetryWorker(cfg, { me, onState, holds, onOtherLogin, onRefused = null, onLapse = null, onLoginChange = null }) {
  mountLoginBanners();
  const worker = telemetryWorker = new Worker("/static/js/telemetry-worker.js");
  const clock = loginClock(me, cfg, worker, onLoginChange);
  // heartbeats answered, by way and outcome ({ws: n, http: n, ws_refused: n, ...}), and
  // why a heartbeat went over HTTP ({http_unconfirmed, http_down, http_late}), for the
  // browser tests and for anyone looking in the browser's console
  const beats = window.mnsHeartbeats = {};
  const count = (k) => { beats[k] = (beats[k] || 0) + 1; };
  const sockets = window.mnsSockets = {};  // the socket's events by status ({open: n, ...})
  // The heartbeats stopped while the lease was held (the worker's policy: hidden too
  // long, or this page's thread frozen): `paused` keeps why until the lease is seen gone
  // (a state without it, or a refused heartbeat: then said once, `lapsed`) or a heartbeat
  // is answered (the lease held: nothing to say).  While lapsed the refusals that follow
  // are not said again; a refusal that asks for something (another login of this user
  // in control, a newer CSRF token) is still handled.
  let paused = null;
  let lapsed = false;
  const leaseTimeoutS = cfg && cfg.safety ? cfg.safety.heartbeat_timeout_s : 0.5;
  let kept = false;  // the lease stayed this user's through the pause: another tab kept it
  const sayLapse = () => {
    if (paused && !lapsed) {
      lapsed = true;
      if (onLapse) onLapse(lapseWords(paused.why, paused.at, cfg));
      worker.postMessage({ cmd: "lease", held: false });  // gone: its heartbeats stop
    }
    paused = null;
  };
  worker.onmessage = (ev) => {
    const m = ev.data;
    if (m.type === "ws") sockets[m.status] = (sockets[m.status] || 0) + 1;
    if (m.type === "stop") { stopAnswered(m); return; }
    if (m.type === "heartbeat" && m.paused) {
      if (!paused && !lapsed && !kept) paused = { why: m.why, at: m.at };
      return;
    }
    if (m.type === "heartbeat" && m.ok) { paused = null; lapsed = false; kept = false; }
    let justSaid = false;  // this refusal said the lapse: nothing more is made of it
    if (m.type === "heartbeat" && (m.status === 409 || m.status === 401) && paused) { sayLapse(); justSaid = true; }
    if (m.type === "heartbeat" && m.via) {
      count(m.via + (m.ok ? "" : "_refused"));
      if (m.why) count(`http_${m.why}`);
      if (m.ms != null) beats.ws_answer_ms_max = Math.max(beats.ws_answer_ms_max || 0, m.ms);
    }
    if (m.type === "state") {
      const mine = leaseHolder(m.state) === me.name;
      if (paused && !mine) sayLapse();
      // still this user's well past a lease timeout after the pause: another page of the
      // login keeps it (a second tab), so this page's pause lost nothing, and the pauses
      // that follow are not this page's to say (until it beats again or the lease goes)
      else if (paused && m.t - paused.at > 1000 * (leaseTimeoutS + 1)) { paused = null; kept = true; }
      if (kept && !mine) kept = false;
      onState(m.state, m.t);
    } else if (justSaid) return;
    else if (m.type === "ws" && m.status === "closed" && m.code === 1008 && LOGIN_ENDED[m.reason]) clock.ended(m.reason);
    else if (m.type === "heartbeat" && m.status === 409 && holds()) {
      loginLease.other = true;  // the name holds it, not this login: stop claiming it
      worker.postMessage({ cmd: "lease", held: false });
      onOtherLogin();
    } else if (m.type === "heartbeat" && m.status === 403) {
      worker.postMessage({ cmd: "csrf", csrf: csrfToken() });  // a newer login's token
      if (onRefused && !lapsed) onRefused(m.status);
    } else if (m.type === "heartbeat" && !m.ok && m.status && m.status !== 200 && !loginLease.other && !lapsed && onRefused) onRefused(m.status);
  };
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  worker.postMessage({ cmd: "start", wsUrl: `${proto}//${location.host}${EP.telemetry}`, heartbeatUrl: EP.heartbeat,
    csrf: csrfToken(), hiddenLimitS: cfg ? cfg.hidden_heartbeat_limit_s : 60,
    pageAliveLimitS: cfg ? cfg.page_alive_limit_s : 3, hidden: document.hidden });
  document.addEventListener("visibilitychange", () => worker.postMessage({ cmd: "visibility", hidden: document.hidden }));
  keepPageAlive(worker);
  return worker;
}

// The page's own thread says it is alive to the heartbeat worker every 200 ms.  The worker
// keeps time in a hidden tab, so its heartbeats alone would keep the lease of a page whose
// thread has frozen (its STOP button and keys dead); while the page is visible, the worker
// stops them when it has not heard from the page for `page_alive_limit_s`, and the
// supervisor stops any motion a heartbeat timeout later (docs/reliability.md).
function keepPageAlive(worker) {
  const tell = () => worker.postMessage({ cmd: "alive" });
  // the worker answers with the longest silences it saw, kept for the browser tests
  worker.addEventListener("message", (ev) => { if (ev.data && ev.data.type === "alive") window.mnsPageAlive = ev.data; });
  tell();
  return setInterval(tell, 200);
}

// This page's login holds the lease, as far as it knows.
export function holdsLease(state, me) {
  const h = leaseHolder(state);
  if (!h || !me || h !== me.name) { loginLease.other = false; return false; }
  return !loginLease.other && !loginLease.ended;
}

export function leaseWords(state, me) {
  const h = leaseHolder(state);
  if (!h) return "Control: free";
  if (!me || h !== me.name) return `Control: ${h}`;
  if (loginLease.ended) return "Control: you, but this page's login ended (log in again)";
  return loginLease.other ? "Control: you, in another login (take over to move it here)" : "Control: you";
}

// Joint value from a snapshot: joints[m][j] may be an object {position, ...} or a number.
export function jointValue(state, m, j, key = "position") {
  const v = state && state.joints && state.joints[m] && state.joints[m][j];
  if (v === undefined || v === null) return NaN;
  if (typeof v === "number") return key === "position" ? v : NaN;
  const k = { position: ["position", "position_load"], velocity: ["velocity"],
    following_error: ["following_error", "following_error_m", "following_error_rad"],
    motor_torque: ["motor_torque_Nm", "motor_torque", "torque_motor_Nm", "torque_Nm"] }[key] || [key];
  for (const kk of k) if (typeof v[kk] === "number") return v[kk];
  return NaN;
}

// Field vector at the target (T) from a snapshot.
export function fieldVector(state) {
  if (!state) return null;
  const f = state.field_T || (state.field && (state.field.field_T || state.field.B_T || state.field.vector_T)) || state.field;
  // a vector with a null (a value that was not finite) is no field to show
  return Array.isArray(f) && f.length === 3 && f.every(Number.isFinite) ? f : null;
}

export function alarmWords(a) {
  if (typeof a === "string") return a;
  return (a && (a.message || a.text || a.code)) || JSON.stringify(a);
}

/** The state's alarms in words into the list ``ul`` ("None" when there are none); redrawn
 *  only when the words change (a state comes 30 times a second). */
export function renderAlarms(ul, alarms) {
  const words = (alarms || []).map(alarmWords);
  const key = JSON.stringify(words);
  if (ul.dataset.key === key) return;
  ul.dataset.key = key;
  ul.replaceChildren(...(words.length ? words.map((t) => { const li = document.createElement("li"); li.textContent = t; return li; })
    : [Object.assign(document.createElement("li"), { className: "none", textContent: "None" })]));
}

export const norm = (v) => Math.hypot(v[0], v[1], v[2]);
export const unit = (v) => { const n = norm(v); return [v[0] / n, v[1] / n, v[2] / n]; };
export const angleBetween = (a, b) => {
  const c = (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]) / (norm(a) * norm(b));
  return Math.acos(Math.max(-1, Math.min(1, c)));
};

// Telemetry freshness: how old the newest state is, as data, not as an arrival.  Each state
// carries the server's publish stamp (published_unix_s).  This browser's clock (its
// monotonic one, so a step of the wall clock does not move it) minus that stamp is the
// latency plus the clock offset between server and browser; its minimum is the offset
// (plus the best latency), so a state's age at arrival is its excess over that minimum.
// The minimum may rise only as fast as two clocks drift apart (DRIFT: 100 ppm), so a delay
// that rises and stays (a congested link) is seen as a delay for hours, not taken for the
// new offset within seconds.  States that queue up behind a busy page arrive old and count
// as old; a state whose simulated time did not advance (a paused loop re-sending its last
// state) does not count as fresh at all.  A second clock needs no offset: the time the
// telemetry Web Worker took the state off the socket (`receivedUnixMs`, this browser's
// Date.now()); the worker's thread is not held up by the page's, so a queue behind a long
// render is measured exactly, however steady it is.  The state's age is the larger of the two.
//
// The one thing the minimum cannot follow is the server's clock stepped back (or slewed
// faster than DRIFT): the offset then rises at once, and every state would look that
// much older for hours (review 2026-12-21: a 1 s step kept the banner up for 2 h).  A
// round trip bounds the offset from below whatever the clocks did: a request sent at
// this clock's b1 and answered with the server's clock s2 (GET /health's server_unix_s)
// proves offset >= b1 - s2, and the minimum is raised to that bound (bound(), every
// CLOCK_PROBE_MS by startClockProbe).  It never raises it past the true offset, so no
// state is taken for fresher than it is.
export const FRESHNESS_DRIFT = 1e-4;
export const CLOCK_PROBE_MS = 2000;
export function freshness() {
  let minSkew = Infinity, minAt = 0;
  let lastTimeS = null, freshAt = 0;
  const clock = () => performance.timeOrigin + performance.now();
  return {
    clock,
    bound(floorMs) {
      if (isFinite(floorMs) && (!isFinite(minSkew) || floorMs > minSkew)) {
        minSkew = floorMs; minAt = performance.now();
      }
    },
    update(st, receivedUnixMs) {
      const now = performance.now();
      const advancing = st.time_s === undefined || st.time_s !== lastTimeS;
      lastTimeS = st.time_s;
      let publishedAt = now;
      const pub = Number(st.published_unix_s);
      if (isFinite(pub) && pub > 0) {
        const skew = clock() - 1000 * pub;
        const allowed = minSkew + FRESHNESS_DRIFT * (now - minAt);  // drift since the minimum
        if (!(skew >= allowed)) { minSkew = skew; minAt = now; }
        else { minSkew = allowed; minAt = now; }
        publishedAt = now - (skew - minSkew);
      }
      const rx = Number(receivedUnixMs);
      if (isFinite(rx) && rx > 0) publishedAt = Math.min(publishedAt, now - Math.max(0, Date.now() - rx));
      if (advancing && publishedAt > freshAt) freshAt = publishedAt;
    },
    ageMs() { return freshAt ? performance.now() - freshAt : Infinity; },
  };
}

// Bound the page's clock offset by a round trip to the server every CLOCK_PROBE_MS (see
// freshness): ``fresh`` is the page's freshness().  A failed probe changes nothing.
export function startClockProbe(fresh) {
  const probe = async () => {
    const b1 = fresh.clock();
    try {
      const r = await fetch(API + "/health", { cache: "no-store" });
      const s2 = Number((await r.json()).server_unix_s);
      if (r.ok && isFinite(s2) && s2 > 0) fresh.bound(b1 - 1000 * s2);
    } catch { /* the next one */ }
  };
  probe();
  return setInterval(probe, CLOCK_PROBE_MS);
}
