import { call, component } from '../api.js';
import { h, badge, when, fmt, pct, toast } from '../dom.js';
import { schemaField, showErrors } from '../forms.js';
import { goalsPanel } from './notes.js';
import { t } from '../i18n.js';

const DETAIL_KEYS = ['code', 'display_name', 'affected_side', 'notes'];
const LIMIT_KEYS = ['theta_min_deg', 'theta_max_deg', 'speed_limit_deg_s', 'p_max_bar'];

function patientForm(patient, ctx) {
  const creating = !patient;
  const comp = 'PatientCreate';
  const required = new Set(component(comp).required || []);
  const fields = {};
  for (const k of [...DETAIL_KEYS, ...LIMIT_KEYS]) {
    fields[k] = schemaField(comp, k, patient ? patient[k] : (k === 'affected_side' ? 'right' : undefined),
      { required: required.has(k), hint: '' }); // the caps are the server's (sessions_db.limits), not the schema's plausible bounds
  }
  const formErr = h('p', { class: 'formerr', role: 'alert' });
  const save = h('button', { type: 'submit', class: 'primary' }, creating ? t('pt.create') : t('pt.save'));
  const form = h('form', { class: 'panel', novalidate: true, 'aria-labelledby': 'pt-details' },
    h('h2', { id: 'pt-details' }, creating ? t('patients.new') : t('pt.details')),
    h('div', { class: 'fields' }, DETAIL_KEYS.filter((k) => k !== 'notes').map((k) => fields[k])),
    fields.notes,
    h('h3', {}, t('pt.limits')),
    h('p', { class: 'hint' }, t('pt.limitsHint')),
    h('div', { class: 'fields' }, LIMIT_KEYS.map((k) => fields[k])),
    formErr, h('div', { class: 'row end' }, save));
  form.addEventListener('submit', async (ev) => {
    ev.preventDefault();
    formErr.textContent = '';
    const body = {};
    for (const [k, w] of Object.entries(fields)) {
      const v = w.get();
      if (v !== undefined) body[k] = v;
      else if (k === 'notes' && !creating) body[k] = '';
    }
    save.disabled = true;
    try {
      if (creating) {
        const p = await call('POST /api/patients', { body });
        toast(t('pt.created', { code: p.code }));
        ctx.navigate(`#/patient/${p.id}`);
      } else {
        const changes = {};
        for (const [k, v] of Object.entries(body)) if (v !== patient[k]) changes[k] = v;
        const p = await call('PATCH /api/patients/{patient_id}', { path: { patient_id: patient.id }, body: changes });
        Object.assign(patient, p);
        for (const w of Object.values(fields)) w.setError('');
        toast('Saved.');
      }
    } catch (e) {
      formErr.textContent = showErrors(e, fields).join(' ');
    } finally { save.disabled = false; }
  });
  return form;
}

function blocksSummary(blocks) {
  return blocks.map((b) => b.kind.replaceAll('_', ' ')).join(' → ');
}

// What a proposal changes against the active version: "block 1 high_deg 14 → 16".
export function blocksDiff(from, to) {
  if (!from) return blocksSummary(to);
  const out = [];
  const n = Math.max(from.length, to.length);
  for (let i = 0; i < n; i++) {
    const a = from[i]; const b = to[i];
    if (!a) { out.push(`block ${i + 1} added (${b.kind})`); continue; }
    if (!b) { out.push(`block ${i + 1} removed (${a.kind})`); continue; }
    if (a.kind !== b.kind) { out.push(`block ${i + 1}: ${a.kind} → ${b.kind}`); continue; }
    for (const k of new Set([...Object.keys(a), ...Object.keys(b)])) {
      const x = JSON.stringify(a[k]); const y = JSON.stringify(b[k]);
      if (x !== y) out.push(`block ${i + 1} ${k} ${x ?? '–'} → ${y ?? '–'}`);
    }
  }
  return out.length ? out.join('; ') : 'no change to the blocks';
}

function plansSection(patient, plans, ctx, rerender) {
  const sec = h('section', { class: 'panel', 'aria-labelledby': 'pt-plans' },
    h('div', { class: 'row' }, h('h2', { id: 'pt-plans' }, t('pt.plans')), h('span', { class: 'spacer' }),
      h('a', { class: 'button primary', href: `#/plan/new/${patient.id}` }, t('plan.new'))));
  if (!plans.length) sec.append(h('p', { class: 'muted' }, t('pt.noPlan')));
  for (const plan of plans) {
    const proposed = plan.versions.filter((v) => v.status === 'proposed');
    const out = h('p', { class: 'muted', role: 'status' });
    const evaluate = h('button', { type: 'button', onclick: async () => {
      try {
        const d = await call('POST /api/plans/{plan_id}/progression', { path: { plan_id: plan.id } });
        out.textContent = d.proposed ? t('pt.proposed', { v: d.proposed.version, reason: d.reason }) : d.reason;
        if (d.proposed) rerender();
      } catch (e) { out.textContent = e.message; }
    } }, t('pt.evaluate'));
    const decide = (v, accept) => async () => {
      try {
        const path = { plan_id: plan.id, version: v.version };
        if (accept) await call('POST /api/plans/{plan_id}/versions/{version}/accept', { path });
        else await call('POST /api/plans/{plan_id}/versions/{version}/reject', { path });
        toast(accept ? t('pt.accepted', { v: v.version }) : t('pt.rejected', { v: v.version }));
        rerender();
      } catch (e) { out.textContent = e.message; }
    };
    sec.append(h('article', { class: 'block', 'data-plan': plan.id },
      h('header', {}, h('h3', {}, plan.name), h('span', { class: 'muted' }, `active version ${plan.active_version ?? '–'}`),
        h('a', { class: 'button', href: `#/plan/${plan.id}` }, t('pt.editPlan'))),
      proposed.map((v) => h('div', { class: 'panel proposal', 'data-proposal': v.version },
        h('b', {}, t('pt.proposal', { v: v.version })), ' ', h('span', {}, v.note || ''),
        h('p', { class: 'muted' }, blocksDiff((plan.versions.find((x) => x.status === 'active') || {}).blocks, v.blocks)),
        h('div', { class: 'row' },
          h('button', { type: 'button', class: 'primary', onclick: decide(v, true) }, t('pt.acceptProposal')),
          h('a', { class: 'button', href: `#/plan/${plan.id}/from/${v.version}` }, t('pt.editProposal')),
          h('button', { type: 'button', class: 'danger', onclick: decide(v, false) }, t('pt.reject'))))),
      h('table', {}, h('thead', {}, h('tr', {}, h('th', {}, t('pt.thVersion')), h('th', {}, t('pt.thStatus')), h('th', {}, t('pt.thBlocks')),
        h('th', {}, t('pt.thCreated')), h('th', {}, t('pt.thNote')))),
      h('tbody', {}, [...plan.versions].reverse().map((v) => h('tr', {},
        h('td', { class: 'num' }, `v${v.version}`), h('td', {}, badge(v.status)), h('td', {}, blocksSummary(v.blocks)),
        h('td', {}, when(v.created_at)), h('td', {}, v.note))))),
      h('div', { class: 'row' }, evaluate,
        h('a', { class: 'button', href: `#/schedule?patient=${patient.id}&plan=${plan.id}` }, t('pt.book'))), out));
  }
  return sec;
}

const FIRST = 20;
function historySection(runs) {
  const body = h('tbody');
  const more = h('button', { type: 'button', id: 'history-all' }, t('pt.showAll', { n: runs.length }));
  const paint = (all) => {
    body.replaceChildren(...(all ? runs : runs.slice(0, FIRST)).map(rowOf));
    more.hidden = all || runs.length <= FIRST;
  };
  more.addEventListener('click', () => paint(true));
  paint(false);
  return h('section', { class: 'panel', 'aria-labelledby': 'pt-history' }, h('h2', { id: 'pt-history' }, t('pt.history')),
    runs.length ? [h('table', {}, h('thead', {}, h('tr', {}, h('th', {}, t('pt.thStarted')), h('th', {}, t('pt.thStatus')),
      h('th', { class: 'num' }, t('pt.thRange')), h('th', { class: 'num' }, t('pt.thRmse')), h('th', { class: 'num' }, t('pt.thAssistance')), h('th', {}, ''))), body), more]
      : h('p', { class: 'muted' }, t('pt.noSessions')));
}

function rowOf(r) {
  return h('tr', { 'data-run': r.id },
      h('td', {}, when(r.started_at)), h('td', {}, badge(r.status)),
      h('td', { class: 'num' }, r.range_max_deg === null ? '–' : `${fmt(r.range_min_deg)}–${fmt(r.range_max_deg)}`),
      h('td', { class: 'num' }, fmt(r.rmse_deg, 2)), h('td', { class: 'num' }, pct(r.assistance_share)),
      h('td', {}, h('a', { href: `#/run/${r.id}` }, t('today.summary'))));
}

function eventsSection(events) {
  return h('section', { class: 'panel', 'aria-labelledby': 'pt-events' }, h('h2', { id: 'pt-events' }, t('pt.events')),
    events.length ? h('table', {}, h('thead', {}, h('tr', {}, h('th', {}, t('pt.thWhen')), h('th', {}, t('pt.thPriority')), h('th', {}, t('pt.thCause')), h('th', {}, t('pt.thAcknowledged')))),
      h('tbody', {}, events.slice(0, FIRST).map((e) => h('tr', {}, h('td', {}, when(e.at)), h('td', {}, e.priority), h('td', {}, `${e.cause_code} · ${e.message}`),
        h('td', {}, e.acknowledged_at ? when(e.acknowledged_at) : t('pt.no')))))) : h('p', { class: 'muted' }, t('pt.none')));
}

// Calibration: before the first session the arm is calibrated for the patient (about 30 s of gentle motion,
// started here and followed on the live page with its stop and E-STOP); the result in a therapist's words,
// and the warning of a later session that no longer matched it.
const SUMMARY_KEYS = ['arm', 'holding', 'valves', 'quality'];
function calibrationSection(patient, status, runs, ctx, rerender) {
  const therapyRuns = runs.filter((r) => r.kind === 'therapy');
  const out = h('p', { class: 'formerr', role: 'alert', id: 'cal-msg' });
  const latest = status.latest;
  const start = h('button', { type: 'button', class: latest ? '' : 'primary', id: 'btn-calibrate', onclick: async () => {
    out.textContent = '';
    start.disabled = true;
    try {
      const run = await call('POST /api/patients/{patient_id}/calibrations', { path: { patient_id: patient.id } });
      sessionStorage.setItem('rehab.run', String(run.id)); // the live page follows it (stop, E-STOP, heartbeats)
      toast(t('cal.started'));
      ctx.navigate('#/live');
    } catch (e) { out.textContent = e.message; } finally { start.disabled = false; }
  } }, latest ? t('cal.again') : t('cal.start'));
  const sec = h('section', { class: 'panel', 'aria-labelledby': 'pt-cal', id: 'calibration' },
    h('h2', { id: 'pt-cal' }, t('cal.title')));
  if (status.warning) {
    sec.append(h('div', { class: 'panel alarm', role: 'alert', id: 'cal-warning' }, h('b', {}, t('cal.mismatch')), ' ', status.warning.message));
  }
  if (!status.in_use && !therapyRuns.length) sec.append(h('p', { id: 'cal-step' }, t('cal.step')));
  const last = status.last_run;
  if (last && last.status === 'running') sec.append(h('p', { class: 'muted', role: 'status' }, t('cal.running'), ' ', h('a', { href: '#/live' }, t('cal.follow'))));
  else if (last && last.estimating) {
    sec.append(h('p', { class: 'muted', role: 'status', id: 'cal-estimating' }, t('cal.estimating')));
    setTimeout(() => { if (document.getElementById('cal-estimating')) rerender(); }, 2000);
  } else if (last && last.stored === false) sec.append(h('p', { class: 'muted', id: 'cal-none' }, t('cal.notStored', { reason: last.reason || '' })));
  if (latest) {
    sec.append(h('article', { class: 'block', 'data-calibration': latest.version },
      h('header', {}, h('h3', {}, t('cal.version', { v: latest.version, date: when(latest.created_at) })),
        latest.usable ? h('span', { class: 'badge completed' }, t('cal.usable')) : h('span', { class: 'badge stopped' }, t('cal.notUsable'))),
      latest.usable ? null : h('p', { class: 'formerr' }, latest.reason),
      h('ul', {}, SUMMARY_KEYS.filter((k) => latest.summary[k]).map((k) => h('li', {}, latest.summary[k])))));
    if (status.in_use && status.in_use.version !== latest.version) {
      sec.append(h('p', { class: 'muted' }, t('cal.inUse', { v: status.in_use.version, date: when(status.in_use.created_at) })));
    }
  } else if (!last || last.status !== 'running') sec.append(h('p', { class: 'muted' }, t('cal.none')));
  sec.append(h('div', { class: 'row' }, start), out);
  return sec;
}

// Assessments: the robot assesses the relaxed arm (passive range of motion, resistance to stretch) inside
// the patient's allowed range and speed cap; started here and followed on the live page like a session.
// The latest result of each kind in a therapist's words, and its trend over the usable results.
const ASSESSMENT_KINDS = ['prom', 'stretch'];
const TREND_QUANTITY = { prom: ['prom_range_deg', '°'], stretch: ['stretch_slope_nms_per_rad', ' N·m·s/rad'] };
const TREND_ROWS = 8;
function findingValue(a, quantity) {
  const f = (a.findings || []).find((x) => x.quantity === quantity);
  return f ? f.value : null;
}
export function assessmentResult(a) {
  const v = (q) => findingValue(a, q);
  if (a.kind === 'prom') {
    const lo = v('prom_extension_deg');
    const hi = v('prom_flexion_deg');
    if (lo === null || hi === null) return t('asm.prom.none');
    let out = t('asm.prom.result', { lo: fmt(lo, 0), hi: fmt(hi, 0), range: fmt(hi - lo, 0) });
    const atLimit = (a.findings || []).filter((f) => f.limited_by === 'limit').map((f) => t(`asm.end.${f.quantity.split('_')[1]}`));
    if (atLimit.length) out += ` · ${t('asm.prom.atLimit', { ends: atLimit.join(', ') })}`;
    return out;
  }
  const slope = v('stretch_slope_nms_per_rad');
  if (slope === null) return t('asm.stretch.none');
  let out = t('asm.stretch.result', { slope: fmt(slope, 2) });
  const thr = v('stretch_threshold_deg_s');
  if (thr !== null) out += ` ${t('asm.stretch.above', { speed: fmt(thr, 0) })}`;
  const c = v('stretch_catch_deg');
  out += ` · ${c !== null ? t('asm.stretch.catch', { angle: fmt(c, 0) }) : t('asm.stretch.noCatch')}`;
  return out;
}
function assessmentSection(patient, status, list, ctx, rerender) {
  const out = h('p', { class: 'formerr', role: 'alert', id: 'asm-msg' });
  const mass = h('input', { id: 'asm-limb-mass', name: 'limb_mass_kg', type: 'number', min: 0, max: 10, step: 'any', inputmode: 'decimal', placeholder: '0' });
  const sec = h('section', { class: 'panel', 'aria-labelledby': 'pt-asm', id: 'assessments' },
    h('h2', { id: 'pt-asm' }, t('asm.title')), h('p', { class: 'muted' }, t('asm.intro')));
  const buttons = ASSESSMENT_KINDS.map((kind) => {
    const b = h('button', { type: 'button', id: `btn-assess-${kind}`, onclick: async () => {
      out.textContent = '';
      const settings = {};
      if (mass.value !== '') {
        const m = Number(mass.value);
        if (!Number.isFinite(m) || m < 0 || m > 10) { out.textContent = t('asm.badMass'); return; }
        settings.limb_mass_kg = m;
      }
      buttons.forEach((x) => { x.disabled = true; });
      try {
        const run = await call('POST /api/patients/{patient_id}/assessments', { path: { patient_id: patient.id }, body: { kind, settings } });
        sessionStorage.setItem('rehab.run', String(run.id)); // the live page follows it (stop, E-STOP, heartbeats)
        toast(t('asm.started'));
        ctx.navigate('#/live');
      } catch (e) { out.textContent = e.message; } finally { buttons.forEach((x) => { x.disabled = false; }); }
    } }, t(`asm.start.${kind}`));
    return b;
  });
  for (const kind of ASSESSMENT_KINDS) {
    const last = status.last_runs[kind];
    const latest = status.latest[kind];
    const art = h('article', { class: 'block', 'data-assessment-kind': kind }, h('header', {}, h('h3', {}, t(`asm.kind.${kind}`))));
    if (last && last.status === 'running') art.append(h('p', { class: 'muted', role: 'status' }, t('asm.running'), ' ', h('a', { href: '#/live' }, t('cal.follow'))));
    else if (last && last.analysing) {
      art.append(h('p', { class: 'muted', role: 'status', id: `asm-analysing-${kind}` }, t('asm.analysing')));
      setTimeout(() => { if (document.getElementById(`asm-analysing-${kind}`)) rerender(); }, 2000);
    } else if (last && last.stored === false) art.append(h('p', { class: 'muted', id: `asm-none-${kind}` }, t('asm.notStored', { reason: last.reason || '' })));
    if (latest) {
      art.append(h('p', { 'data-assessment': latest.version },
        h('b', {}, assessmentResult(latest)), ' ',
        latest.usable ? h('span', { class: 'badge completed' }, t('cal.usable')) : h('span', { class: 'badge stopped' }, t('asm.notUsable')),
        h('br'), h('span', { class: 'muted' }, t('cal.version', { v: latest.version, date: when(latest.created_at) }))));
      if (!latest.usable) art.append(h('p', { class: 'formerr' }, latest.reason));
      const [q, unit] = TREND_QUANTITY[kind];
      const usable = list.filter((a) => a.kind === kind && a.usable);
      if (usable.length > 1) {
        art.append(h('table', { class: 'trend', 'data-trend': kind },
          h('caption', {}, t('asm.trend')),
          h('thead', {}, h('tr', {}, h('th', {}, t('pt.thWhen')), h('th', {}, t(`asm.quantity.${kind}`)))),
          h('tbody', {}, usable.slice(0, TREND_ROWS).map((a) => h('tr', {}, h('td', {}, when(a.created_at)), h('td', {}, fmt(findingValue(a, q), kind === 'prom' ? 0 : 2, unit)))))));
      }
    } else if (!last || last.status !== 'running') art.append(h('p', { class: 'muted' }, t('asm.noneYet')));
    sec.append(art);
  }
  sec.append(h('div', { class: 'row' }, h('label', { for: 'asm-limb-mass' }, t('asm.limbMass')), mass), h('div', { class: 'row' }, ...buttons), out);
  return sec;
}

export async function render(main, params, ctx) {
  if (ctx.page === 'patient-new') {
    main.append(h('div', { class: 'pagehead' }, h('h1', {}, t('patients.new')), h('a', { href: '#/today' }, t('pt.backToday'))), patientForm(null, ctx));
    return;
  }
  const id = Number(params[0]);
  const view = h('div');
  let goals = null; // built once the patient is known to be this clinician's
  const load = async () => {
    const [patient, plans, runs, events, calibration, assessment, assessments] = await Promise.all([
      call('GET /api/patients/{patient_id}', { path: { patient_id: id } }),
      call('GET /api/plans', { query: { patient_id: id } }),
      call('GET /api/runs', { query: { patient_id: id, limit: 200 } }),
      call('GET /api/patients/{patient_id}/events', { path: { patient_id: id }, query: { limit: 100 } }),
      call('GET /api/patients/{patient_id}/calibrations/status', { path: { patient_id: id } }),
      call('GET /api/patients/{patient_id}/assessments/status', { path: { patient_id: id } }),
      call('GET /api/patients/{patient_id}/assessments', { path: { patient_id: id } })]);
    goals = goals || goalsPanel(id);
    view.replaceChildren(
      h('div', { class: 'pagehead' }, h('h1', {}, `${patient.display_name}`), h('span', { class: 'muted' }, t('pt.codeSide', { code: patient.code, side: t(`patients.side.${patient.affected_side}`) })),
        h('span', { class: 'spacer' }), h('a', { class: 'button', href: `#/report/${id}` }, t('pt.report'))),
      h('div', { class: 'grid2' }, h('div', {}, patientForm(patient, ctx), eventsSection(events)),
        h('div', {}, calibrationSection(patient, calibration, runs, ctx, load), plansSection(patient, plans, ctx, load), goals,
          assessmentSection(patient, assessment, assessments, ctx, load),
          historySection(runs.filter((r) => r.kind === 'therapy')))));
  };
  await load();
  main.append(view);
}
