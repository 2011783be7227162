// The operator console: commands over REST, telemetry over one WebSocket for every axis, plots
// with uPlot. Everything the page shows comes from the server; the page keeps no state of the
// stage. One card per axis (GET /axes, in the console's order); Stop, E-STOP and Reset act on
// every axis.
import * as f from "./format.js";
import { fitToPanel, makePlot } from "./plots.js";

const API = "/api/v1";
const STEPS_UM = [0.01, 0.1, 1, 10, 100, 1000];
const HOLD_MS = 300;          // a press longer than this is hold-to-jog
const RENEW_MS = 200;         // hold-to-jog renews well within the server's 0.5 s deadman
const STALE_MS = 1000;        // no telemetry this long: the readouts are stale
const WINDOW_S = 10;          // plot history
const DECIMATE = 10;          // 1 kHz samples -> 100 Hz plot points
const POINTS = WINDOW_S * 1000 / DECIMATE;
const FRAME_MS = 40;          // plot redraw period: 25 frames a second
// Modes in which the target is where the controller is taking the table, so an error against
// it means something; in the others (idle, jogging, stopping, fault, estop) no error is shown.
// The mode sets, as the console defines them (GET /modes, read before the axes are built).
const TRACKING = new Set();
const LATCHED = new Set();
async function loadModes() {
  for (const m of await api("GET", "/modes")) {
    if (m.tracking) TRACKING.add(m.mode);
    if (m.latched) LATCHED.add(m.mode);
  }
}

const $ = (id) => document.getElementById(id);
// Text written only when it changes: the readouts are redrawn 25 times a second, and an
// unchanged text costs the browser nothing this way.
const UNIT_SUFFIX = /_(m|n|a|h|ohm|kg|v|n_per_m|m_s|m_s2|rad_s)$/;  // a measured value's key less its unit
function setText(el, text) { if (el.textContent !== text) el.textContent = text; }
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
$("token").value = sessionStorage.getItem("piezo-token") || "";
$("token").addEventListener("change", () => sessionStorage.setItem("piezo-token", $("token").value.trim()));

// --- talking to the console ------------------------------------------------------------------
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
// The server writes "um" (ASCII, for scripts and logs); the page says µm.
const micro = (text) => text.replace(/(\d|\)) um\b/g, "$1 µm");
function describe(detail) {
  if (Array.isArray(detail)) {
    return micro(detail.map((d) => d.msg + (d.loc && d.loc.length > 1 ? ` (${d.loc.slice(1).join(".")})` : "")).join("; "));
  }
  return micro(String(detail));
}

class ApiError extends Error {
  constructor(status, detail, text) { super(text); this.status = status; this.detail = detail; }
}

async function api(method, path, body) {
  const r = await fetch(API + path, { method, headers: headers(), body: body === undefined ? undefined : JSON.stringify(body) });
  let data = null;
  try { data = await r.json(); } catch (_) { /* empty body */ }
  const granted = r.headers.get("X-Lease-Token") || (data && data.lease_token);
  if (granted) keepLease(granted);
  if (!r.ok) {
    const detail = data && data.detail !== undefined ? data.detail : null;
    throw new ApiError(r.status, detail, detail !== null ? describe(detail) : `${r.status} ${r.statusText}`);
  }
  return data;
}

// The message line under the banner: what the last command came to. A refusal because another
// console holds control says who, and offers to take over.
const LEASE_REFUSAL = /^another console has control: (.+?) since ([0-9:]+)/;
function say(text, prefix = "") {
  const m = $("message");
  m.replaceChildren();
  if (!text) { delete m.dataset.kind; return; }
  const lease = LEASE_REFUSAL.exec(text);
  if (lease) {
    m.dataset.kind = "lease";
    m.append(`${prefix}another console has control: ${lease[1]} since ${lease[2]}. `);
    const b = document.createElement("button");
    b.textContent = "Take over"; b.dataset.testid = "message-take";
    b.onclick = () => takeOver();
    m.append(b);
    return;
  }
  m.dataset.kind = "error";
  m.textContent = prefix + micro(text);
}
async function command(method, path, body, axisName) {
  try { const d = await api(method, path, body); say(""); return d; }
  catch (e) { say(e.message, axisName && axisNames.length > 1 ? `${axisName}: ` : ""); return null; }
}

// --- axes: one card each ---------------------------------------------------------------------
const axes = new Map();   // name -> Axis
let axisNames = [];
let selected = null;      // the axis the arrow keys jog
let plotted = null;       // the axis the live plots show

function newHistory() {
  return { t: new Float64Array(POINTS), pos: new Float64Array(POINTS), tgt: new Float64Array(POINTS),
    err: new Float64Array(POINTS), vcm: new Float64Array(POINTS), pzt: new Float64Array(POINTS),
    ueq: new Float64Array(POINTS), du: new Float64Array(POINTS), n: 0, head: 0, block: 0, pztMax: 0 };
}

class Axis {
  constructor(info) {
    this.name = info.name;
    this.info = info;           // the last GET /axes entry: stage, config, state
    this.latest = null;         // the last telemetry sample
    this.hist = newHistory();
    this.hold = null;           // a jog button held: {sign, timer, socket, renew}
    const card = $("axis-card").content.firstElementChild.cloneNode(true);
    card.dataset.axis = this.name;
    card.querySelector(".name").textContent = this.name;
    card.querySelector(".stage").textContent = info.stage;
    this.card = card;
    const named = Object.fromEntries([...card.querySelectorAll("[data-testid]")].map((e) => [e.dataset.testid, e]));
    this.q = (id) => named[id];
    const step = this.q("jog-step");
    for (const u of STEPS_UM) {
      const o = document.createElement("option");
      o.value = String(u); o.textContent = f.length(u);
      step.appendChild(o);
    }
    step.value = "1";
    this.q("move-form").addEventListener("submit", (ev) => { ev.preventDefault(); this.moveFromForm(); });
    this.q("jog-step-up").onclick = () => this.shiftStep(1);
    this.q("jog-step-down").onclick = () => this.shiftStep(-1);
    for (const [id, sign] of [["jog-plus", 1], ["jog-minus", -1]]) {
      const b = this.q(id);
      b.addEventListener("pointerdown", (e) => { e.preventDefault(); this.jogPress(sign); });
      b.addEventListener("pointerup", () => this.jogRelease());
      b.addEventListener("pointerleave", () => this.jogRelease());
    }
    card.addEventListener("focusin", () => select(this.name));
    card.addEventListener("pointerdown", () => select(this.name));
    this.commissionTimer = null;
    this.q("commission-button").onclick = () => this.commission();
    this.q("commission-cancel").onclick = () =>
      command("POST", this.path("/commission/cancel"), undefined, this.name).then((d) => d && this.showCommission(d));
    this.pollCommission();  // one may be running already (started by a script or another page)
  }

  // Commissioning: started here, followed by polling its job until it ends.
  async commission() {
    const d = await command("POST", this.path("/commission"), undefined, this.name);
    if (d) { this.showCommission(d); this.followCommission(); }
  }
  followCommission() {
    if (this.commissionTimer) return;
    this.commissionTimer = setInterval(() => this.pollCommission(), 300);
  }
  async pollCommission() {
    let d;
    try { d = await api("GET", this.path("/commission")); } catch (_) { return; }
    this.showCommission(d);
    if (d.state === "running") this.followCommission();
    else if (this.commissionTimer) { clearInterval(this.commissionTimer); this.commissionTimer = null; }
  }
  showCommission(d) {
    const panel = this.q("commission-panel");
    if (panel.dataset.state !== d.state) panel.dataset.state = d.state;
    const running = d.state === "running";
    this.q("commission-cancel").hidden = !running;
    this.q("commission-button").disabled = running;
    const status = d.state === "none" ? "" : running ? `commissioning: ${d.step}…` : `${d.state}: ${micro(d.message || "")}`;
    setText(this.q("commission-status"), status);
    const list = this.q("commission-steps");
    if (list.childElementCount !== d.steps.length) {
      list.replaceChildren(...d.steps.map((s) => {
        const li = document.createElement("li");
        li.dataset.step = s.step;
        const values = Object.entries(s.values).map(([k, m]) => `${k.replace(UNIT_SUFFIX, "").replaceAll("_", " ")} ${f.measured(m.value, m.uncertainty, m.unit)}${m.source === "nominal" ? ` (nominal: ${m.reason || "not measured"})` : ""}`);
        li.textContent = `${s.step}: ${values.join("; ")}`;
        return li;
      }));
    }
    if (!running && d.state === "done") this.info.model = d.model;
    this.showCommissionPlot(d.plot);
  }
  /** The last experiment: the reading (and the coil current, dashed) against time, or each
   * pulse's step against its amplitude; each on its own scale, the ranges in the caption. */
  showCommissionPlot(p) {
    const svg = this.q("commission-plot"), figure = svg.parentElement;
    const key = p ? `${p.experiment}:${p.x.length}:${p.y[0]}` : "";
    if (svg.dataset.key === key) return;
    svg.dataset.key = key;
    figure.hidden = !p;
    if (!p) return;
    const W = 300, H = 90, NS = "http://www.w3.org/2000/svg";
    const span = (v) => { const lo = Math.min(...v), hi = Math.max(...v); return [lo, hi > lo ? hi : lo + 1]; };
    const [x0, x1] = span(p.x);
    const line = (ys, cls, dots) => {
      const [y0, y1] = span(ys);
      const pts = ys.map((y, i) => [4 + ((p.x[i] - x0) / (x1 - x0)) * (W - 8), H - 4 - ((y - y0) / (y1 - y0)) * (H - 8)]);
      if (dots) {
        return pts.map(([x, y]) => { const c = document.createElementNS(NS, "circle"); c.setAttribute("cx", x); c.setAttribute("cy", y); c.setAttribute("r", 2.5); c.setAttribute("class", cls); return c; });
      }
      const l = document.createElementNS(NS, "polyline");
      l.setAttribute("points", pts.map(([x, y]) => `${x.toFixed(1)},${y.toFixed(1)}`).join(" "));
      l.setAttribute("class", cls);
      return [l];
    };
    const pulses = p.x_unit === "V";
    const shapes = [...line(p.y, "y", pulses), ...(p.y2.length ? line(p.y2, "y2", false) : [])];
    svg.replaceChildren(...shapes);
    const range = (v, d, unit) => { const [lo, hi] = span(v); return `${f.fixed(lo, d)} to ${f.fixed(hi, d)} ${unit}`; };
    const caption = pulses
      ? `${p.experiment}: step ${range(p.y, 0, "nm")} at ${range(p.x, 0, "V")}`
      : `${p.experiment}, ${f.fixed(x1 - x0, 2)} s: reading ${range(p.y, 3, "µm")}` +
        (p.y2.length ? `; coil current (dashed) ${range(p.y2, 3, "A")}` : "");
    setText(this.q("commission-plot-caption"), caption);
  }

  path(rest) { return `/axes/${encodeURIComponent(this.name)}${rest}`; }

  moveFromForm() {
    const text = this.q("target-input").value.trim();
    const NUMBER = /^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$/;
    if (!NUMBER.test(text)) { say(`target: "${text}" is not a number of micrometres`); return; }
    const value = Number(text);
    command("POST", this.path("/move"), this.q("relative-toggle").checked ? { by_um: value } : { target_um: value }, this.name);
  }

  stepUm() { return Number(this.q("jog-step").value); }
  shiftStep(by) {
    const i = STEPS_UM.indexOf(this.stepUm()) + by;
    if (i >= 0 && i < STEPS_UM.length) this.q("jog-step").value = String(STEPS_UM[i]);
  }

  // Jog: click for one step, hold for continuous.
  jogPress(sign) {
    if (this.hold) return;
    this.hold = { sign, socket: null, renew: null };
    this.hold.timer = setTimeout(() => this.startContinuous(sign), HOLD_MS);
  }
  startContinuous(sign) {
    const hold = this.hold;
    if (!hold) return;
    const v = Math.min(this.stepUm() * 10, this.info.config.jog_speed_um_s.max) * sign;
    const params = { client: clientId, axis: this.name };
    if (leaseToken) params.lease = leaseToken;
    const ws = new WebSocket(socketUrl("/ws/jog", params));
    hold.socket = ws;
    const send = () => { if (ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify({ velocity_um_s: v })); };
    ws.onopen = () => { send(); if (this.hold === hold) hold.renew = setInterval(send, RENEW_MS); };
    ws.onmessage = (m) => {
      const d = JSON.parse(m.data);
      if (d.lease_token) keepLease(d.lease_token);
      if (d.error) say(d.error, axisNames.length > 1 ? `${this.name}: ` : "");
      if (d.ended && this.hold && this.hold.socket === ws) this.abortJog();  // a stop from anyone ended it
    };
  }
  abortJog() {
    // Stop and e-stop end a hold-to-jog for good: no tweak, no renewal that would restart it.
    // Resolves once the jog socket has closed, so a renewal still in flight cannot arrive
    // after the stop (at most 300 ms).
    if (!this.hold) return Promise.resolve();
    const h = this.hold; this.hold = null;
    clearTimeout(h.timer);
    clearInterval(h.renew);
    if (!h.socket || h.socket.readyState === WebSocket.CLOSED) return Promise.resolve();
    return new Promise((done) => {
      h.socket.addEventListener("close", () => done());
      setTimeout(done, 300);
      h.socket.close();
    });
  }
  jogRelease() {
    if (!this.hold) return;
    const h = this.hold; this.hold = null;
    clearTimeout(h.timer);
    if (h.socket) {            // continuous: closing the socket stops the jog on the server
      clearInterval(h.renew);
      h.socket.close();
      command("POST", this.path("/jog/stop"), undefined, this.name);
    } else {
      command("POST", this.path("/jog"), { step_um: h.sign * this.stepUm() }, this.name);
    }
  }

  push(s) {
    const h = this.hist;
    h.pztMax = Math.max(h.pztMax, s.pzt_voltage_v);
    if (++h.block < DECIMATE) return;
    h.block = 0;
    const i = h.head;
    h.t[i] = s.t_s; h.pos[i] = s.position_um ?? NaN; h.tgt[i] = s.target_um ?? NaN;
    h.err[i] = s.position_um == null || s.target_um == null || !TRACKING.has(s.mode) ? NaN : (s.target_um - s.position_um) * 1000;
    h.vcm[i] = s.vcm_voltage_v; h.pzt[i] = h.pztMax; h.pztMax = 0;
    h.ueq[i] = s.u_eq_v ?? 0; h.du[i] = s.delta_u_v ?? 0;
    h.head = (i + 1) % POINTS; h.n = Math.min(h.n + 1, POINTS);
  }

  /** The card's readouts from the latest sample (fast) and the last GET /axes state. */
  render() {
    const s = this.latest, st = this.info.state;
    const mode = s ? s.mode : st.mode;
    const badge = this.q("mode-readout");
    if (badge.textContent !== mode) {
      badge.textContent = mode; badge.dataset.mode = mode; this.card.dataset.mode = mode;
    }
    if (s) {
      setText(this.q("position-readout"), f.um(s.position_um));
      const tracking = TRACKING.has(mode) && s.target_um != null;
      setText(this.q("target-readout"), tracking ? f.um(s.target_um) : f.DASH);
      setText(this.q("error-readout"), tracking && s.position_um != null ? f.nm((s.target_um - s.position_um) * 1000) : f.DASH);
      setText(this.q("vcm-readout"), f.volts(s.vcm_voltage_v, 3));
      setText(this.q("pzt-readout"), f.volts(s.pzt_voltage_v, 1));
    }
    setText(this.q("pulses-readout"), String(st.pulses));
    const fault = this.q("fault-readout");
    setText(fault, st.fault || (mode === "estop" ? "e-stop" : "none"));
    const faulted = st.fault || mode === "estop" ? "1" : "0";
    if (fault.dataset.fault !== faulted) fault.dataset.fault = faulted;
    const light = this.q("in-position"), on = st.in_position ? "1" : "0";
    if (light.dataset.on !== on) { light.dataset.on = on; light.className = on === "1" ? "light on" : "light"; }
  }
}

function select(name) {
  if (selected === name) return;
  selected = name;
  for (const a of axes.values()) a.card.dataset.selected = a.name === name ? "1" : "0";
}

function buildAxes(list) {
  axisNames = list.map((a) => a.name);
  const holder = $("axes");
  holder.replaceChildren();
  holder.dataset.count = String(list.length);
  document.body.dataset.axes = String(list.length);
  for (const info of list) {
    const a = new Axis(info);
    axes.set(a.name, a);
    holder.appendChild(a.card);
  }
  select(axisNames[0]);
  plotted = axisNames[0];
  const choice = $("plot-axis");
  for (const n of axisNames) {
    const o = document.createElement("option"); o.value = n; o.textContent = n; choice.appendChild(o);
  }
  $("plot-axis-label").hidden = list.length < 2;
  choice.onchange = () => { plotted = choice.value; };
  const settingsAxis = $("settings-axis");
  for (const n of axisNames) {
    const o = document.createElement("option"); o.value = n; o.textContent = n; settingsAxis.appendChild(o);
  }
  settingsAxis.closest("label").hidden = list.length < 2;
  settingsAxis.onchange = () => fillSettings(true);
  fillSettings(true);
}

// --- safety: Stop, E-STOP, Reset act on every axis --------------------------------------------
function stopAll() {
  Promise.all([...axes.values()].map((a) => a.abortJog())).then(() => command("POST", "/stop"));
}
function estopAll() {
  // Out at once; the loops ignore any jog command while e-stopped.
  command("POST", "/estop");
  for (const a of axes.values()) a.abortJog();
}
const resetAll = () => command("POST", "/reset");
$("stop").onclick = stopAll;
$("estop").onclick = estopAll;
$("reset").onclick = resetAll;
$("banner-reset").onclick = resetAll;

// --- keyboard ----------------------------------------------------------------------------------
// Escape stops from anywhere (inputs included, before any other handler: capture phase);
// Shift+Escape is the E-STOP. The jog keys only when no input has focus.
const ARROWS = { ArrowRight: 1, ArrowUp: 1, ArrowLeft: -1, ArrowDown: -1 };
function typing(target) {
  return target instanceof HTMLElement && (["INPUT", "SELECT", "TEXTAREA"].includes(target.tagName) || target.isContentEditable);
}
window.addEventListener("keydown", (e) => {
  if (e.key === "Escape") {
    if (e.shiftKey) estopAll(); else stopAll();
    // A dialog open closes too (the browser's own Escape), so nothing stands in the way.
    return;
  }
  if (typing(e.target) || e.ctrlKey || e.metaKey || e.altKey) return;
  if (e.key === "?") { e.preventDefault(); toggleHelp(); return; }
  const axis = axes.get(selected);
  if (!axis) return;
  if (e.key in ARROWS) {
    e.preventDefault();
    if (!e.repeat) axis.jogPress(ARROWS[e.key]);
    return;
  }
  if (e.key === "[") axis.shiftStep(-1);
  else if (e.key === "]") axis.shiftStep(1);
  else if (/^[1-9]$/.test(e.key) && axisNames[Number(e.key) - 1]) select(axisNames[Number(e.key) - 1]);
}, true);
window.addEventListener("keyup", (e) => {
  if (e.key in ARROWS) for (const a of axes.values()) a.jogRelease();
}, true);
const releaseAll = () => { for (const a of axes.values()) a.jogRelease(); };
window.addEventListener("blur", releaseAll);
document.addEventListener("visibilitychange", () => { if (document.hidden) releaseAll(); });
function toggleHelp() {
  const d = $("shortcuts-help");
  if (d.open) d.close(); else d.showModal();
}
$("help-button").onclick = toggleHelp;

// --- theme ---------------------------------------------------------------------------------
function currentTheme() {
  const chosen = document.documentElement.dataset.theme;
  if (chosen) return chosen;
  return matchMedia("(prefers-color-scheme: dark)").matches ? "dark" : "light";
}
function showTheme() {
  const t = currentTheme();
  document.documentElement.dataset.shown = t;
  $("theme-toggle").dataset.theme = t;
  $("theme-toggle").title = t === "dark" ? "switch to light" : "switch to dark";
}
$("theme-toggle").onclick = () => {
  const next = currentTheme() === "dark" ? "light" : "dark";
  document.documentElement.dataset.theme = next;
  localStorage.setItem("piezo-theme", next);
  showTheme();
  rebuildPlots();
};
matchMedia("(prefers-color-scheme: dark)").addEventListener("change", () => { showTheme(); rebuildPlots(); });
showTheme();

// --- the control lease -------------------------------------------------------------------------
let lease = { holder: null, since_wall: null, yours: false };
async function takeOver() {
  if (lease.holder && !lease.yours) {
    $("lease-confirm-text").textContent =
      `Take control from '${lease.holder}' (holding it since ${f.clock(lease.since_wall)})? ` +
      "Its commands will be refused until it takes control back; the take-over is in the audit log.";
    const d = $("lease-confirm");
    d.returnValue = "";
    d.showModal();
    const answer = await new Promise((done) => d.addEventListener("close", () => done(d.returnValue), { once: true }));
    if (answer !== "take") return;
    await command("POST", "/lease/takeover");
  } else {
    await command("POST", "/lease");
  }
  pollLease();
}
$("lease-take").onclick = takeOver;
$("lease-release").onclick = () => command("DELETE", "/lease").then((d) => { if (d) keepLease(null); pollLease(); });

async function pollLease() {
  try {
    const asked = leaseToken;
    lease = await api("GET", "/lease");
    // Taken over, released elsewhere or expired: the token this page kept is void.
    if (asked && asked === leaseToken && !lease.yours) keepLease(null);
    $("lease-holder").textContent = lease.holder ? (lease.yours ? `${lease.holder} (this console)` : lease.holder) : "free";
    $("lease-holder").dataset.yours = lease.yours ? "1" : "0";
    $("lease-since").textContent = lease.holder ? `since ${f.clock(lease.since_wall)} (${f.duration(lease.since_s)})` : "";
    $("lease-take").hidden = lease.yours;
    $("lease-take").textContent = lease.holder ? "Take over" : "Take control";
    $("lease-release").hidden = !lease.yours;
  } catch (_) { /* the connection indicator says it */ }
}

// --- telemetry: one WebSocket for every axis --------------------------------------------------
let lastMessage = 0;
let backoff = 250;
async function connect() {
  const retry = () => { setTimeout(connect, backoff); backoff = Math.min(backoff * 2, 3000); };
  if (!axisNames.length) {
    try {
      if (!LATCHED.size) await loadModes();
      buildAxes(await api("GET", "/axes"));
      if ($("message").dataset.kind === "token") say("");
    } catch (e) {
      if (e.status === 401) {  // a console with a token: say where it goes
        say("this console needs its token: enter it under Settings, Access");
        $("message").dataset.kind = "token";
        if (tab !== "settings") showTab("settings");
      }
      retry(); return;
    }
  }
  const ws = new WebSocket(socketUrl("/ws/telemetry", { ack: "1" }));
  ws.onopen = () => { backoff = 250; };
  ws.onmessage = (m) => {
    const message = JSON.parse(m.data);
    const axis = axes.get(message.axis);
    const samples = message.samples;
    if (!axis || !samples.length) return;
    for (const s of samples) axis.push(s);
    axis.latest = samples[samples.length - 1]; lastMessage = performance.now();
    // Acknowledged once drawn into the history: a page that falls behind (a busy tab) gets
    // the newest samples when it catches up, never a backlog of stale ones.
    ws.send(JSON.stringify({ ack: axis.latest.seq, axis: message.axis }));
  };
  ws.onclose = retry;
  ws.onerror = () => ws.close();
}

let live = false;
function showConnection() {
  live = performance.now() - lastMessage < STALE_MS;
  const c = $("connection");
  const state = live ? "live" : "stale";
  if (c.dataset.state !== state) {
    c.textContent = live ? "live" : "stale - reconnecting";
    c.className = `pill ${state}`;
    c.dataset.state = state;
  }
  showBanner();
}

// The banner: the state an operator must not miss, with its cause and what clears it.
function showBanner() {
  const b = $("fault-banner");
  let kind = null, title = "", cause = "", action = "", reset = false;
  const latched = [...axes.values()].filter((a) => LATCHED.has(a.latest ? a.latest.mode : a.info.state.mode));
  const estop = latched.filter((a) => (a.latest ? a.latest.mode : a.info.state.mode) === "estop");
  if (estop.length) {
    kind = "estop"; title = "E-STOP";
    cause = `${estop.length === axes.size ? "every axis" : estop.map((a) => a.name).join(", ")}: drives at zero, latched.`;
    action = "Reset clears it once the cause is dealt with."; reset = true;
  } else if (latched.length) {
    kind = "fault"; title = "FAULT";
    cause = latched.map((a) => `${axisNames.length > 1 ? `${a.name}: ` : ""}${a.info.state.fault || "fault"}`).join("; ") + ". Drives at zero.";
    action = "Clear the cause, then Reset."; reset = true;
  } else if (!live && axisNames.length && (lastMessage > 0 || performance.now() > 3000)) {
    kind = "stale"; title = "No telemetry";
    cause = "the connection to the console is lost or stalled: the readouts are stale.";
    action = "Reconnecting...";
  }
  if (!kind) { if (!b.hidden) { b.hidden = true; delete b.dataset.kind; } return; }
  b.hidden = false;
  b.dataset.kind = kind;
  if ($("banner-title").textContent !== title) $("banner-title").textContent = title;
  if ($("banner-cause").textContent !== cause) $("banner-cause").textContent = cause;
  if ($("banner-action").textContent !== action) $("banner-action").textContent = action;
  $("banner-reset").hidden = !reset;
}
setInterval(showConnection, 250);

// GET /axes: each axis's state (pulses, fault, in position) and config, 5 times a second.
// Bumped as an Apply is sent and when it is answered: a GET /axes sent before the answer
// carries the config from before it, and taking that made the next Apply send again what the
// last had applied (seen in CI: "applied to x: tolerance_nm, move_timeout_s").
let settingsGen = 0;
async function pollAxes() {
  const gen = settingsGen;
  try {
    for (const info of await api("GET", "/axes")) {
      const a = axes.get(info.name);
      if (!a) continue;
      if (gen !== settingsGen) info.config = a.info.config;
      a.info = info;
    }
    if (tab === "settings") fillSettings(false);
  } catch (_) { /* the connection indicator says it */ }
}
setInterval(pollAxes, 200);
setInterval(pollLease, 500);

async function pollStorage() {  // the recorded telemetry the data directory holds
  try {
    const h = await api("GET", "/health");
    if (h.telemetry_mb !== undefined && h.telemetry_mb !== null) $("storage").textContent = f.size(h.telemetry_mb * 1e6);
  } catch (_) { /* the connection indicator says it */ }
}
setInterval(pollStorage, 5000);

// --- live plots ------------------------------------------------------------------------------
let zoomed = false;
const errRange = (u, min, max) => (zoomed ? [-100, 100] : uPlot.rangeNum(min, max, 0.1, true));
const LIVE = { xRange: [-WINDOW_S, 0], sync: "live", showX: false };
const LAST = { ...LIVE, showX: true, xLabel: "t (s), 0 = now" };
let plots = null;
function buildPlots() {
  const el = (id) => { const e = $(id); e.replaceChildren(); return e; };
  plots = {
    position: makePlot(el("plot-position"), [{ label: "position µm", stroke: "#1c7ed6", width: 1.5 }, { label: "target µm", stroke: "#868e96", dash: [5, 5] }], "µm", LIVE),
    error: makePlot(el("plot-error"), [{ label: "error nm", stroke: "#e8590c", width: 1.5 }], "nm", { ...LIVE, range: errRange }),
    drives: makePlot(el("plot-drives"), [{ label: "VCM V", stroke: "#2b8a3e" }, { label: "PZT V (peak)", stroke: "#c92a2a" }], "V", LIVE),
    ivsc: makePlot(el("plot-ivsc"), [{ label: "U_eq V", stroke: "#5f3dc4" }, { label: "ΔU V", stroke: "#f08c00" }], "V", LAST),
  };
  window.__console.plots = plots;
}
// Height of each live plot: the four share the window's height (the last one also carries the
// time axis), each at least MIN_HEIGHT and at most 240 px.
const liveHeight = (p) => Math.floor(Math.min(240, Math.max(150, (window.innerHeight - 330) / 4))) +
  (p === plots.ivsc ? 55 : 0);
let fitLive = () => {};
function rebuildPlots() {
  buildPlots();
  fitLive = fitToPanel(document.querySelector(".plots"), () => Object.values(plots), liveHeight);
  fitLive();
  if (runView.plots) openRun(runView.run);
}
window.addEventListener("resize", () => fitLive());

function ordered(h, a, t0) {
  const n = h.n, out = new Array(n);
  const start = (h.head - n + POINTS) % POINTS;
  for (let k = 0; k < n; k++) out[k] = a[(start + k) % POINTS] - t0;
  return out;
}
// Redraws per second and the time they take, for `piezo-console bench console`.
const frameStats = { frames: 0, drawMs: 0 };
window.consoleStats = frameStats;
window.__console = { axes };
function frame() {
  for (const a of axes.values()) a.render();
  const a = axes.get(plotted);
  if (!a || !a.hist.n) return;
  const h = a.hist;
  const t0 = performance.now();
  zoomed = a.latest && (a.latest.mode === "precision" || a.latest.mode === "holding");
  const newest = h.t[(h.head - 1 + POINTS) % POINTS];
  const t = ordered(h, h.t, newest);
  plots.position.setData([t, ordered(h, h.pos, 0), ordered(h, h.tgt, 0)]);
  plots.error.setData([t, ordered(h, h.err, 0)]);
  plots.drives.setData([t, ordered(h, h.vcm, 0), ordered(h, h.pzt, 0)]);
  plots.ivsc.setData([t, ordered(h, h.ueq, 0), ordered(h, h.du, 0)]);
  frameStats.frames += 1;
  frameStats.drawMs += performance.now() - t0;
}

// --- tabs: moves, runs, settings, diagnostics ---------------------------------------------
let tab = "moves";
for (const b of document.querySelectorAll("[role=tab]")) {
  b.onclick = () => showTab(b.dataset.tab);
}
function showTab(name) {
  tab = name;
  for (const b of document.querySelectorAll("[role=tab]")) b.setAttribute("aria-selected", String(b.dataset.tab === name));
  for (const p of document.querySelectorAll("[data-panel]")) p.hidden = p.dataset.panel !== name;
  refreshTab();
}
function refreshTab() {
  if (tab === "moves") refreshMoves();
  else if (tab === "runs") refreshRuns();
  else if (tab === "diagnostics") refreshDiagnostics();
}
setInterval(refreshTab, 1000);

function cell(row, text, cls) {
  const td = document.createElement("td");
  td.textContent = text;
  if (cls) td.className = cls;
  row.appendChild(td);
  return td;
}
const shown = {};  // each table's data as last drawn: its rows are built only when it changes
function fillTable(id, data, row, emptyKey) {
  const key = JSON.stringify(data);
  if (shown[id] === key) return;
  shown[id] = key;
  $(id).querySelector("tbody").replaceChildren(...data.map(row));
  const empty = document.querySelector(`[data-empty="${emptyKey}"]`);
  if (empty) empty.hidden = data.length > 0;
}

async function refreshMoves() {
  let moves;
  try { moves = await api("GET", "/moves?newest_first=true&limit=15"); } catch (_) { return; }
  fillTable("moves-table", moves, (m) => {
    const tr = document.createElement("tr");
    tr.dataset.outcome = m.status;
    tr.dataset.moveId = m.move_id;
    const x = m.metrics || {};
    cell(tr, f.clock(m.received_wall));
    cell(tr, m.axis);
    cell(tr, f.um(m.target_um), "num");
    cell(tr, m.status, `outcome ${m.status}`).title = m.reason || "";
    cell(tr, f.seconds(m.settle_s), "num");
    cell(tr, f.nm(m.final_error_nm), "num");
    cell(tr, x.overshoot_um == null ? f.DASH : f.nm(x.overshoot_um * 1000), "num");
    cell(tr, x.pulses == null ? f.DASH : String(x.pulses), "num");
    cell(tr, m.client || f.DASH);
    return tr;
  }, "moves");
}

// Runs: the last ones recorded; one opened as plots of its telemetry, and downloadable.
const runView = { run: null, plots: null };
async function refreshRuns() {
  let runs;
  try { runs = await api("GET", "/runs?newest_first=true&limit=20"); } catch (_) { return; }
  fillTable("runs-table", runs, (r) => {
    const tr = document.createElement("tr");
    tr.dataset.runId = r.run_id;
    tr.dataset.status = r.status;
    cell(tr, f.stamp(r.started_wall));
    cell(tr, r.axis);
    cell(tr, r.status);
    cell(tr, r.ended_wall != null ? f.seconds(r.ended_wall - r.started_wall) : f.DASH, "num");
    cell(tr, String(r.samples), "num");
    cell(tr, r.dropped_wall ? "dropped" : f.size(r.bytes), "num");
    const td = cell(tr, "");
    if (!r.dropped_wall && r.samples > 0) {
      const open = document.createElement("button");
      open.textContent = "Open"; open.dataset.testid = "run-open";
      open.onclick = () => openRun(r);
      td.appendChild(open);
    }
    return tr;
  }, "runs");
}

async function openRun(run) {
  runView.run = run;
  const url = `${API}/runs/${encodeURIComponent(run.run_id)}/telemetry`;
  $("run-csv").href = `${url}.csv`;
  $("run-parquet").href = `${url}.parquet`;
  $("run-title").textContent = `run ${run.run_id} (${run.axis}, ${run.samples} samples)`;
  $("run-view").hidden = false;
  $("run-view").dataset.state = "loading";
  const r = await fetch(`${url}.csv`, { headers: headers() });
  if (!r.ok) { say(`run ${run.run_id}: ${r.status} ${r.statusText}`); return; }
  const lines = (await r.text()).trim().split("\n");
  const names = lines[0].split(",");
  const col = Object.fromEntries(names.map((n, i) => [n, i]));
  const every = Math.max(1, Math.floor((lines.length - 1) / 4000));  // at most ~4000 points a trace
  const data = { t: [], pos: [], tgt: [], err: [], vcm: [], pzt: [] };
  let t0 = null;
  for (let k = 1; k < lines.length; k += every) {
    const v = lines[k].split(",");
    const t = Number(v[col.t_s]); if (t0 === null) t0 = t;
    const pos = v[col.position_um] === "" ? NaN : Number(v[col.position_um]);
    const tgt = v[col.target_um] === "" ? NaN : Number(v[col.target_um]);
    data.t.push(t - t0); data.pos.push(pos); data.tgt.push(tgt);
    data.err.push(TRACKING.has(v[col.mode]) ? (tgt - pos) * 1000 : NaN);
    data.vcm.push(Number(v[col.vcm_voltage_v])); data.pzt.push(Number(v[col.pzt_voltage_v]));
  }
  for (const p of Object.values(runView.plots || {})) p.destroy();
  const el = (id) => { const e = $(id); e.replaceChildren(); return e; };
  const opts = { sync: "run", showX: false };
  const last = { sync: "run", xLabel: "t from the run's start (s)" };
  runView.plots = {
    position: makePlot(el("run-plot-position"), [{ label: "position µm", stroke: "#1c7ed6" }, { label: "target µm", stroke: "#868e96", dash: [5, 5] }], "µm", opts),
    error: makePlot(el("run-plot-error"), [{ label: "error nm", stroke: "#e8590c" }], "nm", opts),
    drives: makePlot(el("run-plot-drives"), [{ label: "VCM V", stroke: "#2b8a3e" }, { label: "PZT V", stroke: "#c92a2a" }], "V", last),
  };
  runView.plots.position.setData([data.t, data.pos, data.tgt]);
  runView.plots.error.setData([data.t, data.err]);
  runView.plots.drives.setData([data.t, data.vcm, data.pzt]);
  fitToPanel($("run-view"), () => Object.values(runView.plots || {}),
    (p) => (p === runView.plots.drives ? 200 : 150))();
  $("run-view").dataset.state = "open";
  $("run-view").dataset.runId = run.run_id;
}
$("run-close").onclick = () => {
  for (const p of Object.values(runView.plots || {})) p.destroy();
  runView.plots = null; runView.run = null;
  $("run-view").hidden = true;
};

async function refreshDiagnostics() {
  try {
    const rows = await Promise.all(axisNames.map((n) => api("GET", `/axes/${encodeURIComponent(n)}/diagnostics`)));
    fillTable("diagnostics-table", rows, (d) => {
      const tr = document.createElement("tr");
      tr.dataset.axis = d.axis;
      cell(tr, d.axis);
      cell(tr, `${f.fixed(d.lag_median_ms, 3)} / ${f.fixed(d.lag_p99_ms, 3)} / ${f.fixed(d.lag_max_ms, 2)}`, "num");
      cell(tr, String(d.overruns), "num");
      cell(tr, String(d.late_exchanges), "num");
      cell(tr, d.loop_alive ? `running (pid ${d.loop_pid}, ${d.loop_restarts} restarts)` : "not running");
      cell(tr, String(d.recorder_lost_samples), "num");
      return tr;
    }, "diagnostics");
    const c = await api("GET", "/telemetry/clients");
    $("telemetry-clients").textContent = `${c.clients.length} (${c.messages_published} messages published)`;
    const audit = await api("GET", "/audit?newest_first=true&limit=15");
    fillTable("audit-table", audit, (e) => {
      const tr = document.createElement("tr");
      cell(tr, f.clock(e.time));
      cell(tr, e.client);
      cell(tr, e.command + (e.axis ? ` (${e.axis})` : ""));
      cell(tr, e.result);
      return tr;
    }, "audit");
  } catch (_) { /* the connection indicator says it */ }
}

// --- settings: per axis, checked here and by the server -------------------------------------
// The ranges come with the axis's config (config.limits, the server's one table); the soft
// limits lie within the sensor's range.
const FIELDS = ["soft_min_um", "soft_max_um", "tolerance_nm", "move_timeout_s", "following_error_um"];
const UNITS = { um: "µm" };
function fieldRule(c, name) {
  const limit = (c.limits || {})[name];
  if (limit) return { min: limit.min, max: limit.max, unit: UNITS[limit.unit] || limit.unit };
  return { min: c.sensor_min_um, max: c.sensor_max_um, unit: "µm" };
}
const form = $("settings-form");
const field = (name) => form.elements.namedItem(name);
const fieldError = (name, text) => {
  const e = form.querySelector(`[data-testid="setting-${name}-error"]`);
  e.textContent = text || "";
  field(name).setAttribute("aria-invalid", text ? "true" : "false");
};
function settingsAxis() { return axes.get($("settings-axis").value || axisNames[0]); }
// Edited and not yet applied: the fields are the operator's until Apply or Revert; otherwise
// they follow the console (another client may change the config).
let edited = false;
form.addEventListener("input", () => { edited = true; });
function fillSettings(force) {
  const a = settingsAxis();
  if (!a) return;
  if (!force && edited) return;
  edited = false;
  const c = a.info.config;
  for (const name of FIELDS) field(name).value = String(Number(c[name].toPrecision(10)));
  field("controller").value = c.controller;
  for (const name of [...FIELDS, "controller"]) fieldError(name, "");
  $("settings-range").textContent = `the sensor reads ${f.fixed(c.sensor_min_um, 1)} to ${f.fixed(c.sensor_max_um, 1)} µm; the soft limits must lie within it`;
}
function checkSettings(c) {
  const out = {}, errors = {};
  for (const name of FIELDS) {
    const rule = fieldRule(c, name);
    const text = field(name).value.trim();
    const v = Number(text);
    const lo = rule.min, hi = rule.max;
    if (text === "" || !Number.isFinite(v)) errors[name] = `${name}: a number of ${rule.unit}`;
    else if (v < lo || v > hi) errors[name] = `${name}: ${lo} to ${hi} ${rule.unit}`;
    else if (v !== c[name]) out[name] = v;
  }
  const lo = Number(field("soft_min_um").value), hi = Number(field("soft_max_um").value);
  if (!errors.soft_min_um && !errors.soft_max_um && lo >= hi) errors.soft_max_um = "soft_max_um: above soft_min_um";
  if (field("controller").value !== c.controller) out.controller = field("controller").value;
  return { out, errors };
}
form.addEventListener("submit", async (ev) => {
  ev.preventDefault();
  const a = settingsAxis();
  for (const name of [...FIELDS, "controller"]) fieldError(name, "");
  const { out, errors } = checkSettings(a.info.config);
  $("settings-status").textContent = "";
  if (Object.keys(errors).length) {
    for (const [name, text] of Object.entries(errors)) fieldError(name, text);
    $("settings-status").textContent = "not applied: see the fields marked";
    return;
  }
  if (!Object.keys(out).length) { $("settings-status").textContent = "nothing changed"; return; }
  try {
    settingsGen += 1;
    a.info.config = await api("PATCH", a.path("/config"), out);
    settingsGen += 1;
    fillSettings(true);
    $("settings-status").textContent = `applied to ${a.name}: ${Object.keys(out).join(", ")}`;
  } catch (e) {
    // The server's refusal beside the field it names (a 422's loc, or the field in its words).
    const named = Array.isArray(e.detail)
      ? e.detail.map((d) => [d.loc && d.loc[d.loc.length - 1], micro(d.msg)])
      : [[Object.keys(out).find((n) => e.message.includes(n)) || Object.keys(out)[0], e.message]];
    for (const [name, text] of named) if (name && field(name)) fieldError(name, text);
    $("settings-status").textContent = "refused by the console: nothing changed";
    if (LEASE_REFUSAL.test(e.message)) say(e.message);
  }
});
$("settings-revert").onclick = () => fillSettings(true);

// --- start -------------------------------------------------------------------------------------
buildPlots();
fitLive = fitToPanel(document.querySelector(".plots"), () => Object.values(plots), liveHeight);
connect().then(() => { fitLive(); });
pollLease();
pollStorage();
refreshTab();
setInterval(frame, FRAME_MS);
// The 3D scene, through this server's own port (/viser/), when the server runs one. viser lays
// itself out for a phone below 576 px, with its panel as a sheet over the scene: the frame is
// laid out at least SCENE_WIDTH wide and scaled down to the panel.
const SCENE_WIDTH = 640;
function fitScene() {
  const box = $("scene-frame"), frame = $("scene");
  const w = box.clientWidth;
  if (!w) return;
  const height = Math.round(Math.min(440, Math.max(220, w * 0.75)));
  const inner = Math.max(SCENE_WIDTH, w), scale = w / inner;
  // CSS zoom, not a transform: the frame's page is laid out at the inner width and drawn at the
  // panel's size (its canvas has the panel's pixels, not more, to render and scale).
  frame.style.width = `${inner}px`;
  frame.style.height = `${Math.round(height / scale)}px`;
  frame.style.zoom = String(scale);
  box.style.height = `${height}px`;
}
new ResizeObserver(fitScene).observe($("scene-frame"));
api("GET", "/scene").then((s) => {
  if (s.viser_port) {
    $("scene").src = "/viser/"; $("scene-panel").hidden = false; document.body.dataset.scene = "1";
    fitScene();
  }
}).catch(() => {});
