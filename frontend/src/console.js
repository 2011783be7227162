// The operator console: commands over REST, telemetry over a WebSocket, plots with uPlot.
// Everything the page shows comes from the server; the page keeps no state of the stage.
"use strict";

const API = "/api/v1";
const STEPS_UM = [0.01, 0.1, 1, 10, 100, 1000];
const HOLD_MS = 300;          // a press longer than this is hold-to-jog
const RENEW_MS = 200;         // hold-to-jog renews well within the server's 0.5 s deadman
const STALE_MS = 1000;        // no telemetry this long: the readouts are stale
const WINDOW_S = 10;          // plot history
const DECIMATE = 10;          // 1 kHz samples -> 100 Hz plot points
const POINTS = WINDOW_S * 1000 / DECIMATE;
const FRAME_MS = 40;          // plot redraw period: 25 frames a second

const $ = (id) => document.getElementById(id);
const clientId = localStorage.getItem("piezo-client-id") ||
  `console-${Math.random().toString(16).slice(2, 8)}`;
localStorage.setItem("piezo-client-id", clientId);
$("client-id").textContent = clientId;
// The control lease's token: the proof that this page holds control (the client id above is a
// name only). Kept per tab, so a reload keeps control and another tab does not share it.
let leaseToken = sessionStorage.getItem("piezo-lease-token");
function keepLease(token) {
  leaseToken = token;
  if (token) sessionStorage.setItem("piezo-lease-token", token);
  else sessionStorage.removeItem("piezo-lease-token");
}

function stepLabel(um) {
  return um < 1 ? `${Math.round(um * 1000)} nm` : um >= 1000 ? `${um / 1000} mm` : `${um} um`;
}
for (const um of STEPS_UM) {
  const o = document.createElement("option");
  o.value = String(um); o.textContent = stepLabel(um);
  $("jog-step").appendChild(o);
}
$("jog-step").value = "1";

function headers() {
  const h = { "Content-Type": "application/json", "X-Client-Id": clientId };
  const token = $("token").value.trim();
  if (token) h.Authorization = `Bearer ${token}`;
  if (leaseToken) h["X-Lease-Token"] = leaseToken;
  return h;
}
function socketUrl(path, params) {
  const q = new URLSearchParams(params);
  const token = $("token").value.trim();
  if (token) q.set("token", token);
  return `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}${API}${path}?${q}`;
}

function describe(detail) {
  if (Array.isArray(detail)) {
    return detail.map((d) => d.msg + (d.loc && d.loc.length > 1 ? ` (${d.loc.slice(1).join(".")})` : "")).join("; ");
  }
  return String(detail);
}

function say(text) { $("message").textContent = text || ""; }

async function api(method, path, body) {
  const r = await fetch(API + path, { method, headers: headers(), body: body === undefined ? undefined : JSON.stringify(body) });
  let data = null;
  try { data = await r.json(); } catch (_) { /* empty body */ }
  const granted = r.headers.get("X-Lease-Token") || (data && data.lease_token);
  if (granted) keepLease(granted);
  if (!r.ok) {
    const text = data && data.detail !== undefined ? describe(data.detail) : `${r.status} ${r.statusText}`;
    throw new Error(text);
  }
  return data;
}

async function command(method, path, body) {
  try { const d = await api(method, path, body); say(""); return d; }
  catch (e) { say(e.message); return null; }
}

// --- move -----------------------------------------------------------------------------------
const NUMBER = /^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$/;
$("move-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  const text = $("target").value.trim();
  if (!NUMBER.test(text)) { say(`target: "${text}" is not a number of micrometres`); return; }
  const value = Number(text);
  command("POST", "/move", $("relative").checked ? { by_um: value } : { target_um: value });
});

// --- jog: click for one step, hold for continuous ------------------------------------------
function stepUm() { return Number($("jog-step").value); }
function shiftStep(factor) {
  const i = STEPS_UM.indexOf(stepUm()) + factor;
  if (i >= 0 && i < STEPS_UM.length) $("jog-step").value = String(STEPS_UM[i]);
}
$("step-up").onclick = () => shiftStep(1);
$("step-down").onclick = () => shiftStep(-1);

let hold = null;  // {sign, timer, socket, renew}
function jogPress(sign) {
  if (hold) return;
  hold = { sign, socket: null, renew: null };
  hold.timer = setTimeout(() => startContinuous(sign), HOLD_MS);
}
function startContinuous(sign) {
  if (!hold) return;
  const v = Math.min(stepUm() * 10, 5000) * sign;
  const params = { client: clientId };
  if (leaseToken) params.lease = leaseToken;
  const ws = new WebSocket(socketUrl("/ws/jog", params));
  hold.socket = ws;
  const send = () => { if (ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify({ velocity_um_s: v })); };
  ws.onopen = () => { send(); hold && (hold.renew = setInterval(send, RENEW_MS)); };
  ws.onmessage = (m) => {
    const d = JSON.parse(m.data);
    if (d.lease_token) keepLease(d.lease_token);
    if (d.error) say(d.error);
    if (d.ended && hold && hold.socket === ws) abortJog();  // a stop from anyone ended it
  };
}
function abortJog() {
  // Stop and e-stop end a hold-to-jog for good: no tweak, no renewal that would restart it.
  // Resolves once the jog socket has closed, so a renewal still in flight cannot arrive after
  // the stop (at most 300 ms).
  if (!hold) return Promise.resolve();
  const h = hold; hold = null;
  clearTimeout(h.timer);
  clearInterval(h.renew);
  if (!h.socket || h.socket.readyState === WebSocket.CLOSED) return Promise.resolve();
  return new Promise((done) => {
    h.socket.addEventListener("close", () => done());
    setTimeout(done, 300);
    h.socket.close();
  });
}
function stopNow() { abortJog().then(() => command("POST", "/stop")); }
function jogRelease() {
  if (!hold) return;
  const h = hold; hold = null;
  clearTimeout(h.timer);
  if (h.socket) {            // continuous: closing the socket stops the jog on the server
    clearInterval(h.renew);
    h.socket.close();
    command("POST", "/jog/stop");
  } else {
    command("POST", "/jog", { step_um: h.sign * stepUm() });
  }
}
for (const [id, sign] of [["jog-plus", 1], ["jog-minus", -1]]) {
  const b = $(id);
  b.addEventListener("pointerdown", (e) => { e.preventDefault(); jogPress(sign); });
  b.addEventListener("pointerup", jogRelease);
  b.addEventListener("pointerleave", jogRelease);
}
window.addEventListener("blur", jogRelease);
document.addEventListener("visibilitychange", () => { if (document.hidden) jogRelease(); });
document.addEventListener("keydown", (e) => {
  if (e.target.tagName === "INPUT" || e.target.tagName === "SELECT") return;
  if (e.key === "Escape") { stopNow(); e.preventDefault(); return; }
  if (e.repeat) return;
  if (e.key === "ArrowRight" || e.key === "ArrowUp") { jogPress(1); e.preventDefault(); }
  if (e.key === "ArrowLeft" || e.key === "ArrowDown") { jogPress(-1); e.preventDefault(); }
});
document.addEventListener("keyup", (e) => {
  if (["ArrowRight", "ArrowUp", "ArrowLeft", "ArrowDown"].includes(e.key)) jogRelease();
});

// --- safety and access -----------------------------------------------------------------------
$("stop").onclick = stopNow;
// E-stop goes out at once; the loop ignores any jog command while e-stopped.
$("estop").onclick = () => { command("POST", "/estop"); abortJog(); };
$("reset").onclick = () => command("POST", "/reset");
$("lease-take").onclick = () => command("POST", "/lease/takeover");
$("lease-release").onclick = () => command("DELETE", "/lease").then((d) => { if (d) keepLease(null); });

// --- status: telemetry WebSocket (fast) and GET /state (the rest) ---------------------------
let latest = null;
let lastMessage = 0;
const hist = { t: new Float64Array(POINTS), pos: new Float64Array(POINTS), tgt: new Float64Array(POINTS),
  err: new Float64Array(POINTS), vcm: new Float64Array(POINTS), pzt: new Float64Array(POINTS),
  ueq: new Float64Array(POINTS), du: new Float64Array(POINTS), n: 0, head: 0 };
let block = 0, pztMax = 0;

function push(s) {
  pztMax = Math.max(pztMax, s.pzt_voltage_v);
  if (++block < DECIMATE) return;
  block = 0;
  const i = hist.head;
  hist.t[i] = s.t_s; hist.pos[i] = s.position_um ?? NaN; hist.tgt[i] = s.target_um ?? NaN;
  hist.err[i] = s.position_um == null || s.target_um == null ? NaN : (s.target_um - s.position_um) * 1000;
  hist.vcm[i] = s.vcm_voltage_v; hist.pzt[i] = pztMax; pztMax = 0;
  hist.ueq[i] = s.u_eq_v ?? 0; hist.du[i] = s.delta_u_v ?? 0;
  hist.head = (i + 1) % POINTS; hist.n = Math.min(hist.n + 1, POINTS);
}

let backoff = 250;
// The page shows the console's first axis (the one its one-axis routes act on): its name
// comes from GET /axes, and the socket carries that axis only.
let firstAxis = null;
async function connect() {
  const retry = () => { setTimeout(connect, backoff); backoff = Math.min(backoff * 2, 3000); };
  if (firstAxis === null) {
    try { firstAxis = (await api("GET", "/axes"))[0].name; } catch (e) { retry(); return; }
  }
  const ws = new WebSocket(socketUrl("/ws/telemetry", { ack: "1", axes: firstAxis }));
  ws.onopen = () => { backoff = 250; };
  ws.onmessage = (m) => {
    const message = JSON.parse(m.data);
    const samples = message.samples;
    for (const s of samples) push(s);
    if (samples.length) {
      latest = samples[samples.length - 1]; lastMessage = performance.now();
      // Acknowledged once drawn into the history: a page that falls behind (a busy tab) gets
      // the newest samples when it catches up, never a backlog of stale ones.
      ws.send(JSON.stringify({ ack: latest.seq, axis: message.axis }));
    }
  };
  ws.onclose = retry;
  ws.onerror = () => ws.close();
}
connect();

function fmt(v, digits) { return v == null || Number.isNaN(v) ? "-" : v.toFixed(digits); }

setInterval(() => {
  const live = performance.now() - lastMessage < STALE_MS;
  const c = $("connection");
  c.textContent = live ? "live" : "stale - reconnecting";
  c.className = live ? "live" : "stale";
  c.dataset.state = live ? "live" : "stale";
}, 250);

async function pollState() {
  try {
    const s = await api("GET", "/state");
    $("pulses").textContent = String(s.pulses);
    $("fault").textContent = s.fault || "none";
    $("in-position").className = s.in_position ? "light on" : "light";
    $("in-position").dataset.on = s.in_position ? "1" : "0";
    const asked = leaseToken;
    const lease = await api("GET", "/lease");
    // Taken over, released elsewhere or expired: the token this page kept is void.
    if (asked && asked === leaseToken && !lease.yours) keepLease(null);
    $("lease-holder").textContent = lease.holder ? (lease.yours ? `${lease.holder} (this console)` : lease.holder) : "free";
  } catch (_) { /* the connection indicator says it */ }
}
setInterval(pollState, 200);

async function pollStorage() {  // the recorded telemetry the data directory holds
  try {
    const h = await api("GET", "/health");
    const mb = h.telemetry_mb;
    if (mb !== undefined) $("storage").textContent = mb < 1 ? `${Math.round(mb * 1000)} kB` : `${mb.toFixed(1)} MB`;
  } catch (_) { /* the connection indicator says it */ }
}
pollStorage();
setInterval(pollStorage, 5000);

function render() {
  const s = latest;
  if (s) {
    $("mode").textContent = s.mode;
    $("position").textContent = fmt(s.position_um, 3);
    $("target-readout").textContent = fmt(s.target_um, 3);
    $("error").textContent = s.position_um == null || s.target_um == null ? "-" : fmt((s.target_um - s.position_um) * 1000, 0);
    $("vcm").textContent = fmt(s.vcm_voltage_v, 3);
    $("pzt").textContent = fmt(s.pzt_voltage_v, 1);
  }
}

// --- plots -----------------------------------------------------------------------------------
function makePlot(el, series, yLabel, range) {
  const width = Math.max(el.clientWidth, 400);
  return new uPlot({
    width, height: 150, legend: { show: true, live: false }, cursor: { show: false },
    scales: { x: { time: false }, y: range ? { range } : {} },
    axes: [{ label: "t (s)" }, { label: yLabel }],
    series: [{}, ...series],
  }, [[], ...series.map(() => [])], el);
}
let zoomed = false;
const errRange = (u, min, max) => (zoomed ? [-100, 100] : uPlot.rangeNum(min, max, 0.1, true));
const plots = {
  position: makePlot($("plot-position"), [{ label: "position um", stroke: "#1c7ed6" }, { label: "target um", stroke: "#222", dash: [5, 5] }], "um"),
  error: makePlot($("plot-error"), [{ label: "error nm", stroke: "#e8590c" }], "nm", errRange),
  drives: makePlot($("plot-drives"), [{ label: "VCM V", stroke: "#2b8a3e" }, { label: "PZT V (peak)", stroke: "#c92a2a" }], "V"),
  ivsc: makePlot($("plot-ivsc"), [{ label: "U_eq V", stroke: "#5f3dc4" }, { label: "Delta U V", stroke: "#f08c00" }], "V"),
};
function ordered(a) {
  const n = hist.n, out = new Array(n);
  const start = (hist.head - n + POINTS) % POINTS;
  for (let k = 0; k < n; k++) out[k] = a[(start + k) % POINTS];
  return out;
}
// Redraws per second and the time they take, for `piezo-console bench console`.
const frameStats = { frames: 0, drawMs: 0 };
window.consoleStats = frameStats;
setInterval(() => {
  render();
  if (!hist.n) return;
  const t0 = performance.now();
  zoomed = latest && (latest.mode === "precision" || latest.mode === "holding");
  const t = ordered(hist.t);
  plots.position.setData([t, ordered(hist.pos), ordered(hist.tgt)]);
  plots.error.setData([t, ordered(hist.err)]);
  plots.drives.setData([t, ordered(hist.vcm), ordered(hist.pzt)]);
  plots.ivsc.setData([t, ordered(hist.ueq), ordered(hist.du)]);
  frameStats.frames += 1;
  frameStats.drawMs += performance.now() - t0;
}, FRAME_MS);
// The 3D scene, through this server's own port (/viser/), when the server runs one.
api("GET", "/scene").then((s) => {
  if (s.viser_port) { $("scene").src = "/viser/"; $("scene-panel").hidden = false; }
}).catch(() => {});
window.__console = { plots, hist };
