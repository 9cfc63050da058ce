// Live session: start / pause / resume / stop a scheduled session on this station, the E-STOP (button and
// Esc), the live plot of desired and actual angle and both pressures (uPlot, redrawn on every animation
// frame that has new samples), block and repetition, error and assistance readouts, loop health, the
// engine's alarms and re-arm, the viser 3D view of the arm, and the patient's screen (a link for the tablet
// facing the patient, and the pause requests it sends).
import { call } from '../api.js';
import { h, field, fmt, pct, toast, badge, clock, dayKey } from '../dom.js';
import { plot, axis, series, COLORS } from '../charts.js';
import { link, MOVING, HEARTBEAT_MS, viewerUrl } from '../live.js';
import { patientsById, scheduleOfDay, patientLabel } from './common.js';
import { refreshAlarms } from '../main.js';
import { timingProblems, timingCounts } from '../health.js';
import { t, currentLang } from '../i18n.js';

const WINDOW_S = 10;
const MAX_STREAM_HZ = 120; // the live stream carries ~50-70 samples/s (docs/engine.md); the windows take up to this
const stateText = (st) => t(`live.state.${st}`);

export async function render(main, _params, ctx) {
  const q = ctx.query();
  const { byId } = await patientsById();
  let run = null; // the clinical run shown (RunPublic)
  let patient = null;
  let lastRun = null; // the last finished run on this station: loop health tells what its timing summary says
  const disposers = [];

  // -- start: today's sessions booked on this station ---------------------------------------------------------
  const schedSel = h('select', { id: 'live-scheduled' });
  const loadScheduled = async () => {
    const list = (await scheduleOfDay(dayKey(new Date()), { station: ctx.station })).filter((s) => s.status === 'scheduled');
    schedSel.replaceChildren(list.length ? null : h('option', { value: '' }, 'no session booked on this station today'),
      ...list.map((s) => h('option', { value: s.id }, `${clock(s.starts_at)} · ${patientLabel(byId.get(s.patient_id))} · plan ${s.plan_id} v${s.version}`)));
    const want = q.get('scheduled');
    if (want && list.some((s) => String(s.id) === want)) schedSel.value = want;
  };
  await loadScheduled();
  if (!sessionStorage.getItem('rehab.run')) { // no run started from this tab: the newest on this station
    try {
      const [newest] = await call('GET /api/runs', { query: { limit: 1 } });
      if (newest && newest.station === ctx.station && newest.status !== 'running') lastRun = newest;
    } catch { /* the panel then shows this session's figures only */ }
  }

  const stateBar = h('div', { class: 'statebar', id: 'live-state', role: 'status', 'aria-live': 'polite' });
  const runInfo = h('div', { class: 'muted', id: 'live-run' });
  const startBtn = h('button', { type: 'button', class: 'primary', id: 'btn-start' }, t('live.start'));
  const pauseBtn = h('button', { type: 'button', id: 'btn-pause' }, t('live.pause'));
  const resumeBtn = h('button', { type: 'button', id: 'btn-resume' }, t('live.resume'));
  const stopBtn = h('button', { type: 'button', id: 'btn-stop' }, t('live.stop'));
  const rearmBtn = h('button', { type: 'button', id: 'btn-rearm' }, t('live.rearm'));
  const screenBtn = h('button', { type: 'button', id: 'btn-patient-screen', title: t('live.patient_screen_title') }, t('live.patient_screen'));
  const screenBox = h('div', { class: 'patient-screen', id: 'patient-screen', hidden: true });
  const pauseAsk = h('p', { class: 'pause-ask', id: 'patient-pause-request', role: 'alert', hidden: true });
  const estopBtn = h('button', { type: 'button', class: 'estop', id: 'btn-estop', 'aria-keyshortcuts': 'Escape',
    title: 'Emergency stop: vents both muscles and latches (Esc)' }, 'E-STOP');
  const msg = h('p', { class: 'formerr', role: 'alert', id: 'live-msg' });
  const act = async (fn, ok) => { msg.textContent = ''; try { await fn(); if (ok) toast(ok); } catch (e) { msg.textContent = e.message; } link.poll(); };

  startBtn.addEventListener('click', () => act(async () => {
    if (!schedSel.value) throw new Error(t('live.choose_a_session_booked_on_this_station'));
    run = await call('POST /api/runs', { body: { scheduled_session_id: Number(schedSel.value) } });
    sessionStorage.setItem('rehab.run', String(run.id));
    patient = byId.get(run.patient_id) || null;
    ended.replaceChildren();
    await loadScheduled();
    paintState();
  }, t('live.session_started')));
  pauseBtn.addEventListener('click', () => act(() => call('POST /api/engine/pause'), t('live.paused')));
  resumeBtn.addEventListener('click', () => act(() => call('POST /api/engine/resume'), t('live.resumed')));
  stopBtn.addEventListener('click', () => act(() => {
    // the stop port's stop (outside the API's event loop) may end the run before the REST stop arrives:
    // then the acknowledged stop is the engine's, which a finished run does not refuse, and records who
    if (link.stopFast('clinician') || !(run && run.status === 'running')) {
      return call('POST /api/engine/stop', { body: { reason: 'clinician' } });
    }
    return call('POST /api/runs/{run_id}/stop', { path: { run_id: run.id }, body: { reason: 'clinician' } });
  }, t('live.stopping_both_muscles_vent')));
  rearmBtn.addEventListener('click', () => act(() => call('POST /api/engine/rearm', { body: { user: ctx.user.username } }), t('live.re_armed_still_vented_start_a_new_session_to_move')));
  // -- the patient's screen: a link for the tablet facing the patient, and the pause requests it sends ------
  screenBtn.addEventListener('click', () => act(async () => {
    if (!(run && run.status === 'running')) throw new Error(t('live.patient_screen_needs_a_running_session'));
    const made = await call('POST /api/runs/{run_id}/patient-link', { path: { run_id: run.id }, body: { lang: currentLang() } });
    const url = h('input', { type: 'text', readonly: true, id: 'patient-screen-url', value: made.url, 'aria-label': t('live.patient_screen_link') });
    const copy = h('button', { type: 'button', id: 'patient-screen-copy' }, t('live.copy_link'));
    copy.addEventListener('click', async () => {
      url.select();
      try { await navigator.clipboard.writeText(made.url); toast(t('live.link_copied')); } catch { document.execCommand('copy'); }
    });
    const qr = h('img', { class: 'qr', id: 'patient-screen-qr', alt: t('live.patient_screen_link'), src: made.qr_svg_data_uri });
    screenBox.replaceChildren(h('h2', {}, t('live.patient_screen')), qr, h('div', { class: 'row' }, url, copy),
      h('p', { class: 'hint' }, t('live.patient_screen_expires')));
    screenBox.hidden = false;
    linkFor = run.id;
  }));
  let linkFor = null; // the run whose patient screen link this page opened (or found)
  const pollScreen = async () => {
    if (!(run && run.status === 'running')) { pauseAsk.hidden = true; return; }
    let st;
    try { st = await call('GET /api/runs/{run_id}/patient-link', { path: { run_id: run.id } }); } catch { return; }
    if (!st.exists) return;
    linkFor = run.id;
    const ask = st.pause_requests; // shown until the clinician answers it by resuming (or the run ends)
    if (ask && ask.pending) {
      const text = t(link.state === 'paused' ? 'live.patient_pause_request' : 'live.patient_pause_request_not_paused', { time: clock(ask.last_at) });
      if (pauseAsk.textContent !== text) pauseAsk.textContent = text;
      pauseAsk.hidden = false;
    } else pauseAsk.hidden = true;
  };
  // every second once this run has a link, every 5 s otherwise (a link opened from another tab or before a reload)
  let screenTick = 0;
  const screenTimer = setInterval(() => {
    screenTick += 1;
    if (run && run.status === 'running' && (linkFor === run.id || screenTick % 5 === 0)) pollScreen();
  }, 1000);
  disposers.push(() => clearInterval(screenTimer));
  estopBtn.addEventListener('click', () => act(() => link.estop('dashboard'), t('live.e_stop_sent_both_muscles_vent')));

  // -- plots ----------------------------------------------------------------------------------------------
  const angleBox = h('div', { class: 'plot-box', id: 'live-angle', role: 'img', 'aria-label': 'Live plot of the desired and actual elbow angle' });
  const pressBox = h('div', { class: 'plot-box', id: 'live-pressure', role: 'img', 'aria-label': 'Live plot of the biceps and triceps pressures' });
  const yRange = () => {
    const p = patient;
    return p ? [Math.floor(p.theta_min_deg - 5), Math.ceil(p.theta_max_deg + 5)] : [-10, 60];
  };
  const empty = [[], [], []];
  const uA = plot(angleBox, { height: 250, scales: { x: { time: false }, y: { auto: false, range: (_u, lo, hi) => (yFor ? [lo, hi] : yRange()) } },
    axes: [axis('engine time [s]'), axis('angle [°]')],
    series: [{ label: 't [s]' }, series('θd desired', COLORS.desired), series('θ actual', COLORS.actual)], legend: { show: false } }, empty);
  const uP = plot(pressBox, { height: 170, scales: { x: { time: false }, y: { auto: false, range: [0, 6] } },
    axes: [axis('engine time [s]'), axis('pressure [bar]')],
    series: [{ label: 't [s]' }, series('p1 biceps', COLORS.p1), series('p2 triceps', COLORS.p2)], legend: { show: false } }, empty);
  disposers.push(() => uA.rehabDispose(), () => uP.rehabDispose());

  // -- readouts ---------------------------------------------------------------------------------------------
  const ro = {};
  const readout = (key, labelText, cls = 'readout') => { ro[key] = h('b', { id: `ro-${key}` }, '–'); return h('div', { class: cls, 'data-key': key }, h('span', {}, labelText), ro[key]); };
  const readouts = h('div', { class: 'readouts', 'aria-label': 'Readouts' },
    readout('theta', t('live.theta_actual')), readout('thetaD', t('live.thetad_desired')), readout('err', t('live.error_thetad_theta')), readout('rms', t('live.rms_error_last_2_s')),
    readout('block', t('live.block_repetition')), readout('planT', t('live.plan_time_s')), readout('assist', t('live.assistance_of_p_max')), readout('cmac', t('live.cmac_share_of_command')));
  const health = h('div', { class: 'readout health wide', id: 'loop-health', 'data-level': 'ok' }, h('span', {}, 'loop health'), h('b', {}, '–'));
  const healthRo = h('div', { class: 'readouts' }, health, readout('late', t('live.late_p99_s')), readout('missed', t('live.missed')),
    readout('rate', t('live.stream_s')), readout('fps', t('live.plot_fps')), readout('lag', t('live.lag_p95_ms')), readout('hb', t('live.heartbeat')), readout('p', 'p1·p2 bar'));
  const alarmsTbl = h('tbody');
  const ended = h('div', { id: 'live-ended', role: 'status' });

  // -- 3D view ----------------------------------------------------------------------------------------------
  const viewBox = h('div', { class: 'viewer-off', id: 'viewer-box' }, 'Waiting for the 3D view…');
  let viewerShown = false;
  const viewerOn = h('input', { type: 'checkbox', id: 'viewer-on', checked: localStorage.getItem('rehab.viewer') !== 'off' });
  viewerOn.addEventListener('change', () => {
    localStorage.setItem('rehab.viewer', viewerOn.checked ? 'on' : 'off');
    const frameEl = document.getElementById('viewer');
    if (!viewerOn.checked && frameEl) { frameEl.replaceWith(viewBox); viewBox.textContent = '3D view hidden (it renders in this browser: hide it on a slow computer).'; viewerShown = false; }
    else showViewer();
  });
  // Starvation guard: the 3D view renders in this browser (same process as this page). Where it draws
  // too slowly (no GPU acceleration), it starves this page: the live plot stalls and, worse, the engine
  // heartbeat (WDG-4) is late and the session stops protectively. While the arm moves, a page whose frames
  // come late hides the 3D view (the clinician can show it again).
  const hideViewer = (why) => {
    const frameEl = document.getElementById('viewer');
    if (frameEl) frameEl.replaceWith(viewBox);
    viewerShown = false;
    viewerOn.checked = false;
    viewBox.textContent = why;
  };
  const guard = { late: 0, fired: 0 };
  const checkStarvation = (gapMs) => {
    if (!viewerShown || !MOVING.has(link.state)) { guard.late = 0; return; }
    // the 3D view renders in its own process (another site) and drops its frames when the machine is
    // busy; it is hidden only when this page's own frames stall long enough to put the heartbeat at risk
    // (one gap of 1 s, half the engine's 2 s bound, or ten frames in a row later than 300 ms)
    guard.late = gapMs > 300 ? guard.late + 1 : 0;
    if (gapMs > 1000 || guard.late >= 10) {
      guard.fired += 1;
      guard.firedAt = performance.now();
      guard.lastGapMs = gapMs;
      hideViewer('3D view paused: this computer draws it too slowly to keep the live plot and the dashboard heartbeat on time (no GPU acceleration?). Tick "show" to try again.');
      toast('3D view paused to keep the live session supervised.');
    }
  };
  const showViewer = () => {
    const e = link.engine;
    if (viewerShown || !e) return;
    if (!viewerOn.checked) { viewBox.textContent = '3D view hidden (it renders in this browser: hide it on a slow computer).'; return; }
    if (MOVING.has(link.state)) { // loading it holds this page (same browser process) for a moment
      viewBox.textContent = 'The 3D view loads when the arm is at rest: loading it now could delay the dashboard heartbeat.';
      return;
    }
    viewerShown = true;
    if (!e.viewer || !e.viewer.port) { viewBox.textContent = 'The 3D view is off on this server (REHAB_VISER_PORT=0).'; return; }
    viewBox.replaceWith(h('iframe', { class: 'viewer', id: 'viewer', title: '3D view of the arm and both muscles (viser)', src: viewerUrl(e.viewer) }));
  };

  // -- state, buttons ---------------------------------------------------------------------------------------
  let lastState = null;
  let yFor = null;
  const fitY = () => {
    const [lo, hi] = yRange();
    if (yFor === `${lo},${hi}`) return;
    yFor = `${lo},${hi}`;
    uA.setScale('y', { min: lo, max: hi });
  };
  const paintState = () => {
    fitY();
    const st = link.wsUp ? link.state : 'unknown';
    stateBar.dataset.state = st;
    const e = link.engine;
    let text = stateText(st);
    if (st === 'fault' && e && e.trip) text += ` · ${t('live.cause')} ${e.trip.cause}${e.trip.safety_id ? ` (${e.trip.safety_id})` : ''}`;
    if (stateBar.textContent !== text) stateBar.textContent = text; // a live region: set only on a change
    startBtn.disabled = !['idle', 'armed'].includes(st) || !schedSel.value;
    pauseBtn.disabled = st !== 'running';
    resumeBtn.disabled = st !== 'paused';
    stopBtn.disabled = !['running', 'paused'].includes(st);
    rearmBtn.disabled = st !== 'fault';
    screenBtn.disabled = !(run && run.status === 'running' && ['running', 'paused'].includes(st));
    if (!(run && run.status === 'running') || (linkFor !== null && run.id !== linkFor)) { screenBox.hidden = true; pauseAsk.hidden = true; }
    rearmBtn.hidden = st !== 'fault';
    runInfo.textContent = run
      ? `${run.kind === 'calibration' ? t('live.calibration_run', { id: run.id }) : run.kind === 'assessment' ? t('live.assessment_run', { id: run.id }) : `Session run ${run.id}`} · ${patientLabel(patient)}`
      : (e && e.run_id ? `Engine run ${e.run_id}` : t('live.no_session_on_the_engine'));
  };
  schedSel.addEventListener('change', paintState);

  const onEnded = async () => {
    if (!run) return;
    for (let i = 0; i < 40; i++) { // the writer applies the outcome just after the engine ends the run
      const r = await call('GET /api/runs/{run_id}', { path: { run_id: run.id } });
      if (r.status !== 'running') { run = r; break; }
      await new Promise((res) => setTimeout(res, 150));
    }
    if (run.status !== 'running') lastRun = run;
    ended.replaceChildren(run.kind === 'calibration'
      ? h('p', {}, t('live.calibration_ended'), badge(run.status), ' ', h('a', { href: `#/patient/${run.patient_id}`, id: 'live-calibration-link' }, t('live.open_the_calibration')))
      : run.kind === 'assessment'
      ? h('p', {}, t('live.assessment_ended'), badge(run.status), ' ', h('a', { href: `#/patient/${run.patient_id}`, id: 'live-assessment-link' }, t('live.open_the_assessment')))
      : h('p', {}, t('live.session_ended'), badge(run.status), ' ', h('a', { href: `#/run/${run.id}`, id: 'live-summary-link' }, t('live.open_the_session_summary'))));
    refreshAlarms();
  };

  const adopt = async () => { // a run already on the engine (page reload, another tab): show it
    const e = link.engine;
    const id = e && e.run_id && /^\d+$/.test(e.run_id) ? Number(e.run_id) : Number(sessionStorage.getItem('rehab.run') || 0);
    if (!id || (run && run.id === id)) return;
    try { run = await call('GET /api/runs/{run_id}', { path: { run_id: id } }); patient = byId.get(run.patient_id) || null; } catch { run = null; }
    if (run && run.status !== 'running') lastRun = run;
    paintState();
  };

  const off = link.on((kind, d) => {
    if (kind === 'state') {
      paintState();
      if (d && MOVING.has(d.prev) && !MOVING.has(d.state)) { onEnded(); showViewer(); }
      if (d && d.state === 'running' && !run) adopt();
    }
    if (kind === 'engine') { showViewer(); paintState(); paintAlarms(); if (!run) adopt(); }
    if (kind === 'link') paintState();
  });
  disposers.push(off);

  const paintAlarms = () => {
    const e = link.engine;
    const list = e && e.alarms ? [...e.alarms].reverse().slice(0, 6) : [];
    alarmsTbl.replaceChildren(...(list.length ? list.map((a) => h('tr', {}, h('td', {}, a.priority), h('td', {}, new Date(a.utc).toLocaleTimeString()),
      h('td', {}, a.code), h('td', {}, a.safety_id || ''), h('td', {}, a.run_id || '–'))) : [h('tr', {}, h('td', { colspan: 5, class: 'muted' }, t('live.no_engine_alarm_since_the_server_started')))]));
  };

  // -- the frame loop: new samples -> plots; readouts at 10 Hz ------------------------------------------------
  const buf = {};
  const stats = { frames: [], lags: [], drawn: 0 };
  window.__rehab.liveStats = stats;
  stats.guard = guard;
  let drawnN = 0;
  let pending = null; // {t_s of newest sample drawn}
  let lastReadout = 0;
  let raf = 0;
  let lastFrame = 0;
  const frame = (now) => {
    raf = requestAnimationFrame(frame);
    if (lastFrame) checkStarvation(now - lastFrame);
    lastFrame = now;
    if (pending !== null) { // the previous frame's data is on screen now
      const at = link.pageTime(pending);
      if (at !== null) { stats.lags.push(performance.now() - at); if (stats.lags.length > 300) stats.lags.shift(); }
      pending = null;
    }
    if (link.n !== drawnN) {
      drawnN = link.n;
      const n = link.window(Math.round(WINDOW_S * MAX_STREAM_HZ), ['t_s', 'theta_d_deg', 'theta_deg', 'p1_bar', 'p2_bar'], buf);
      const t = buf.t_s;
      let k = 0;
      const tEnd = t[n - 1];
      while (k < n - 1 && t[k] < tEnd - WINDOW_S) k++;
      const sl = (a) => (k ? a.slice(k) : a);
      uA.setData([sl(t), sl(buf.theta_d_deg), sl(buf.theta_deg)]);
      uP.setData([sl(t), sl(buf.p1_bar), sl(buf.p2_bar)]);
      pending = tEnd;
      stats.frames.push(now);
      stats.drawn += 1;
      while (stats.frames.length && stats.frames[0] < now - 2000) stats.frames.shift();
    }
    if (now - lastReadout > 100) { lastReadout = now; paintReadouts(); }
  };
  raf = requestAnimationFrame(frame);
  disposers.push(() => cancelAnimationFrame(raf));

  const rmsBuf = {};
  const paintReadouts = () => {
    const s = link.latest;
    const e = link.engine;
    if (s) {
      ro.theta.textContent = fmt(s.theta_deg, 2);
      ro.thetaD.textContent = fmt(s.theta_d_deg, 2);
      ro.err.textContent = s.theta_d_deg === null || s.theta_deg === null ? '–' : fmt(s.theta_d_deg - s.theta_deg, 2);
      const n = link.window(2 * MAX_STREAM_HZ, ['t_s', 'theta_d_deg', 'theta_deg'], rmsBuf);
      let acc = 0; let m = 0;
      const since = n ? rmsBuf.t_s[n - 1] - 2 : 0; // the last 2 s, whatever the stream's rate
      for (let i = 0; i < n; i++) {
        if (rmsBuf.t_s[i] < since) continue;
        const d = rmsBuf.theta_d_deg[i] - rmsBuf.theta_deg[i];
        if (Number.isFinite(d)) { acc += d * d; m++; }
      }
      ro.rms.textContent = m && MOVING.has(link.state) ? fmt(Math.sqrt(acc / m), 2) : '–';
      const pmax = patient ? patient.p_max_bar : 6;
      const cmd = ((s.p1_cmd_bar || 0) + (s.p2_cmd_bar || 0)) / 2;
      ro.assist.textContent = MOVING.has(link.state) ? pct(cmd / pmax) : '–';
      const uc = Math.abs(s.u_cmac1_bar || 0) + Math.abs(s.u_cmac2_bar || 0);
      const up = Math.abs(s.u_pid1_bar || 0) + Math.abs(s.u_pid2_bar || 0);
      ro.cmac.textContent = uc + up > 1e-6 ? pct(uc / (uc + up)) : '–';
      ro.p.textContent = `${fmt(Math.max(0, s.p1_bar), 1)}·${fmt(Math.max(0, s.p2_bar), 1)}`;
      ro.planT.textContent = s.plan_t_s !== null && s.plan_t_s >= 0 ? fmt(s.plan_t_s, 1) : '–';
    }
    ro.block.textContent = e && e.block_index !== null && e.block_index !== undefined ? `${e.block_index + 1} · ${(e.repetition ?? 0) + 1}` : '–';
    const moving = MOVING.has(link.state);
    // this session's deadlines while one runs; else the last session's, from its stored timing summary
    const live = e && e.timing && e.timing.session;
    const last = !live && lastRun ? lastRun.timing_summary || null : null;
    const sess = live || last;
    const tim = sess || (e && e.timing) || null;
    ro.late.textContent = tim ? fmt(tim.lateness_p99_us, 0) : '–';
    ro.missed.textContent = sess ? String(timingCounts(sess).missed) : '–';
    ro.missed.title = e && e.timing ? `${e.timing.missed_periods ?? '–'} missed periods since the server started` : '';
    const rate = link.sampleRate();
    ro.rate.textContent = fmt(rate, 0);
    const fps = stats.frames.length > 1 ? ((stats.frames.length - 1) * 1000) / (stats.frames[stats.frames.length - 1] - stats.frames[0]) : 0;
    ro.fps.textContent = fmt(fps, 0);
    const lags = stats.lags.slice(-50).sort((a, b) => a - b);
    const lag95 = lags.length ? lags[Math.floor(lags.length * 0.95)] : null;
    ro.lag.textContent = lag95 === null ? '–' : fmt(lag95, 0);
    ro.hb.textContent = link.wsUp ? `${Math.round(1000 / HEARTBEAT_MS)}/s` : 'link down';
    ro.hb.title = `${link.heartbeats} heartbeats sent (WDG-4)`;
    // loop health: the engine's deadlines, the stream and the display
    let level = 'ok'; const why = [];
    const warn = () => { if (level !== 'bad') level = 'warn'; };
    if (!link.wsUp) { level = 'bad'; why.push('engine link down'); }
    const problems = sess ? timingProblems(sess, { status: last ? lastRun.status : null }) : [];
    if (problems.length) { warn(); why.push(`${last ? `last session (run ${lastRun.id}): ` : ''}${problems.join(', ')}`); }
    if (moving && rate < 30) { level = 'bad'; why.push('stream slow'); }
    if (moving && lag95 !== null && lag95 > 100) { warn(); why.push('display lag'); }
    health.dataset.level = level;
    const text = level === 'ok' ? (last ? `OK: the last session (run ${lastRun.id}) kept every period` : 'OK') : why.join('; ');
    const hb = health.querySelector('b');
    if (hb.textContent !== text) hb.textContent = text;
    health.title = e && e.loop ? `${e.loop.loop_mode || ''} · ${e.loop.policy || ''}` : '';
  };

  main.append(
    h('div', { class: 'pagehead' }, h('h1', {}, t('live.live_session')), h('span', { class: 'muted' }, `station ${ctx.station || '–'}`), runInfo),
    stateBar,
    h('div', { class: 'live' },
      h('div', {},
        h('section', { class: 'panel', 'aria-label': 'Session controls' },
          h('div', { class: 'controls' }, field(t('live.session_to_start'), schedSel, { cls: 'field inline' }), startBtn),
          h('div', { class: 'controls' }, pauseBtn, resumeBtn, stopBtn, rearmBtn, screenBtn),
          pauseAsk, msg, ended, screenBox),
        h('section', { class: 'panel', 'aria-label': 'Live plots' },
          h('div', { class: 'row' }, h('h2', {}, t('live.angle')), h('span', { class: 'legend-note' }, `last ${WINDOW_S} s · green desired, blue actual`)), angleBox,
          h('div', { class: 'row' }, h('h2', {}, t('live.pressures')), h('span', { class: 'legend-note' }, 'red biceps p1, purple triceps p2')), pressBox),
        h('section', { class: 'panel' }, readouts)),
      h('div', {},
        h('div', { class: 'panel estop-box' }, estopBtn, h('p', { class: 'hint' }, t('live.esc_also_stops_the_e_stop_vents_both_muscles_and_latches_until_re_armed'))),
        h('section', { class: 'panel', 'aria-label': t('live.loop_health') }, h('h2', {}, t('live.loop_health')), healthRo),
        h('section', { class: 'panel', 'aria-label': '3D view' }, h('div', { class: 'row' }, h('h2', {}, '3D arm'), h('span', { class: 'spacer' }),
          h('label', { for: 'viewer-on', class: 'h2label' }, viewerOn, ' show')), viewBox),
        h('section', { class: 'panel', 'aria-label': t('live.engine_alarms') }, h('h2', {}, t('live.engine_alarms')),
          h('table', {}, h('thead', {}, h('tr', {}, h('th', {}, t('live.priority')), h('th', {}, t('live.time')), h('th', {}, t('live.thCause')), h('th', {}, 'Req.'), h('th', {}, t('live.run')))), alarmsTbl),
          h('p', { class: 'hint' }, t('live.stored_alarms_stay_in_the_red_banner_until_acknowledged'))))));
  paintState();
  paintAlarms();
  link.poll();
  showViewer();
  return () => disposers.forEach((d) => d());
}
