// The dashboard shell: log-in state, hash router, header (engine state, E-STOP), alarm banner (ALM-1),
// keyboard shortcut, inactivity log-off. Pages live in ./pages/ and render into <main>.
import { call, loadSchema, setCsrf, onAuthLost, ApiError, csrfFromCookie } from './api.js';
import { h, clear, toast } from './dom.js';
import { link, MOVING } from './live.js';
import { causeText } from './causes.js';
import { setLang, chooseLang, translateStatic, currentLang, t } from './i18n.js';

const main = document.getElementById('main');
export const ctx = { user: null, station: null, inactivityS: 900, lastInput: Date.now(), firstPaint: null };
window.__rehab = { ctx, link, marks: {} };

const ROUTES = [
  [/^#\/login$/, 'login'],
  [/^#\/(today)?$/, 'today'],
  [/^#\/patients$/, 'patients'],
  [/^#\/patient\/new$/, 'patient-new'],
  [/^#\/patient\/(\d+)$/, 'patient'],
  [/^#\/plan\/new\/(\d+)$/, 'plan-new'],
  [/^#\/plan\/(\d+)(?:\/from\/(\d+))?$/, 'plan'],
  [/^#\/schedule$/, 'schedule'],
  [/^#\/live$/, 'live'],
  [/^#\/run\/(\d+)$/, 'run'],
  [/^#\/report\/(\d+)$/, 'report'],
];
const MODULES = {
  login: './pages/login.js', today: './pages/today.js', patients: './pages/patients.js', 'patient-new': './pages/patient.js',
  patient: './pages/patient.js', 'plan-new': './pages/plan.js', plan: './pages/plan.js',
  schedule: './pages/schedule.js', live: './pages/live.js', run: './pages/run.js', report: './pages/report.js',
};

let cleanup = null;
let loginMessage = '';
let renderSeq = 0;

export function navigate(hash) { if (location.hash === hash) route(); else location.hash = hash; }
export function query() {
  const i = location.hash.indexOf('?');
  return new URLSearchParams(i >= 0 ? location.hash.slice(i + 1) : '');
}

async function route() {
  const seq = ++renderSeq;
  const routeStart = performance.now();
  const full = location.hash || '#/';
  const hash = full.split('?')[0];
  let name = 'today';
  let params = [];
  for (const [re, n] of ROUTES) {
    const m = hash.match(re);
    if (m) { name = n; params = m.slice(1); break; }
  }
  if (!ctx.user && name !== 'login') { name = 'login'; }
  if (ctx.user && name === 'login') { name = 'today'; }
  if (typeof cleanup === 'function') { try { cleanup(); } catch (e) { console.error(e); } }
  cleanup = null;
  for (const a of document.querySelectorAll('#nav a')) {
    const on = a.dataset.nav === name;
    if (on) a.setAttribute('aria-current', 'page'); else a.removeAttribute('aria-current');
  }
  const mod = await import(MODULES[name]);
  if (seq !== renderSeq) return;
  clear(main);
  try {
    cleanup = await mod.render(main, params, { ...ctx, navigate, query, page: name, message: loginMessage });
  } catch (e) {
    if (seq !== renderSeq) return;
    clear(main);
    if (e instanceof ApiError && e.status === 404) {
      main.append(h('div', { class: 'panel' }, h('h1', { tabindex: '-1' }, t('err.notFound')),
        h('p', {}, t('err.notFoundText')),
        h('a', { href: '#/today' }, t('err.backToday'))));
    } else if (e instanceof ApiError && e.status === 401) {
      return;
    } else {
      console.error(e);
      main.append(h('div', { class: 'panel' }, h('h1', { tabindex: '-1' }, t('err.wrong')), h('p', { class: 'formerr' }, e.message)));
    }
  }
  loginMessage = '';
  if (seq !== renderSeq) return;
  const h1 = main.querySelector('h1');
  if (h1) { h1.setAttribute('tabindex', '-1'); h1.focus({ preventScroll: true }); }
  // performance.now() is measured from the navigation start: marks[name] is when the page was complete,
  // routeMs[name] how long its route took (fetches + render)
  window.__rehab.marks[name] = performance.now();
  window.__rehab.routeMs = { ...(window.__rehab.routeMs || {}), [name]: performance.now() - routeStart };
  main.dataset.page = name;
  main.dataset.ready = String(seq);
}

// -- log-in state ---------------------------------------------------------------------------------------

export function loggedIn(resp) {
  ctx.user = resp.user;
  if (resp.csrf_token) setCsrf(resp.csrf_token);
  if (resp.inactivity_logout_s) {
    ctx.inactivityS = resp.inactivity_logout_s;
    sessionStorage.setItem('rehab.inactivity_s', String(resp.inactivity_logout_s));
  }
  ctx.lastInput = Date.now();
  showShell();
}

export async function logout(message = t('login.loggedOut')) {
  try { await call('POST /api/auth/logout', { quiet401: true }); } catch { /* already gone */ }
  authLost(message);
  returnTo = null; // a deliberate log-out (or an idle one) starts the next log-in on Today
}

let returnTo = null;
export function takeReturnTo() { const r = returnTo; returnTo = null; return r; }

function authLost(message) {
  const here = (location.hash || '').split('?')[0];
  returnTo = here && !['#/login', '#/', ''].includes(here) ? location.hash : null;
  ctx.user = null;
  setCsrf(null);
  loginMessage = message;
  showShell();
  navigate('#/login');
}

onAuthLost((msg) => {
  if (!ctx.user) return;
  authLost(/inactivity/.test(msg) ? t('login.inactive') :
    /expired|revoked/.test(msg) ? t('login.expired') : t('login.again', { why: msg }));
});

function showShell() {
  const on = !!ctx.user;
  for (const id of ['nav', 'who', 'engine-pill', 'estop-mini']) document.getElementById(id).hidden = !on;
  document.getElementById('who-name').textContent = on ? ctx.user.display_name : '';
  if (on) { link.start(); alarms.start(); } else { alarms.stop(); link.stop(); }
}

// -- header: engine state and E-STOP --------------------------------------------------------------------

const pill = document.getElementById('engine-pill');
const pillText = document.getElementById('engine-pill-text');
function paintPill() {
  const st = link.state;
  pill.dataset.state = st;
  pill.dataset.link = link.wsUp ? 'up' : 'down';
  const arm = link.engine ? link.engine.arm : '';
  pillText.textContent = link.wsUp ? `${arm ? arm + ' · ' : ''}${t(`state.${st}`)}` : t('pill.lost');
}
link.on((kind) => { if (kind === 'state' || kind === 'link' || kind === 'engine') paintPill(); });

async function estopNow(source) {
  try { await link.estop(source); toast(t('estop.sent')); }
  catch (e) { toast(`E-STOP request failed: ${e.message}`); }
}
document.getElementById('estop-mini').addEventListener('click', () => estopNow('dashboard'));
window.addEventListener('keydown', (ev) => {
  // Esc is the E-STOP on the live page, and anywhere while the arm may move.
  if (ev.key === 'Escape' && ctx.user && (main.dataset.page === 'live' || MOVING.has(link.state))) {
    ev.preventDefault();
    estopNow('dashboard');
  }
});
document.getElementById('logout').addEventListener('click', () => {
  if (MOVING.has(link.state) && !window.confirm('A session is running. Logging out ends the supervision: the engine stops it protectively. Log out?')) return;
  logout();
});

// -- inactivity (the server logs off after inactivity_logout_s without a request; the dashboard's own
// polls would keep it alive, so the page logs off after that long without input, unless the arm moves)
for (const ev of ['keydown', 'pointerdown', 'wheel', 'touchstart']) {
  window.addEventListener(ev, () => { ctx.lastInput = Date.now(); }, { passive: true, capture: true });
}
setInterval(() => {
  if (!ctx.user || MOVING.has(link.state)) { ctx.lastInput = Math.max(ctx.lastInput, MOVING.has(link.state) ? Date.now() : 0); return; }
  if (Date.now() - ctx.lastInput > ctx.inactivityS * 1000) logout(t('login.inactive'));
}, 5000);

// -- alarms (ALM-1): stored safety events shown until acknowledged, and the engine's latched trip -------

const alarmsEl = document.getElementById('alarms');
// the banner's height, for what sticks below it (the live page's state bar and E-STOP)
new ResizeObserver(() => {
  document.documentElement.style.setProperty('--alarm-h', `${alarmsEl.hidden ? 0 : alarmsEl.offsetHeight}px`);
}).observe(alarmsEl);
const alarms = {
  timer: 0,
  events: [],
  start() { if (!this.timer) { this.refresh(); this.timer = setInterval(() => this.refresh(), 3000); } },
  stop() { clearInterval(this.timer); this.timer = 0; this.events = []; this.paint(); },
  async refresh() {
    if (!ctx.user) return;
    try {
      this.events = await call('GET /api/events', { query: { unacknowledged: true, limit: 50 } });
    } catch (e) { if (e.status === 401) return; }
    this.paint();
  },
  paint() {
    clear(alarmsEl);
    const e = link.engine;
    const latched = e && e.state === 'fault';
    if (latched) {
      const trip = e.trip || {};
      alarmsEl.append(h('div', { class: 'alarm', 'data-kind': 'engine' },
        h('span', { class: 'prio high' }, 'high'),
        h('b', {}, t('alarm.latched')),
        h('span', {}, trip.cause ? `${causeText(trip.cause)}${trip.safety_id ? ` (${trip.safety_id})` : ''}` : 'fault'),
        h('a', { href: '#/live' }, t('alarm.rearmLink'))));
    }
    for (const ev of this.events) {
      alarmsEl.append(h('div', { class: 'alarm', 'data-event': ev.id },
        h('span', { class: `prio ${ev.priority}` }, ev.priority),
        h('b', {}, causeText(ev.cause_code)),
        h('span', {}, `${ev.message} · run ${ev.run_id ?? '–'} · ${new Date(ev.at).toLocaleString()}`),
        h('button', { type: 'button', onclick: () => this.ack(ev) }, t('alarm.ack'))));
    }
    alarmsEl.hidden = !latched && this.events.length === 0;
  },
  async ack(ev) {
    try { await call('POST /api/events/{event_id}/ack', { path: { event_id: ev.id } }); toast(t('alarm.acked')); }
    catch (e) { toast(e.message); }
    this.refresh();
  },
};
export function refreshAlarms() { alarms.refresh(); }
link.on((kind, d) => {
  if (kind === 'state' && d && d.state !== d.prev) setTimeout(() => alarms.refresh(), 300);
  if (kind === 'engine' || kind === 'state') alarms.paint();
});

// -- start -----------------------------------------------------------------------------------------------

async function boot() {
  await Promise.all([loadSchema(), setLang(chooseLang()).catch((e) => { console.error(e); })]);
  translateStatic();
  const langSel = document.getElementById('lang');
  langSel.value = currentLang();
  langSel.addEventListener('change', async () => {
    localStorage.setItem('rehab.lang', langSel.value);
    await setLang(langSel.value);
    translateStatic();
    paintPill();
    alarms.paint();
    route();
  });
  // who am I and which station, at once (no CSRF cookie: never logged in here, or logged out, so do not
  // ask the server: it would answer 401)
  const [me, health] = await Promise.allSettled([
    csrfFromCookie() ? call('GET /api/auth/me', { quiet401: true }) : Promise.reject(new ApiError(401, 'not logged in', 'GET /api/auth/me')),
    call('GET /api/health')]);
  if (me.status === 'fulfilled') {
    ctx.user = me.value;
    ctx.inactivityS = Number(sessionStorage.getItem('rehab.inactivity_s')) || 900;
    showShell();
  } else {
    if (!(me.reason instanceof ApiError) || me.reason.status !== 401) console.error(me.reason);
    ctx.user = null;
  }
  ctx.station = health.status === 'fulfilled' ? health.value.station : null;
  window.addEventListener('hashchange', route);
  await route();
  ctx.firstPaint = performance.now();
}
boot();
