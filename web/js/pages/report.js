// Progress report of one patient: range over sessions, error and assistance trends, safety events,
// adherence, loop-health flags; CSV export; print-friendly (the browser's print-to-PDF gives the report).
import { call } from '../api.js';
import { h, fmt, pct, when, badge } from '../dom.js';
import { plot, axis, series, COLORS } from '../charts.js';
import { timingProblems, LATE_US } from '../health.js';
import { reportSection } from './notes.js';
import { assessmentResult } from './patient.js';
import { t } from '../i18n.js';

const OUTSIDE_DEG = 0.05; // a range end beyond the allowed limit by more than this (the report's 0.1° resolution)

// The ways a session's measured range left the patient's allowed range ([] when it stayed inside).
export function rangeFlags(s, lim) {
  const out = [];
  if (s.range_min_deg !== null && s.range_min_deg < lim.theta_min_deg - OUTSIDE_DEG) out.push(`went to ${fmt(s.range_min_deg)}°, below the allowed minimum ${fmt(lim.theta_min_deg)}°`);
  if (s.range_max_deg !== null && s.range_max_deg > lim.theta_max_deg + OUTSIDE_DEG) out.push(`went to ${fmt(s.range_max_deg)}°, above the allowed maximum ${fmt(lim.theta_max_deg)}°`);
  return out;
}

export function loopFlags(run) { return timingProblems(run.timing_summary || {}, { status: run.status }); }

// The robot assessments' usable results over time (the report's trend), newest first, in words.
function assessmentsSection(trend) {
  const rows = Object.entries(trend).flatMap(([kind, points]) => points.map((p) => ({ kind, p })))
    .sort((a, b) => b.p.version - a.p.version);
  const words = ({ kind, p }) => assessmentResult({ kind, findings: Object.entries(p.values).map(([quantity, value]) => ({ quantity, value })) });
  return h('section', { class: 'panel', 'aria-labelledby': 'r-asm', id: 'report-assessments' }, h('h2', { id: 'r-asm' }, t('report.assessments')),
    rows.length ? h('table', {}, h('thead', {}, h('tr', {}, h('th', {}, t('pt.thWhen')), h('th', {}, t('report.assessment_kind')), h('th', {}, t('report.assessment_result')))),
      h('tbody', {}, rows.map((r) => h('tr', { 'data-assessment': r.p.version }, h('td', {}, when(r.p.at)), h('td', {}, t(`asm.kind.${r.kind}`)), h('td', {}, words(r))))))
      : h('p', { class: 'muted' }, t('report.none')));
}

export async function render(main, params) {
  const id = Number(params[0]);
  const t0 = performance.now();
  const [rep, runs, events, patient, notes, goals] = await Promise.all([
    call('GET /api/patients/{patient_id}/progress', { path: { patient_id: id } }),
    call('GET /api/runs', { query: { patient_id: id, limit: 1000 } }),
    call('GET /api/patients/{patient_id}/events', { path: { patient_id: id }, query: { limit: 1000 } }),
    call('GET /api/patients/{patient_id}', { path: { patient_id: id } }),
    call('GET /api/patients/{patient_id}/notes', { path: { patient_id: id }, query: { limit: 1000 } }),
    call('GET /api/patients/{patient_id}/goals', { path: { patient_id: id } })]);
  const disposers = [];
  const measured = rep.sessions.filter((s) => s.range_max_deg !== null);
  const xs = measured.map((s) => new Date(s.started_at).getTime() / 1000);
  const lim = rep.patient.limits;
  const outside = measured.map((s) => ({ s, flags: rangeFlags(s, lim) })).filter((x) => x.flags.length);
  const outsideIds = new Set(outside.map((x) => x.s.run_id));
  // therapy sessions only: a calibration or assessment run is not a session of the report
  const flagged = runs.filter((r) => r.kind === 'therapy').map((r) => ({ r, flags: loopFlags(r) }))
    .filter((x) => x.flags.length).sort((a, b) => a.r.id - b.r.id);
  const { range, error, assistance, adherence } = rep;
  const ev = rep.safety_events;
  const trend = (x, unit, digits = 3) => (x === null || x === undefined ? '–' : `${x > 0 ? '+' : ''}${x.toFixed(digits)} ${unit}`);

  const chartBox = (idName, labelText) => h('div', { class: 'chart', id: idName, role: 'img', 'aria-label': labelText });
  const rangeBox = chartBox('chart-range', t('report.range_achieved_per_session'));
  const errBox = chartBox('chart-error', t('report.tracking_error_per_session'));
  const asstBox = chartBox('chart-assistance', t('report.assistance_share_per_session'));

  main.append(
    h('div', { class: 'pagehead' }, h('h1', {}, t('report.title', { name: patient.display_name })), h('span', { class: 'muted' }, `${rep.patient.code} · ${rep.patient.affected_side} arm`),
      h('span', { class: 'spacer' }),
      h('a', { class: 'button noprint', id: 'report-csv', href: `/api/patients/${id}/progress.csv`, download: `progress-${rep.patient.code}.csv` }, t('report.export_csv')),
      h('button', { type: 'button', class: 'noprint', onclick: () => window.print() }, t('report.print_pdf')),
      h('a', { class: 'button noprint', id: 'report-html', href: `/api/patients/${id}/progress.html`, target: '_blank', rel: 'noopener' }, t('report.printable_page')),
      h('a', { class: 'noprint', href: `#/patient/${id}` }, t('report.patient'))),
    h('p', { class: 'muted' }, `Allowed range ${lim.theta_min_deg} to ${lim.theta_max_deg} °, speed ≤ ${lim.speed_limit_deg_s} °/s, pressure ≤ ${lim.p_max_bar} bar. Generated ${when(rep.generated_at)}.`),
    h('div', { class: 'grid3' },
      h('section', { class: 'panel', 'aria-labelledby': 'r-range' }, h('h2', { id: 'r-range' }, t('report.range')), h('dl', { class: 'kv' },
        h('dt', {}, t('report.upper_bound_first_last_best')), h('dd', {}, `${fmt(range.first_max_deg)} / ${fmt(range.last_max_deg)} / ${fmt(range.best_max_deg)} °`),
        h('dt', {}, t('report.gain')), h('dd', { id: 'r-gain' }, range.gain_deg === null ? '–' : `${fmt(range.gain_deg)} °`),
        h('dt', {}, t('report.span_trend')), h('dd', {}, trend(range.span_trend_deg_per_session, '°/session')))),
      h('section', { class: 'panel', 'aria-labelledby': 'r-err' }, h('h2', { id: 'r-err' }, t('report.error_and_assistance')), h('dl', { class: 'kv' },
        h('dt', {}, t('report.rmse_last')), h('dd', {}, `${fmt(error.last_rmse_deg, 2)} °`),
        h('dt', {}, t('report.rmse_trend')), h('dd', {}, trend(error.rmse_trend_deg_per_session, '°/session', 4)),
        h('dt', {}, t('report.steady_state_trend')), h('dd', {}, trend(error.steady_state_trend_deg_per_session, '°/session', 4)),
        h('dt', {}, t('report.assistance_first_last')), h('dd', {}, `${pct(assistance.first)} / ${pct(assistance.last)}`),
        h('dt', {}, t('report.assistance_trend')), h('dd', {}, assistance.trend_per_session === null ? '–' : `${(assistance.trend_per_session * 100).toFixed(2)} %/session`))),
      h('section', { class: 'panel', 'aria-labelledby': 'r-adh' }, h('h2', { id: 'r-adh' }, t('report.adherence_and_safety')), h('dl', { class: 'kv' },
        h('dt', {}, t('report.sessions_recorded')), h('dd', { id: 'r-sessions' }, String(rep.sessions.length)),
        h('dt', {}, t('report.completed_scheduled_to_date')), h('dd', {}, `${adherence.completed} / ${adherence.scheduled_to_date} (${pct(adherence.rate)})`),
        h('dt', {}, t('report.safety_events')), h('dd', {}, `${ev.total} (${ev.unacknowledged} unacknowledged)`),
        h('dt', {}, t('report.loop_health_flags')), h('dd', {}, String(flagged.length)),
        h('dt', {}, t('report.outside_the_allowed_range')), h('dd', { id: 'r-outside' }, String(outside.length))))),
    outside.length ? h('section', { class: 'panel outside', 'aria-labelledby': 'r-out' }, h('h2', { id: 'r-out' }, t('report.sessions_outside_the_allowed_range')),
      h('ul', { class: 'flags', id: 'range-flags' }, outside.map(({ s, flags }) => h('li', {}, h('a', { href: `#/run/${s.run_id}` }, when(s.started_at)), `: ${flags.join('; ')}`)))) : '',
    h('section', { class: 'panel' }, h('h2', {}, t('report.range_achieved_per_session')), rangeBox),
    h('div', { class: 'grid2' },
      h('section', { class: 'panel' }, h('h2', {}, t('report.tracking_error_per_session')), errBox),
      h('section', { class: 'panel' }, h('h2', {}, t('report.assistance_share_per_session')), asstBox)),
    h('div', { class: 'grid2' },
      h('section', { class: 'panel', 'aria-labelledby': 'r-ev' }, h('h2', { id: 'r-ev' }, t('report.safety_events')),
        events.length ? h('table', {}, h('thead', {}, h('tr', {}, h('th', {}, t('report.when')), h('th', {}, t('report.kind')), h('th', {}, t('report.cause')), h('th', {}, t('report.acknowledged')))),
          h('tbody', {}, events.slice(0, 100).map((e) => h('tr', {}, h('td', {}, when(e.at)), h('td', {}, e.kind.replaceAll('_', ' ')), h('td', {}, e.cause_code), h('td', {}, e.acknowledged_at ? when(e.acknowledged_at) : 'no')))))
          : h('p', { class: 'muted' }, t('report.none')),
        Object.keys(ev.by_kind).length ? h('p', { class: 'muted' }, Object.entries(ev.by_kind).map(([k, n]) => `${k.replaceAll('_', ' ')}: ${n}`).join(' · ')) : ''),
      h('section', { class: 'panel', 'aria-labelledby': 'r-loop' }, h('h2', { id: 'r-loop' }, t('report.loop_health_flags')),
        flagged.length ? h('ul', { class: 'flags' }, flagged.slice(0, 100).map(({ r, flags }) => h('li', {}, h('a', { href: `#/run/${r.id}` }, `run ${r.id}`), ` (${when(r.started_at)}): ${flags.join('; ')}`)))
          : h('p', { class: 'muted' }, `No session missed a control period or ran late (p99 > ${LATE_US} µs).`))),
    reportSection(notes, goals),
    assessmentsSection(rep.assessments || {}),
    h('section', { class: 'panel', 'aria-labelledby': 'r-sess' }, h('h2', { id: 'r-sess' }, t('report.sessions')),
      h('table', { id: 'report-sessions' }, h('thead', {}, h('tr', {}, [t('report.started'), t('report.status'), t('report.plan'), t('report.range'), t('report.rmse'), t('report.steady_state'), t('report.assistance'), t('report.peak_p_bar')].map((c, i) => h('th', { class: i > 2 ? 'num' : '' }, c)))),
        h('tbody', {}, [...rep.sessions].reverse().map((s) => h('tr', { class: outsideIds.has(s.run_id) ? 'outside' : '' }, h('td', {}, h('a', { href: `#/run/${s.run_id}` }, when(s.started_at))), h('td', {}, badge(s.status)),
          h('td', {}, `${s.plan_id} v${s.version}`), h('td', { class: 'num', title: outsideIds.has(s.run_id) ? 'outside the allowed range' : null }, s.range_max_deg === null ? '–' : `${fmt(s.range_min_deg)} to ${fmt(s.range_max_deg)}${outsideIds.has(s.run_id) ? ' ⚠' : ''}`),
          h('td', { class: 'num' }, fmt(s.rmse_deg, 2)), h('td', { class: 'num' }, fmt(s.steady_state_error_deg, 2)), h('td', { class: 'num' }, pct(s.assistance_share)),
          h('td', { class: 'num' }, fmt(s.peak_pressure_bar, 2))))))));

  const time = { x: { time: true } };
  const legend = { live: false };
  const xAxis = axis('', { space: 70 });
  if (measured.length) {
    const allowed = measured.map(() => lim.theta_max_deg);
    const allowedMin = measured.map(() => lim.theta_min_deg);
    disposers.push(plot(rangeBox, { height: 240, scales: time, axes: [xAxis, axis('angle [°]')],
      series: [{}, series('upper bound', COLORS.actual, { points: { show: true, size: 4 } }), series('lower bound', '#7aa6d6', { points: { show: true, size: 3 } }),
        series('allowed max', COLORS.limit, { dash: [6, 4], width: 1 }), series('allowed min', COLORS.limit, { dash: [2, 3], width: 1 })],
      bands: [{ series: [1, 2], fill: COLORS.band }], legend }, [xs, measured.map((s) => s.range_max_deg), measured.map((s) => s.range_min_deg), allowed, allowedMin]).rehabDispose);
    disposers.push(plot(errBox, { height: 220, scales: time, axes: [xAxis, axis('error [°]')],
      series: [{}, series('RMSE', COLORS.second, { points: { show: true, size: 4 } }), series('steady-state', '#e08a2c', { points: { show: true, size: 3 } })], legend },
    [xs, measured.map((s) => s.rmse_deg), measured.map((s) => s.steady_state_error_deg)]).rehabDispose);
    disposers.push(plot(asstBox, { height: 220, scales: { ...time, y: { range: [0, 1] } }, axes: [xAxis, axis('share of p_max', { values: (u, v) => v.map((x) => `${Math.round(x * 100)}%`) })],
      series: [{}, series('assistance', COLORS.third, { points: { show: true, size: 4 } })], legend }, [xs, measured.map((s) => s.assistance_share)]).rehabDispose);
  } else {
    for (const b of [rangeBox, errBox, asstBox]) b.append(h('p', { class: 'muted' }, t('report.no_measured_session_yet')));
  }
  window.__rehab.marks.reportBuiltMs = performance.now() - t0;
  return () => disposers.forEach((d) => d());
}
