// The engine link, one per page load (it survives navigation between pages): the live WebSocket
// (/api/live) with the dashboard heartbeat (WDG-4), a poll of GET /api/engine for block, repetition,
// timing, alarms and the 3D view's address, a ring buffer of the newest samples for the live plots, the
// engine-to-page clock offset (for the sample-to-screen latency) and the E-STOP.
import { call } from './api.js';

export const HEARTBEAT_MS = 250; // well inside the engine's bound (REHAB_HEARTBEAT_TIMEOUT_S, default 2 s)
const RING = 4096; // samples kept (about a minute of the stream's 50-70 samples/s)
// The plotted channels: live channels of the engine (backend/engine/layout.py LIVE_CHANNELS; a test checks).
const CHANNELS = ['t_s', 'theta_d_deg', 'theta_deg', 'p1_bar', 'p2_bar', 'p1_cmd_bar', 'p2_cmd_bar',
  'u_cmac1_bar', 'u_cmac2_bar', 'u_pid1_bar', 'u_pid2_bar', 'lateness_us', 'plan_t_s'];

class EngineLink {
  constructor() {
    this.ws = null;
    this.wsUp = false;
    this.engine = null; // last GET /api/engine
    this.engineAt = 0;
    this.latest = null; // newest live sample
    this.state = 'unknown';
    this.ring = Object.fromEntries(CHANNELS.map((c) => [c, new Float64Array(RING)]));
    this.arrival = new Float64Array(RING); // performance.now() when each sample arrived
    this.n = 0; // samples received (ring write index)
    this.listeners = new Set();
    this.offsetMs = null; // performance.now() - engine t_s * 1000
    this.bestRtt = Infinity;
    this.msgTimes = [];
    this.heartbeats = 0;
    this.started = false;
    this.backoff = 250;
  }

  start() {
    if (this.started) return;
    this.started = true;
    this.connect();
    try {
      this.worker = new Worker('js/tick-worker.js');
      this.worker.onmessage = () => this.beat();
      this.worker.postMessage({ periodMs: HEARTBEAT_MS });
    } catch {
      this.beatTimer = setInterval(() => this.beat(), HEARTBEAT_MS);
    }
    this.poll();
    let tick = 0; // every 0.5 s while the arm may move (block, repetition), every 2 s otherwise
    this.pollTimer = setInterval(() => { tick += 1; if (MOVING.has(this.state) || tick % 4 === 0) this.poll(); }, 500);
  }

  // Logged out: no supervising dashboard any more, so no heartbeat (a running session then stops, WDG-4).
  stop() {
    if (!this.started) return;
    this.started = false;
    clearInterval(this.pollTimer);
    if (this.worker) { this.worker.terminate(); this.worker = null; }
    clearInterval(this.beatTimer);
    const ws = this.ws;
    this.ws = null;
    this.wsUp = false;
    if (ws) { ws.onclose = null; ws.close(); }
    this.emit('link');
  }

  connect() {
    if (!this.started) return;
    const proto = location.protocol === 'https:' ? 'wss' : 'ws';
    const ws = new WebSocket(`${proto}://${location.host}/api/live`);
    this.ws = ws;
    ws.onopen = () => { this.wsUp = true; this.backoff = 250; this.beat(); this.emit('link'); };
    ws.onmessage = (ev) => this.onMessage(ev.data);
    ws.onclose = () => {
      this.wsUp = false;
      this.emit('link');
      setTimeout(() => this.connect(), this.backoff);
      this.backoff = Math.min(this.backoff * 2, 4000);
    };
    ws.onerror = () => {}; // onclose follows and reconnects
  }

  beat() {
    if (this.ws && this.wsUp) {
      try { this.ws.send('{"type":"heartbeat"}'); this.heartbeats += 1; } catch { /* reconnecting */ }
    }
  }

  onMessage(text) {
    const now = performance.now();
    let msg;
    try { msg = JSON.parse(text); } catch { return; }
    if (!msg || msg.type !== 'samples' || !Array.isArray(msg.samples)) return;
    this.msgTimes.push(now);
    while (this.msgTimes.length && this.msgTimes[0] < now - 2000) this.msgTimes.shift();
    for (const s of msg.samples) {
      const i = this.n % RING;
      for (const c of CHANNELS) this.ring[c][i] = s[c] === null || s[c] === undefined ? NaN : s[c];
      this.arrival[i] = now;
      this.n += 1;
      this.latest = s;
    }
    const st = this.latest && this.latest.state;
    if (st && st !== this.state) {
      const prev = this.state;
      this.state = st;
      this.emit('state', { prev, state: st });
      this.poll();
    }
    this.emit('samples');
  }

  // The newest `count` samples of `channels` in time order, copied into `out` arrays (reused between frames).
  window(count, channels, out) {
    const n = Math.min(count, this.n, RING);
    const start = this.n - n;
    for (const c of channels) {
      let a = out[c];
      if (!a || a.length !== n) { a = new Array(n); out[c] = a; }
      const src = this.ring[c];
      for (let k = 0; k < n; k++) a[k] = src[(start + k) % RING];
    }
    return n;
  }

  sampleRate() { // live messages per second over the last 2 s
    const t = this.msgTimes;
    return t.length > 1 ? ((t.length - 1) * 1000) / (t[t.length - 1] - t[0]) : 0;
  }

  async poll() {
    const t0 = performance.now();
    try {
      const e = await call('GET /api/engine');
      const t1 = performance.now();
      const rtt = t1 - t0;
      // engine time at the answer ~ the request's midpoint; keep the estimate from the fastest round trip
      if (typeof e.t_s === 'number' && (rtt <= this.bestRtt * 1.5 || this.offsetMs === null)) {
        const off = (t0 + t1) / 2 - e.t_s * 1000;
        if (rtt < this.bestRtt || this.offsetMs === null) { this.offsetMs = off; this.bestRtt = Math.max(rtt, 0.1); }
      }
      this.engine = e;
      this.engineAt = t1;
      if (!this.latest || !this.wsUp) {
        if (e.state && e.state !== this.state) {
          const prev = this.state; this.state = e.state; this.emit('state', { prev, state: e.state });
        }
      }
      this.emit('engine');
    } catch (err) {
      this.engine = null;
      this.emit('engine');
    }
  }

  // Engine-sample time -> page time [ms] (null until the offset is known).
  pageTime(t_s) { return this.offsetMs === null ? null : t_s * 1000 + this.offsetMs; }

  async estop(source = 'dashboard') {
    // three paths: the WebSocket (already open, no request set-up), the stop port (served outside the
    // API's event loop, so it does not queue behind other requests) and the REST endpoint (acknowledged)
    if (this.ws && this.wsUp) { try { this.ws.send(JSON.stringify({ type: 'estop', source })); } catch { /* REST below */ } }
    this.toStopPort('/api/engine/estop', { source });
    try {
      await call('POST /api/engine/estop', { body: { source } });
    } finally {
      this.poll();
    }
  }

  // A stop's fast path: the stop port, which serves stops outside the API's event loop. Fire and forget
  // (its answer is opaque to this page): the caller still sends the acknowledged REST stop. True if sent.
  stopFast(reason = 'clinician') { return this.toStopPort('/api/engine/stop', { reason }); }

  toStopPort(path, body) {
    const sp = this.engine && this.engine.stop_port;
    if (!(sp && sp.port && location.protocol === 'http:')) return false;
    fetch(`http://${location.hostname}:${sp.port}${path}`, {
      method: 'POST', mode: 'no-cors', keepalive: true, body: JSON.stringify(body),
    }).catch(() => { /* the other paths still stop */ });
    return true;
  }

  on(fn) { this.listeners.add(fn); return () => this.listeners.delete(fn); }
  emit(kind, data) { for (const fn of [...this.listeners]) { try { fn(kind, data); } catch (e) { console.error(e); } } }
}

export const link = new EngineLink();

// The address of the 3D view (viser) from what GET /api/engine reports. On loopback the frame is given the
// *other* loopback name (127.0.0.1 <-> localhost): another site than the dashboard's, so Chromium's site
// isolation renders it in its own process, and its WebGL (on the CPU where there is no GPU) cannot hold up
// this page's main thread: the live plot and the engine heartbeat (WDG-4).
const LOOPBACK = new Set(['127.0.0.1', 'localhost']);
export function viewerUrl(v) {
  if (!v || !v.port) return null;
  const page = location.hostname;
  let host = v.host && !['0.0.0.0', '::'].includes(v.host) ? v.host : page;
  if (LOOPBACK.has(host) && LOOPBACK.has(page)) host = page === 'localhost' ? '127.0.0.1' : 'localhost';
  return `http://${host}:${v.port}/`;
}
export const MOVING = new Set(['running', 'paused', 'stopping']);
