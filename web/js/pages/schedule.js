// Schedule: day view (stations side by side) and week view (one station), create a session, move one
// (the API has no move: the dashboard cancels the booking and books the same plan version at the new time,
// re-booking the old slot if the new one is refused), cancel one.
import { call, ApiError } from '../api.js';
import { h, field, clock, dayKey, toast, badge, clear, when, statusText } from '../dom.js';
import { t, dateFmt } from '../i18n.js';
import { patientsById, scheduleOfDay, patientLabel } from './common.js';
import { showErrors } from '../forms.js';

const PX_PER_H = 44;

function addDays(day, n) { const d = new Date(`${day}T12:00:00`); d.setDate(d.getDate() + n); return dayKey(d); }
function monday(day) { const d = new Date(`${day}T12:00:00`); const wd = (d.getDay() + 6) % 7; return addDays(day, -wd); }
function localIso(day, time) { return new Date(`${day}T${time}`).toISOString(); }
function hm(d) { return `${String(d.getHours()).padStart(2, '0')}:${String(d.getMinutes()).padStart(2, '0')}`; }

const MIN_SLOT_PX = 18; // a short session is still a box one can read and click

// Where each item of a column is drawn: its top and height (px) and, where boxes overlap on screen (a
// short booking drawn at its minimum height, sessions minutes apart, a cancelled slot under its rebooking),
// a lane of a cluster of overlapping boxes, so they stand side by side instead of on top of each other.
export function layOut(items, h0) {
  const boxes = items.map((s) => {
    const a = new Date(s.starts_at); const b = new Date(s.ends_at);
    const top = (a.getHours() + a.getMinutes() / 60 + a.getSeconds() / 3600 - h0) * PX_PER_H;
    return { s, top, ht: Math.max(MIN_SLOT_PX, ((b - a) / 3600e3) * PX_PER_H), lane: 0, lanes: 1 };
  }).sort((x, y) => x.top - y.top || x.s.id - y.s.id);
  let cluster = []; let clusterEnd = -Infinity;
  const close = () => { const n = Math.max(1, ...cluster.map((x) => x.lane + 1)); for (const x of cluster) x.lanes = n; cluster = []; };
  for (const box of boxes) {
    if (box.top >= clusterEnd) { close(); clusterEnd = -Infinity; }
    const ends = []; // the bottom of the last box in each lane of this cluster
    for (const x of cluster) ends[x.lane] = Math.max(ends[x.lane] ?? -Infinity, x.top + x.ht);
    let lane = 0;
    while (lane < ends.length && ends[lane] > box.top) lane++;
    box.lane = lane;
    cluster.push(box);
    clusterEnd = Math.max(clusterEnd, box.top + box.ht);
  }
  close();
  return boxes;
}

export async function render(main, _params, ctx) {
  const q = ctx.query();
  const state = { view: q.get('view') || 'day', day: q.get('day') || dayKey(new Date()), station: q.get('station') || ctx.station || 'station-1', selected: null };
  const { list: patients, byId } = await patientsById();
  const plansCache = new Map();
  const plansOf = async (pid) => {
    if (!plansCache.has(pid)) plansCache.set(pid, await call('GET /api/plans', { query: { patient_id: pid } }));
    return plansCache.get(pid);
  };

  // -- controls -------------------------------------------------------------------------------------------
  const viewSel = h('select', { id: 'sched-view' }, h('option', { value: 'day' }, t('sched.viewDay')), h('option', { value: 'week' }, t('sched.viewWeek')));
  viewSel.value = state.view;
  const dayIn = h('input', { type: 'date', id: 'sched-day', value: state.day });
  const stationIn = h('input', { id: 'sched-station', value: state.station, list: 'stations', maxlength: 32 });
  const stationsList = h('datalist', { id: 'stations' });
  const prev = h('button', { type: 'button', 'aria-label': t('sched.prev') }, '‹');
  const next = h('button', { type: 'button', 'aria-label': t('sched.next') }, '›');
  const todayBtn = h('button', { type: 'button' }, t('sched.today'));
  const cal = h('div', { id: 'calendar', 'aria-live': 'polite' });
  const details = h('section', { class: 'panel', 'aria-labelledby': 'sel-h', id: 'slot-details' });

  // -- create form ------------------------------------------------------------------------------------------
  const pSel = h('select', { name: 'patient_id', required: true }, h('option', { value: '' }, t('sched.choosePatientOpt')),
    patients.map((p) => h('option', { value: p.id }, patientLabel(p))));
  const planSel = h('select', { name: 'plan_id', required: true }, h('option', { value: '' }, t('sched.choosePatientFirst')));
  const verSel = h('select', { name: 'version' });
  const cStation = h('input', { name: 'station', value: state.station, list: 'stations', required: true, maxlength: 32 });
  const cDay = h('input', { name: 'day', type: 'date', value: state.day, required: true });
  const nowRounded = new Date(Math.ceil(Date.now() / 300000) * 300000 + 60000);
  const cTime = h('input', { name: 'time', type: 'time', value: hm(nowRounded), required: true, step: 60 });
  const cDur = h('input', { name: 'duration_s', type: 'number', min: 10, max: 14400, step: 'any', placeholder: 'plan + 60 s' });
  const F = { patient_id: field(t('sched.patient'), pSel), plan_id: field(t('sched.plan'), planSel), version: field(t('sched.version'), verSel),
    station: field(t('sched.station'), cStation), day: field(t('sched.day'), cDay), starts_at: field(t('sched.time'), cTime),
    duration_s: field(t('sched.duration'), cDur, { hint: t('sched.durationHint') }) };
  const cErr = h('p', { class: 'formerr', role: 'alert' });
  const fillPlans = async (planId = null) => {
    clear(planSel); clear(verSel);
    if (!pSel.value) { planSel.append(h('option', { value: '' }, t('sched.choosePatientFirst'))); return; }
    const plans = await plansOf(Number(pSel.value));
    if (!plans.length) planSel.append(h('option', { value: '' }, t('sched.noPlan')));
    for (const p of plans) planSel.append(h('option', { value: p.id }, `${p.name} (active v${p.active_version ?? '–'})`));
    if (planId) planSel.value = String(planId);
    fillVersions();
  };
  const fillVersions = async () => {
    clear(verSel);
    const plans = pSel.value ? await plansOf(Number(pSel.value)) : [];
    const plan = plans.find((p) => String(p.id) === planSel.value);
    verSel.append(h('option', { value: '' }, t('sched.activeVersion')));
    if (plan) for (const v of plan.versions) if (['active', 'proposed', 'superseded'].includes(v.status)) verSel.append(h('option', { value: v.version }, `v${v.version} (${v.status})`));
  };
  pSel.addEventListener('change', () => fillPlans());
  planSel.addEventListener('change', fillVersions);
  const createForm = h('form', { class: 'panel', novalidate: true, 'aria-labelledby': 'new-h', id: 'new-session' },
    h('h2', { id: 'new-h' }, t('sched.newSession')), h('div', { class: 'fields' }, Object.values(F)), cErr,
    h('div', { class: 'row end' }, h('button', { type: 'submit', class: 'primary' }, t('sched.book'))));
  createForm.addEventListener('submit', async (ev) => {
    ev.preventDefault();
    cErr.textContent = '';
    for (const w of Object.values(F)) w.setError('');
    if (!pSel.value) { F.patient_id.setError(t('sched.errPatient')); pSel.focus(); return; }
    if (!planSel.value) { F.plan_id.setError(t('sched.errPlan')); planSel.focus(); return; }
    const body = { patient_id: Number(pSel.value), plan_id: Number(planSel.value), station: cStation.value.trim(),
      starts_at: localIso(cDay.value, cTime.value) };
    if (verSel.value) body.version = Number(verSel.value);
    if (cDur.value) body.duration_s = Number(cDur.value);
    try {
      const s = await call('POST /api/schedule', { body });
      toast(t('sched.booked', { from: clock(s.starts_at), to: clock(s.ends_at), st: s.station }));
      state.day = cDay.value; dayIn.value = state.day; state.selected = s.id;
      await paint();
    } catch (e) { cErr.textContent = showErrors(e, F).join(' '); }
  });
  if (q.get('patient')) { pSel.value = q.get('patient'); await fillPlans(q.get('plan')); }

  // -- calendar ---------------------------------------------------------------------------------------------
  let sessions = [];
  const paint = async () => {
    state.view = viewSel.value; state.day = dayIn.value || dayKey(new Date()); state.station = stationIn.value.trim() || state.station;
    const days = state.view === 'week' ? [...Array(7)].map((_, i) => addDays(monday(state.day), i)) : [state.day];
    const per = await Promise.all(days.map((d) => scheduleOfDay(d, state.view === 'week' ? { station: state.station } : {})));
    sessions = per.flat();
    const stations = [...new Set([ctx.station, state.station, ...sessions.map((s) => s.station)].filter(Boolean))].sort();
    stationsList.replaceChildren(...stations.map((s) => h('option', { value: s })));
    const cols = state.view === 'week' ? days.map((d) => ({ key: d, title: dateFmt({ weekday: 'short', day: 'numeric', month: 'short' }).format(new Date(`${d}T12:00:00`)), items: sessions.filter((s) => dayKey(new Date(s.starts_at)) === d) }))
      : stations.map((st) => ({ key: st, title: st === ctx.station ? t('sched.thisStation', { st }) : st, items: sessions.filter((s) => s.station === st) }));
    let h0 = 7; let h1 = 19;
    for (const s of sessions) { const a = new Date(s.starts_at); const b = new Date(s.ends_at); h0 = Math.min(h0, a.getHours()); h1 = Math.max(h1, b.getHours() + 1); }
    h1 = Math.min(24, h1);
    const height = (h1 - h0) * PX_PER_H;
    const grid = h('div', { class: 'cal', role: 'region', 'aria-label': state.view === 'week' ? t('sched.weekLabel', { day: days[0], st: state.station }) : t('sched.dayLabel', { day: state.day }) });
    grid.style.gridTemplateColumns = `56px repeat(${cols.length}, minmax(0, 1fr))`;
    grid.append(h('div', { class: 'colhead' }, ''), ...cols.map((c) => h('div', { class: 'colhead' }, c.title)));
    const hours = h('div', { class: 'hours' });
    hours.style.height = `${height}px`;
    for (let hr = h0; hr < h1; hr++) { const e = h('div', { class: 'hour' }, `${String(hr).padStart(2, '0')}:00`); e.style.top = `${(hr - h0) * PX_PER_H}px`; hours.append(e); }
    grid.append(hours);
    for (const c of cols) {
      const col = h('div', { class: 'col', role: 'group', 'aria-label': c.title });
      col.style.height = `${height}px`;
      for (let hr = h0; hr < h1; hr++) { const e = h('div', { class: 'hour' }); e.style.top = `${(hr - h0) * PX_PER_H}px`; col.append(e); }
      for (const { s, top, ht, lane, lanes } of layOut(c.items, h0)) {
        const p = byId.get(s.patient_id);
        const slot = h('button', { type: 'button', class: `slot ${s.status}`, 'data-slot': s.id, 'aria-pressed': String(state.selected === s.id),
          'aria-label': t('sched.slotLabel', { from: clock(s.starts_at), to: clock(s.ends_at), patient: patientLabel(p), st: s.station, status: statusText(s.status) }),
          onclick: () => { state.selected = s.id; paint(); } }, `${clock(s.starts_at)} ${p ? p.code : s.patient_id}`);
        slot.style.top = `${top}px`; slot.style.height = `${ht}px`;
        // overlapping items side by side: lane `lane` of `lanes` across the column
        slot.style.left = `calc(4px + (100% - 8px) * ${lane / lanes})`;
        slot.style.width = `calc((100% - 8px) / ${lanes} - ${lanes > 1 ? 2 : 0}px)`;
        slot.style.right = 'auto';
        col.append(slot);
      }
      grid.append(col);
    }
    cal.replaceChildren(grid);
    paintDetails();
    history.replaceState(null, '', `#/schedule?view=${state.view}&day=${state.day}&station=${encodeURIComponent(state.station)}`);
  };

  const paintDetails = () => {
    clear(details);
    const s = sessions.find((x) => x.id === state.selected);
    details.append(h('h2', { id: 'sel-h' }, t('sched.selected')));
    if (!s) { details.append(h('p', { class: 'muted' }, t('sched.chooseSlot'))); return; }
    const p = byId.get(s.patient_id);
    const st = new Date(s.starts_at);
    const mDay = h('input', { type: 'date', value: dayKey(st) });
    const mTime = h('input', { type: 'time', value: hm(st), step: 60 });
    const mStation = h('input', { value: s.station, list: 'stations', maxlength: 32 });
    const err = h('p', { class: 'formerr', role: 'alert' });
    const canChange = s.status === 'scheduled';
    details.append(
      h('dl', { class: 'kv' }, h('dt', {}, t('sched.patient')), h('dd', {}, h('a', { href: `#/patient/${s.patient_id}` }, patientLabel(p))),
        h('dt', {}, t('sched.when')), h('dd', {}, `${dateFmt({ dateStyle: 'medium' }).format(st)} ${clock(s.starts_at)}–${clock(s.ends_at)}`),
        h('dt', {}, t('sched.station')), h('dd', {}, s.station), h('dt', {}, t('sched.plan')), h('dd', {}, t('sched.planVersion', { plan: s.plan_id, v: s.version })),
        h('dt', {}, t('sched.status')), h('dd', {}, badge(s.status))),
      canChange ? h('form', { novalidate: true, onsubmit: (ev) => { ev.preventDefault(); moveTo(s, mDay.value, mTime.value, mStation.value.trim(), err); } },
        h('h3', {}, t('sched.move')), h('div', { class: 'fields' }, field(t('sched.newDay'), mDay), field(t('sched.newTime'), mTime), field(t('sched.station'), mStation)), err,
        h('div', { class: 'row' }, h('button', { type: 'submit', class: 'primary' }, t('sched.moveBtn')),
          h('button', { type: 'button', class: 'danger', onclick: () => cancel(s, err) }, t('sched.cancelBtn')),
          s.station === ctx.station ? h('a', { class: 'button', href: `#/live?scheduled=${s.id}` }, t('today.run')) : ''))
        : h('p', { class: 'muted' }, t('sched.cannotMove')));
  };

  const moveTo = async (s, day, time, station, err) => {
    err.textContent = '';
    const body = { patient_id: s.patient_id, plan_id: s.plan_id, version: s.version, station,
      starts_at: localIso(day, time), duration_s: (new Date(s.ends_at) - new Date(s.starts_at)) / 1000 };
    try {
      let moved = null;
      let cancelled = false;
      // book the new slot first and cancel the old one after: nothing is lost if the new slot is refused
      try { moved = await call('POST /api/schedule', { body }); }
      catch (e) {
        // the new slot overlaps this very booking (a small move): cancel it first, re-book it if refused
        if (!(e instanceof ApiError && e.status === 409 && new RegExp(`overlaps scheduled session ${s.id}\\b`).test(e.message))) throw e;
        await call('POST /api/schedule/{scheduled_id}/cancel', { path: { scheduled_id: s.id } });
        cancelled = true;
        try { moved = await call('POST /api/schedule', { body }); }
        catch (e2) {
          try { const back = await call('POST /api/schedule', { body: { ...body, station: s.station, starts_at: s.starts_at } }); state.selected = back.id; } catch { /* reported below */ }
          throw e2;
        }
      }
      if (!cancelled) await call('POST /api/schedule/{scheduled_id}/cancel', { path: { scheduled_id: s.id } });
      state.selected = moved.id;
      state.day = day; dayIn.value = day;
      toast(t('sched.moved', { when: when(moved.starts_at), st: moved.station }));
    } catch (e) {
      err.textContent = t('sched.notMoved', { why: e instanceof ApiError ? e.message : String(e) });
      await paint();
      const again = document.querySelector('#slot-details .formerr');
      if (again) again.textContent = t('sched.notMoved', { why: e.message });
      return;
    }
    await paint();
  };
  const cancel = async (s, err) => {
    try { await call('POST /api/schedule/{scheduled_id}/cancel', { path: { scheduled_id: s.id } }); toast(t('sched.cancelled')); state.selected = null; await paint(); }
    catch (e) { err.textContent = e.message; }
  };

  const shift = (n) => { dayIn.value = addDays(dayIn.value || state.day, state.view === 'week' ? 7 * n : n); paint(); };
  prev.addEventListener('click', () => shift(-1));
  next.addEventListener('click', () => shift(1));
  todayBtn.addEventListener('click', () => { dayIn.value = dayKey(new Date()); paint(); });
  for (const el of [viewSel, dayIn, stationIn]) el.addEventListener('change', paint);

  main.append(h('div', { class: 'pagehead' }, h('h1', {}, t('sched.title'))), stationsList,
    h('div', { class: 'panel row' }, field(t('sched.view'), viewSel, { cls: 'field inline' }), field(t('sched.day'), dayIn, { cls: 'field inline' }),
      field(t('sched.stationWeek'), stationIn, { cls: 'field inline' }), prev, todayBtn, next),
    h('div', { class: 'split' }, h('div', {}, cal), h('div', {}, details, createForm)));
  await paint();
}
