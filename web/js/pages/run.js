// Session summary: outcome, per-block metrics, loop timing, fault record, the recorded angle and pressures
// (telemetry CSV decimated to 50 Hz), CSV export of the full-rate telemetry.
import { call } from '../api.js';
import { t } from '../i18n.js';
import { h, badge, when, clock, fmt, pct } from '../dom.js';
import { timingProblems } from '../health.js';
import { causeText } from '../causes.js';
import { noteForm } from './notes.js';
import { plot, axis, series, COLORS } from '../charts.js';

export function parseCsv(text) {
  const lines = text.trim().split('\n');
  const names = lines.shift().split(',');
  const cols = Object.fromEntries(names.map((n) => [n, new Array(lines.length)]));
  lines.forEach((line, i) => { const v = line.split(','); names.forEach((n, j) => { cols[n][i] = Number(v[j]); }); });
  return cols;
}

export async function render(main, params) {
  const id = Number(params[0]);
  const [run, metrics] = await Promise.all([call('GET /api/runs/{run_id}', { path: { run_id: id } }),
    call('GET /api/runs/{run_id}/metrics', { path: { run_id: id } })]);
  const [patient, notes] = await Promise.all([call('GET /api/patients/{patient_id}', { path: { patient_id: run.patient_id } }),
    call('GET /api/patients/{patient_id}/notes', { path: { patient_id: run.patient_id } })]);
  const note = notes.find((n) => n.run_id === run.id) || null;
  const disposers = [];
  const csvUrl = `/api/runs/${id}/telemetry.csv`;
  const dur = run.started_at && run.ended_at ? (new Date(run.ended_at) - new Date(run.started_at)) / 1000 : null;
  const tim = run.timing_summary || {};
  const problems = timingProblems(tim, { status: run.status });
  const fr = run.fault_record;
  const blocks = metrics.filter((m) => m.repetition === null);
  const reps = metrics.filter((m) => m.repetition !== null);
  const angleBox = h('div', { class: 'plot-box', id: 'run-angle', role: 'img', 'aria-label': 'Recorded desired and actual angle' });
  const pressBox = h('div', { class: 'plot-box', id: 'run-pressure', role: 'img', 'aria-label': t('run.recorded_pressures') });
  const plotNote = h('p', { class: 'muted', role: 'status' });
  main.append(
    h('div', { class: 'pagehead' }, h('h1', {}, run.kind === 'calibration' ? t('live.calibration_run', { id: run.id }) : run.kind === 'assessment' ? t('live.assessment_run', { id: run.id }) : `Session summary: run ${run.id}`), badge(run.status),
      h('span', { class: 'muted' }, `${patient.display_name} (${patient.code}) · ${when(run.started_at)}`),
      h('span', { class: 'spacer' }), h('a', { class: 'button noprint', href: csvUrl, download: `run-${id}-telemetry.csv`, id: 'run-csv' }, t('run.export_telemetry_csv')),
      h('a', { class: 'button noprint', href: `#/report/${patient.id}` }, t('run.progress_report')), h('a', { class: 'noprint', href: `#/patient/${patient.id}` }, t('run.patient'))),
    h('div', { class: 'grid3' },
      h('section', { class: 'panel' }, h('h2', {}, t('run.outcome')), h('dl', { class: 'kv' },
        h('dt', {}, t('run.status')), h('dd', {}, run.status.replaceAll('_', ' ')), h('dt', {}, t('run.duration')), h('dd', {}, dur === null ? '–' : `${fmt(dur, 1)} s`),
        h('dt', {}, t('run.samples')), h('dd', {}, String(run.samples)), h('dt', {}, t('run.range')), h('dd', {}, run.range_max_deg === null ? '–' : `${fmt(run.range_min_deg)} to ${fmt(run.range_max_deg)} °`),
        h('dt', {}, 'RMSE'), h('dd', {}, `${fmt(run.rmse_deg, 2)} °`), h('dt', {}, t('run.steady_state_error')), h('dd', {}, `${fmt(run.steady_state_error_deg, 2)} °`),
        h('dt', {}, t('run.assistance')), h('dd', {}, pct(run.assistance_share)), h('dt', {}, t('run.peak_pressure')), h('dd', {}, `${fmt(run.peak_pressure_bar, 2)} bar`))),
      h('section', { class: 'panel', id: 'run-loop' }, h('h2', {}, t('run.loop_health')),
        h('p', { class: problems.length ? 'formerr' : 'ok', id: 'run-loop-verdict' }, problems.length
          ? `The control loop did not keep time: ${problems.join(', ')}.`
          : `The control loop kept every ${fmt(1000 / (tim.rate_hz || 1000), 0)} ms period.`),
        h('dl', { class: 'kv' },
          h('dt', {}, t('run.control_periods')), h('dd', {}, tim.periods === undefined ? '–' : `${Number(tim.periods).toLocaleString()} at ${fmt(tim.rate_hz, 0)} per second`),
          h('dt', {}, t('run.lateness_typical_worst_1')), h('dd', {}, `${fmt(tim.lateness_p50_us, 0)} / ${fmt(tim.lateness_p99_us, 0)} µs`),
          h('dt', {}, t('run.missed_periods')), h('dd', {}, String(tim.missed_periods ?? '–')))),
      h('section', { class: 'panel', id: 'run-safety' }, h('h2', {}, t('run.safety')), fr
        ? [h('p', { class: 'formerr' }, `Stopped because ${causeText(fr.cause)}${fr.safety_id ? ` (${fr.safety_id})` : ''}.`),
          h('dl', { class: 'kv' },
            h('dt', {}, t('run.when')), h('dd', {}, Number.isFinite(fr.t_s) ? `${fmt(fr.t_s, 1)} s after the start${fr.utc ? ` (${clock(fr.utc)})` : ''}` : (fr.utc ? clock(fr.utc) : '–')),
            h('dt', {}, t('run.both_muscles_vented')), h('dd', {}, fr.periods_to_vent >= 0 ? `within ${fmt(fr.periods_to_vent * 1000 / (tim.rate_hz || 1000), 0)} ms` : 'not seen in the record'),
            fr.value !== undefined && fr.value !== null && fr.cause !== 'estop' ? [h('dt', {}, t('run.measured_value')), h('dd', {}, fmt(fr.value, 2))] : '')]
        : h('p', { class: 'ok' }, t('run.no_safety_stop_in_this_session')))),
    noteForm(patient.id, run.id, note),
    h('section', { class: 'panel' }, h('h2', {}, t('run.recorded_angle')), plotNote, angleBox, h('h2', {}, t('run.recorded_pressures')), pressBox),
    h('section', { class: 'panel' }, h('h2', {}, t('run.per_block')),
      blocks.length ? h('table', {}, h('thead', {}, h('tr', {}, ['Block', 'Kind', 'Reps', 'Range [°]', 'RMSE [°]', 'Steady-state [°]', 'Rise [s]', 'Overshoot', 'Peak p [bar]', t('run.assistance')].map((c, i) => h('th', { class: i > 1 ? 'num' : '' }, c)))),
        h('tbody', {}, blocks.map((m) => h('tr', {}, h('td', {}, String(m.block_index + 1)), h('td', {}, m.kind.replaceAll('_', ' ')),
          h('td', { class: 'num' }, String(reps.filter((r) => r.block_index === m.block_index).length)),
          h('td', { class: 'num' }, m.range_max_deg === null ? '–' : `${fmt(m.range_min_deg)}–${fmt(m.range_max_deg)}`),
          h('td', { class: 'num' }, fmt(m.rmse_deg, 2)), h('td', { class: 'num' }, fmt(m.steady_state_error_deg, 2)), h('td', { class: 'num' }, fmt(m.rise_time_s, 2)),
          h('td', { class: 'num' }, m.overshoot_pct === null ? '–' : `${fmt(m.overshoot_pct, 1)} %`), h('td', { class: 'num' }, fmt(m.peak_pressure_bar, 2)),
          h('td', { class: 'num' }, pct(m.assistance_share))))))
        : h('p', { class: 'muted' }, t('run.no_metrics_the_session_recorded_no_plan_samples'))));
  try {
    const r = await call('GET /api/runs/{run_id}/telemetry.csv', { path: { run_id: id }, query: { every: 20 }, raw: true });
    const cols = parseCsv(await r.text());
    if (cols.t_s && cols.t_s.length > 1) {
      const uA = plot(angleBox, { height: 240, scales: { x: { time: false } }, axes: [axis('time [s]'), axis('angle [°]')],
        series: [{ label: 't [s]' }, series('θd desired', COLORS.desired), series('θ actual', COLORS.actual)] }, [cols.t_s, cols.theta_d_deg, cols.theta_deg]);
      const uP = plot(pressBox, { height: 200, scales: { x: { time: false }, y: { range: [0, 6] } }, axes: [axis('time [s]'), axis('pressure [bar]')],
        series: [{ label: 't [s]' }, series('p1 biceps', COLORS.p1), series('p2 triceps', COLORS.p2)] }, [cols.t_s, cols.p1_bar, cols.p2_bar]);
      disposers.push(() => uA.rehabDispose(), () => uP.rehabDispose());
      plotNote.textContent = `${cols.t_s.length} points (every 20th sample of the 1 kHz recording).`;
    } else plotNote.textContent = t('run.no_telemetry_was_recorded');
  } catch (e) { plotNote.textContent = `Telemetry: ${e.message}`; }
  return () => disposers.forEach((d) => d());
}
