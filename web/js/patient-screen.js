// The patient's screen (/patient#<token>): the arm as a ball on its arc, the target zone to keep it in, the
// repetition's goal (a star when reached), how closely the arm follows, the E-STOP, and one button: a
// pause request. The token (after #, never sent in a page request) is the page's only credential; it
// works while the session runs. The page reads GET /api/patient-view/<token> and its live stream, and
// shows "session ended" once the API answers 410. No navigation, no clinician data, no other control.
import { setLang, t, LANGS, num } from './i18n.js';

const token = decodeURIComponent(location.hash.replace(/^#/, ''));
const base = `/api/patient-view/${encodeURIComponent(token)}`;
const $ = (id) => document.getElementById(id);
const el = {
  main: $('ps'), hello: $('ps-hello'), state: $('ps-state'), goal: $('ps-goal'), hint: $('ps-hint'),
  track: $('ps-track'), zone: $('ps-zone'), flag: $('ps-flag'), forearm: $('ps-forearm'), ball: $('ps-ball'),
  rep: $('ps-rep'), stars: $('ps-stars'), acc: $('ps-acc'), meter: $('ps-acc-meter'),
  pause: $('ps-pause'), note: $('ps-pause-note'), estop: $('ps-estop'), ended: $('ps-ended'),
  endedTitle: $('ps-ended-title'), endedText: $('ps-ended-text'),
};
// the gauge: the elbow's range on a half circle, extended on the right, flexed over the top to the left
const CX = 200; const CY = 210; const R = 160;
let view = null; // the last PatientView
let sample = null; // the newest live sample
let sampleAt = 0; // when it arrived (performance.now())
let over = false; // the link no longer works (ended, replaced or not valid)
let ws = null;
let backoff = 500;

function chooseLang() {
  const asked = new URLSearchParams(location.search).get('lang');
  if (asked && LANGS[asked]) return asked; // the clinic's language, set by the link
  for (const l of navigator.languages || [navigator.language || 'en']) {
    const b = String(l).toLowerCase().split('-')[0];
    if (LANGS[b]) return b;
  }
  return 'en';
}

const range = () => {
  const lo = view ? view.range_min_deg : 0; const hi = view ? view.range_max_deg : 90;
  return [lo - 5, Math.max(hi + 5, lo + 10)];
};
const phi = (deg) => { // elbow angle -> polar angle on the gauge [rad], clamped to the half circle
  const [lo, hi] = range();
  return Math.PI * Math.min(1, Math.max(0, (deg - lo) / (hi - lo)));
};
const at = (deg, r = R) => [CX + r * Math.cos(phi(deg)), CY - r * Math.sin(phi(deg))];
const arc = (a, b) => {
  const [x1, y1] = at(Math.min(a, b)); const [x2, y2] = at(Math.max(a, b));
  return `M${x1.toFixed(1)} ${y1.toFixed(1)} A${R} ${R} 0 0 0 ${x2.toFixed(1)} ${y2.toFixed(1)}`;
};
const zoneHalf = () => { const [lo, hi] = range(); return Math.max(3, 0.06 * (hi - lo)); };

function drawGauge() {
  const [lo, hi] = range();
  el.track.setAttribute('d', arc(lo, hi));
  // the stream's newest sample; the view's (the engine's last sample, every 0.5 s) when samples stall
  const fresh = sample && performance.now() - sampleAt < 1000;
  const angle = fresh ? sample.theta_deg : view && view.angle_deg;
  const target = fresh ? sample.theta_d_deg : view && view.target_deg;
  const known = (x) => typeof x === 'number' && Number.isFinite(x);
  if (known(target)) {
    el.zone.setAttribute('d', arc(target - zoneHalf(), target + zoneHalf()));
    el.zone.dataset.deg = target.toFixed(1);
  }
  el.zone.toggleAttribute('hidden', !known(target));
  if (known(angle)) {
    const [x, y] = at(angle);
    el.ball.setAttribute('cx', x.toFixed(1)); el.ball.setAttribute('cy', y.toFixed(1));
    const [fx, fy] = at(angle, R - 26);
    el.forearm.setAttribute('x2', fx.toFixed(1)); el.forearm.setAttribute('y2', fy.toFixed(1));
    el.ball.dataset.deg = angle.toFixed(1);
  }
  const inZone = known(angle) && known(target) && Math.abs(angle - target) <= zoneHalf();
  el.main.dataset.inzone = inZone ? 'yes' : 'no';
  const goal = view && view.goal_deg;
  el.flag.toggleAttribute('hidden', !known(goal));
  if (known(goal)) {
    const [gx, gy] = at(goal, R + 34);
    el.flag.setAttribute('transform', `translate(${gx.toFixed(1)} ${gy.toFixed(1)})`);
    el.flag.dataset.deg = goal.toFixed(1);
  }
  if (!over && view) el.hint.textContent = view.state === 'running' ? t(inZone ? 'patient.inZone' : 'patient.followZone') : '';
}

function paint() {
  if (!view) return;
  el.main.dataset.state = view.state;
  el.hello.textContent = view.first_name ? t('patient.hello', { name: view.first_name }) : t('patient.helloPlain');
  el.state.textContent = t(`patient.state.${view.state}`);
  el.goal.textContent = view.goal_deg === null || view.goal_deg === undefined ? t('patient.getReady')
    : (view.goal_reached ? t('patient.goalReached') : t('patient.goal', { deg: num(view.goal_deg, 0) }));
  el.rep.textContent = view.repetition ? t('patient.repOf', { n: view.repetition, total: view.repetitions }) : '–';
  el.stars.textContent = view.repetitions_total ? `★ ${view.stars} / ${view.repetitions_total}` : '–';
  el.stars.setAttribute('aria-label', t('patient.starsLabel', { n: view.stars, total: view.repetitions_total || 0 }));
  const acc = view.accuracy_now ?? view.accuracy;
  el.acc.textContent = acc === null || acc === undefined ? '–' : `${Math.round(acc * 100)} %`;
  el.meter.value = acc || 0;
  const paused = view.state === 'paused';
  el.pause.disabled = view.state !== 'running' || view.pause_requested;
  el.note.textContent = view.pause_requested
    ? t(paused ? 'patient.pauseHeld' : 'patient.pauseSent')
    : (paused ? t('patient.pausedByTherapist') : '');
}

function showOver(kind, session) {
  over = true;
  if (ws) { ws.onclose = null; try { ws.close(); } catch { /* gone */ } ws = null; }
  el.pause.disabled = true;
  el.main.dataset.state = 'ended';
  const estop = !!(session && session.estop);
  el.estop.hidden = !estop;
  el.main.dataset.estop = estop ? 'yes' : 'no';
  el.state.textContent = t(estop ? 'patient.state.estop' : 'patient.state.ended');
  el.endedTitle.textContent = t(kind === 'invalid' ? 'patient.invalidTitle' : 'patient.endedTitle');
  let text;
  if (kind === 'invalid') text = t('patient.invalidText');
  else if (session && session.how === 'replaced') text = t('patient.replacedText');
  else if (estop) text = t('patient.estopText');
  else if (session && session.how === 'completed') text = view && view.repetitions_total ? t('patient.completedStars', { n: view.stars, total: view.repetitions_total }) : t('patient.completedText');
  else if (session && session.how === 'ending') text = t('patient.endedText');
  else text = t('patient.stoppedText');
  el.endedText.textContent = text;
  el.ended.hidden = false;
  el.hint.textContent = '';
  if (session && session.how === 'ending') settle(session, 20);
}

// Just after the run ends its outcome is being stored ("ending"): ask again to say how it ended.
async function settle(session, tries) {
  for (let i = 0; i < tries; i++) {
    await new Promise((res) => setTimeout(res, 300));
    let body;
    try { const r = await fetch(base, { cache: 'no-store' }); if (r.status !== 410) return; body = await r.json(); } catch { continue; }
    if (body.session && body.session.how !== 'ending') { showOver('ended', { ...body.session, estop: session.estop || body.session.estop }); return; }
  }
}

async function load() {
  let r;
  try { r = await fetch(base, { cache: 'no-store' }); } catch { return false; }
  if (r.status === 200) { view = await r.json(); paint(); drawGauge(); return true; }
  const body = await r.json().catch(() => ({}));
  if (r.status === 410) showOver('ended', body.session);
  else if (r.status === 401 || r.status === 404) showOver('invalid');
  return false;
}

function connect() {
  if (over) return;
  const proto = location.protocol === 'https:' ? 'wss' : 'ws';
  ws = new WebSocket(`${proto}://${location.host}${base}/live`);
  ws.onopen = () => { backoff = 500; };
  ws.onmessage = (ev) => {
    let msg; try { msg = JSON.parse(ev.data); } catch { return; }
    if (msg.type === 'samples' && msg.samples.length) { sample = msg.samples[msg.samples.length - 1]; sampleAt = performance.now(); }
    else if (msg.type === 'view') { view = msg; paint(); }
    else if (msg.type === 'ended') showOver('ended', msg);
  };
  ws.onclose = () => { // ended (4410), not valid, or the network: the API says which
    ws = null;
    if (over) return;
    load().then(() => { if (!over) { setTimeout(connect, backoff); backoff = Math.min(backoff * 2, 5000); } });
  };
  ws.onerror = () => {};
}

el.pause.addEventListener('click', async () => {
  el.pause.disabled = true;
  el.note.textContent = t('patient.pauseSending');
  try {
    const r = await fetch(`${base}/pause-request`, { method: 'POST', cache: 'no-store' });
    const body = await r.json().catch(() => ({}));
    if (r.status === 202) { if (view) { view.pause_requested = true; view.state = body.state || view.state; } paint(); }
    else if (r.status === 410) showOver('ended', body.session);
    else el.note.textContent = t('patient.pauseTryAgain');
  } catch { el.note.textContent = t('patient.pauseTryAgain'); if (view) paint(); }
});

let raf = 0;
const frame = () => { raf = requestAnimationFrame(frame); if (!over) drawGauge(); };

(async () => {
  await setLang(chooseLang());
  for (const [id, key] of [['ps-rep-label', 'patient.repetition'], ['ps-stars-label', 'patient.stars'], ['ps-acc-label', 'patient.following'],
    ['ps-pause', 'patient.pause'], ['ps-gauge-label', 'patient.gaugeLabel'], ['ps-estop-text', 'patient.estopBanner']]) $(id).textContent = t(key);
  document.title = t('patient.title');
  if (!token) { showOver('invalid'); return; }
  for (let wait = 500; !(await load()) && !over; wait = Math.min(wait * 2, 5000)) { // the network, not the link
    await new Promise((res) => setTimeout(res, wait));
  }
  connect();
  raf = requestAnimationFrame(frame);
  window.__patientScreen = { get view() { return view; }, get sample() { return sample; }, get over() { return over; }, raf };
})();
