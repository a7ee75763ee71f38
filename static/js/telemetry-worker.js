// Web Worker: holds the telemetry WebSocket and sends the lease heartbeats.
//
// Browsers throttle timers of hidden tabs to about once a second (Chrome), which would let
// a lease with a 0.5 s timeout lapse; a worker's timers keep time.  Policy, stated on the
// console page: while the console is hidden, heartbeats go on for at most `hiddenLimitS`
// seconds (a move in progress finishes); after that they stop, the server's supervisor
// brings any motion to a controlled stop and frees the lease.  While the console is
// visible, the page's own thread must say it is alive (`{cmd: "alive"}`, every 200 ms):
// a page frozen for `pageAliveLimitS` (its STOP button dead) sends no more heartbeats.
//
// The heartbeats go over the telemetry WebSocket (`{"type": "heartbeat", "seq": n}`,
// answered `heartbeat_ack` or `heartbeat_refused` with the status a POST would have had
// and the same seq), one at a time.  A heartbeat goes as POST /control/heartbeat instead
// whenever the socket is down, has not yet answered one ("unconfirmed"), or leaves one
// unanswered for LATE_MS ("late": then at once, and at every period while it waits), so
// a socket that dies or stalls costs 80 ms before the heartbeats go over HTTP (the lease
// lapses after 0.5 s).  An unanswered socket heartbeat is given up after 1 s.
//
// A STOP pressed on the page also goes on the socket ({cmd: "stop", seq}: `{"type":
// "stop", "seq": n}`), beside its POST /stop, and its answer comes back as
// {type: "stop", ok, seq, answer}: two ways, so a STOP gets through when one is held up.
"use strict";

let ws = null;
let wsUrl = "";
let heartbeatUrl = "/api/v1/control/heartbeat";
let csrf = "";
let leaseHeld = false;
let hiddenSince = null;
let hiddenLimitS = 60;
let periodMs = 150;
let hbTimer = null;
let reconnectTimer = null;
let lastHbOk = 0;
let wsHeartbeat = false;  // the open socket has answered a heartbeat: it carries them
let wsSeq = 0;            // the seq of the last heartbeat sent on the socket
let wsWaiting = 0;        // the seq of the one it has not answered yet (0: none)
let wsSentAt = 0;         // when (now()) that one went
const WS_GIVE_UP_MS = 1000;
const LATE_MS = 80;  // a socket heartbeat unanswered this long also goes over HTTP
let inFlight = 0;
// the page's liveness and visibility are timed on the worker's monotonic clock (a wall
// clock step back must not switch the frozen-page rule off)
const now = () => performance.now();
let lastAlive = now();
let pageAliveLimitS = 3;
let maxAliveGapMs = 0;      // the page's thread's longest silence while shown
let maxAliveGapHeldMs = 0;  // the same, while the lease is held (where the limit acts)

function post(msg) { self.postMessage(msg); }

// Open the telemetry socket.  Each socket's handlers act only while it is the current one
// (`ws`).  A successor (`replace`: the login was renewed, and the current socket's
// credential expires with the old login) waits in `pending` until it is open, then takes
// over and the old one is closed: the states go on without a gap that would read as stale.
let pending = null;
let replaceTries = 0;
function connect(replace = false) {
  if (!wsUrl) return;
  let sock;
  try { sock = new WebSocket(wsUrl); } catch (e) { post({ type: "ws", status: "error", error: String(e) }); if (!replace) retry(); return; }
  if (replace) {
    if (pending) pending.close(1000, "replaced");
    pending = sock;
  } else {
    if (ws && ws !== sock) ws.close(1000, "replaced");  // never two current sockets
    ws = sock;
  }
  sock.onopen = () => {
    if (sock === pending) {  // the successor takes over
      const old = ws;
      ws = sock; pending = null; replaceTries = 0;
      // the old one's retry, if it closed meanwhile, would open a third socket
      if (reconnectTimer) { clearTimeout(reconnectTimer); reconnectTimer = null; }
      // a heartbeat waiting on the old socket is given up: over HTTP until this one answers
      wsHeartbeat = false; wsWaiting = 0;
      if (old) old.close(1000, "renewed");
    }
    if (sock === ws) post({ type: "ws", status: "open" });
  };
  sock.onmessage = (ev) => {
    let data;
    try { data = JSON.parse(ev.data); } catch { return; }
    // a STOP's answer counts from whichever socket it went on (one being replaced too)
    if (data && (data.type === "stop_ack" || data.type === "stop_refused")) {
      post({ type: "stop", ok: data.type === "stop_ack", seq: data.seq, answer: data });
      return;
    }
    if (sock !== ws) return;
    if (data && (data.type === "heartbeat_ack" || data.type === "heartbeat_refused")) {
      const ok = data.type === "heartbeat_ack";
      let ms = null;  // null: the answer to one given up on
      if (wsWaiting && data.seq === wsWaiting) {
        ms = Math.round(now() - wsSentAt);
        // a server error on the socket's path is no proof that the socket carries them
        wsHeartbeat = ok || !(data.status >= 500); wsWaiting = 0;
      }
      if (ok) lastHbOk = Date.now();
      post({ type: "heartbeat", ok, via: "ws", status: ok ? 200 : data.status, detail: data.detail, ms });
      return;
    }
    if (data && data.type && data.type !== "state" && !("joints" in data)) { post({ type: "message", data }); return; }
    post({ type: "state", state: data.state || data, t: Date.now() });
  };
  sock.onclose = (ev) => {
    if (sock === pending) {
      // the old socket goes on until its login's end, when it closes and the socket is
      // opened again anyway; meanwhile the replacement is tried again, three times
      pending = null;
      post({ type: "ws", status: "replace_failed", code: ev.code });
      if (++replaceTries < 3) setTimeout(() => { if (ws && ws.readyState === WebSocket.OPEN && !pending) connect(true); }, 1000);
      return;
    }
    if (sock !== ws) return;  // a replaced socket: its successor is already there
    post({ type: "ws", status: "closed", code: ev.code, reason: ev.reason });
    ws = null; wsHeartbeat = false; wsWaiting = 0; retry();
  };
  sock.onerror = () => { if (sock === ws) post({ type: "ws", status: "error" }); };
}

function retry() {
  if (reconnectTimer) return;
  reconnectTimer = setTimeout(() => { reconnectTimer = null; connect(); }, 500);
}

async function beat() {
  if (!leaseHeld) return;
  if (hiddenSince !== null && (now() - hiddenSince) / 1000 > hiddenLimitS) {
    post({ type: "heartbeat", ok: false, paused: true, why: "hidden", at: Date.now() });
    return;
  }
  if (hiddenSince === null && (now() - lastAlive) / 1000 > pageAliveLimitS) {
    post({ type: "heartbeat", ok: false, paused: true, why: "page frozen", at: Date.now() });
    return;
  }
  const open = ws && ws.readyState === WebSocket.OPEN;
  if (open && wsWaiting && now() - wsSentAt > WS_GIVE_UP_MS) {
    wsWaiting = 0; wsHeartbeat = false;  // lost: over HTTP until the socket answers again
  }
  let sent = false;
  if (open && !wsWaiting) {
    wsSeq += 1;
    ws.send(JSON.stringify({ type: "heartbeat", seq: wsSeq }));
    wsWaiting = wsSeq; wsSentAt = now(); sent = true;
    // not answered within LATE_MS: over HTTP at once, not a period later
    const seq = wsSeq;
    setTimeout(() => { if (wsWaiting === seq && wsHeartbeat && leaseHeld) httpBeat("late"); }, LATE_MS);
  }
  if (sent && wsHeartbeat) return;  // the socket carries them and answered the last one
  await httpBeat(!open ? "down" : !wsHeartbeat ? "unconfirmed" : "late");
}

// One POST /control/heartbeat at a time (`why` it went over HTTP, for the page's counts).
async function httpBeat(why) {
  if (inFlight && now() - inFlight < 1000) return; // one at a time
  inFlight = now();
  try {
    const r = await fetch(heartbeatUrl, { method: "POST", credentials: "same-origin",
      headers: { "X-CSRF-Token": csrf, "Content-Type": "application/json" }, body: "{}" });
    post({ type: "heartbeat", ok: r.ok, via: "http", why, status: r.status });
  } catch (e) {
    post({ type: "heartbeat", ok: false, via: "http", why, error: String(e) });
  } finally {
    inFlight = 0;
  }
}

self.onmessage = (ev) => {
  const m = ev.data || {};
  if (m.cmd === "start") {
    wsUrl = m.wsUrl; heartbeatUrl = m.heartbeatUrl || heartbeatUrl; csrf = m.csrf || "";
    if (m.hiddenLimitS) hiddenLimitS = m.hiddenLimitS;
    if (m.periodMs) periodMs = m.periodMs;
    if (m.pageAliveLimitS) pageAliveLimitS = m.pageAliveLimitS;
    hiddenSince = m.hidden ? now() : null;  // a page loaded in a background tab
    lastAlive = now();
    connect();
    if (!hbTimer) hbTimer = setInterval(beat, periodMs);
  } else if (m.cmd === "lease") {
    const was = leaseHeld; leaseHeld = !!m.held;
    if (leaseHeld && !was) beat();
  } else if (m.cmd === "csrf") {
    csrf = m.csrf || "";
  } else if (m.cmd === "reconnect") {
    // a socket down now reconnects by itself (on the cookie of the moment); an open one
    // is replaced by one on the renewed login's cookie
    if (ws && ws.readyState === WebSocket.OPEN) { replaceTries = 0; connect(true); }
  } else if (m.cmd === "alive") {
    const t = now();
    if (hiddenSince === null) {
      maxAliveGapMs = Math.max(maxAliveGapMs, t - lastAlive);
      if (leaseHeld) maxAliveGapHeldMs = Math.max(maxAliveGapHeldMs, t - lastAlive);
    }
    lastAlive = t;
    post({ type: "alive", maxGapMs: maxAliveGapMs, maxGapHeldMs: maxAliveGapHeldMs });
  } else if (m.cmd === "visibility") {
    hiddenSince = m.hidden ? now() : null;
    lastAlive = now();  // the page's thread just ran
  } else if (m.cmd === "stop") {
    // STOP's second way, beside the page's POST /stop: on the socket if it is open
    if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify({ type: "stop", seq: m.seq }));
    else post({ type: "stop", ok: false, seq: m.seq, why: "no socket" });
  } else if (m.cmd === "send" && ws && ws.readyState === WebSocket.OPEN) {
    ws.send(JSON.stringify(m.data));
  }
};
