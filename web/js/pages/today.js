import { call } from '../api.js';
import { h, badge, clock, dayKey, debounce, field } from '../dom.js';
import { patientsById, scheduleOfDay, patientLabel } from './common.js';
import { patientHead, patientRows } from './patients.js';
import { t } from '../i18n.js';

const TODAY_ROWS = 12;

export async function render(main, _params, ctx) {
  const today = dayKey(new Date());
  const [{ byId }, sessions] = await Promise.all([patientsById(), scheduleOfDay(today)]);
  // only what today's sessions need: the runs of the sessions already started (the newest runs: they
  // started today) and the names of their plans
  const started = sessions.filter((s) => s.status !== 'scheduled' && s.status !== 'cancelled').length;
  const planIds = [...new Set(sessions.map((s) => s.plan_id))];
  const [runs, plans] = await Promise.all([
    started ? call('GET /api/runs', { query: { limit: Math.min(1000, 2 * started + 5) } }) : [],
    Promise.all(planIds.map((id) => call('GET /api/plans/{plan_id}', { path: { plan_id: id } }).catch(() => null)))]);
  const planName = new Map(plans.filter(Boolean).map((p) => [p.id, p.name]));
  const runBySched = new Map(runs.filter((r) => r.scheduled_session_id).map((r) => [r.scheduled_session_id, r]));

  const stations = [...new Set(sessions.map((s) => s.station))].sort();
  if (ctx.station && !stations.includes(ctx.station)) stations.unshift(ctx.station);
  const sched = h('section', { class: 'panel', 'aria-labelledby': 'today-sessions' },
    h('div', { class: 'row' }, h('h2', { id: 'today-sessions' }, t('today.sessions')), h('span', { class: 'spacer' }),
      h('a', { class: 'button', href: '#/schedule' }, t('today.openSchedule'))));
  if (!sessions.length) sched.append(h('p', { class: 'muted' }, t('today.none')));
  for (const st of stations) {
    const rows = sessions.filter((s) => s.station === st);
    const here = st === ctx.station;
    sched.append(h('h3', {}, t('today.station', { st }), here ? h('span', { class: 'muted' }, ` · ${t('today.thisStation')}`) : ''));
    if (!rows.length) { sched.append(h('p', { class: 'muted' }, t('today.nothing'))); continue; }
    sched.append(h('table', {},
      h('thead', {}, h('tr', {}, h('th', {}, t('today.thTime')), h('th', {}, t('today.thPatient')), h('th', {}, t('today.thPlan')), h('th', {}, t('today.thStatus')), h('th', {}, ''))),
      h('tbody', {}, rows.map((s) => {
        const run = runBySched.get(s.id);
        const p = byId.get(s.patient_id);
        return h('tr', { 'data-scheduled': s.id },
          h('td', { class: 'num' }, `${clock(s.starts_at)}–${clock(s.ends_at)}`),
          h('td', {}, h('a', { href: `#/patient/${s.patient_id}` }, patientLabel(p))),
          h('td', {}, `${planName.get(s.plan_id) || `plan ${s.plan_id}`} v${s.version}`),
          h('td', {}, run ? badge(run.status) : badge(s.status)),
          h('td', {}, run ? h('a', { href: `#/run/${run.id}` }, t('today.summary'))
            : (here && s.status === 'scheduled' ? h('a', { href: `#/live?scheduled=${s.id}` }, t('today.run')) : '')));
      }))));
  }

  // the patient list's first rows (attention first, then the next booked); the whole list: #/patients
  const search = h('input', { type: 'search', placeholder: t('patients.searchHint'), autocomplete: 'off', maxlength: 100 });
  const tbody = h('tbody');
  const total = h('span', { class: 'muted' });
  const paint = async () => {
    const q = search.value.trim();
    const page = await call('GET /api/patients/overview', { query: { q: q || undefined, limit: TODAY_ROWS } });
    if (q !== search.value.trim()) return; // typed on meanwhile: that answer paints
    tbody.replaceChildren(...patientRows(page.items, { compact: true }));
    if (!page.total) tbody.append(h('tr', {}, h('td', { colspan: 3, class: 'muted' }, q ? t('patients.noMatch') : t('patients.noneYet'))));
    total.textContent = page.total > page.items.length ? t('patients.count', { shown: page.items.length, total: page.total }) : '';
  };
  search.addEventListener('input', debounce(() => paint().catch((e) => { total.textContent = e.message; }), 200));
  await paint();
  const pats = h('section', { class: 'panel', 'aria-labelledby': 'today-patients' },
    h('div', { class: 'row' }, h('h2', { id: 'today-patients' }, t('patients.title')), h('span', { class: 'spacer' }),
      h('a', { class: 'button', href: '#/patients' }, t('patients.all')),
      h('a', { class: 'button primary', href: '#/patient/new' }, t('patients.new'))),
    field(t('patients.search'), search),
    h('table', {}, patientHead({ compact: true }), tbody), total);

  main.append(h('div', { class: 'pagehead' }, h('h1', {}, t('today.title')),
    h('span', { class: 'muted' }, new Date().toLocaleDateString(undefined, { weekday: 'long', year: 'numeric', month: 'long', day: 'numeric' }))),
  h('div', { class: 'grid2' }, sched, pats));
}
