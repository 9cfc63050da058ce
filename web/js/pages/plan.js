// Plan editor: blocks (add, reorder, remove) with their parameters and speed limits, the progression rule,
// a live preview of θ_d(t) and speed from POST /api/plans/preview (the unsaved plan body against the patient's
// limits, re-run as fields change, also before the plan is first saved), API
// validation errors beside the field they name, and playback of the plan on the simulated arm (3D view).
import { call, component, blockKinds, ApiError } from '../api.js';
import { h, field, toast, debounce, fmt, clear, statusText } from '../dom.js';
import { schemaField, showErrors, label } from '../forms.js';
import { plot, axis, series, COLORS } from '../charts.js';
import { link, viewerUrl, MOVING } from '../live.js';
import { plain, plainField } from '../messages.js';
import { t } from '../i18n.js';

const kindName = (kind) => { const k = `plan.kind.${kind}`; const s = t(k); return s !== k ? s : kind; };
const PARAMS = ['low_deg', 'high_deg', 'center_deg', 'amplitude_deg', 'base_high_deg', 'extended_high_deg', 'angle_deg',
  'levels_deg', 'frequency_hz', 'period_s', 'cycles', 'cycles_per_step', 'hold_s', 'hold_fraction', 'ramp_fraction',
  'saturation', 'duration_s', 'after_sessions', 'max_steady_state_error_deg', 'max_assistance_share', 'extend_deg',
  'repetitions', 'speed_limit_deg_s'];
const rank = (k) => (PARAMS.includes(k) ? PARAMS.indexOf(k) : PARAMS.length);
// parameters that are angles the arm goes to: their hint is the patient's allowed range, not the API's bounds
const ANGLES = new Set(['low_deg', 'high_deg', 'center_deg', 'angle_deg', 'levels_deg', 'base_high_deg', 'extended_high_deg']);
const ORDER = ['convex', 'stepped_square', 'trapezoid', 'saturated_sinusoid', 'sinusoid', 'range_extension', 'hold'];

export function defaultBlock(kind, patient) {
  const lo = Math.min(Math.max(patient.theta_min_deg, 0) + 2, patient.theta_max_deg - 2);
  const hi = Math.max(lo + 1, Math.min(lo + 12, patient.theta_max_deg - 1));
  const r = (x) => Math.round(x * 10) / 10;
  switch (kind) {
    case 'convex': return { kind, low_deg: r(lo), high_deg: r(hi), period_s: 10, cycles: 2 };
    case 'trapezoid': return { kind, low_deg: r(lo), high_deg: r(hi), frequency_hz: 0.1, cycles: 2 };
    case 'saturated_sinusoid': return { kind, low_deg: r(lo), high_deg: r(hi), frequency_hz: 0.1, cycles: 2, saturation: 1 };
    case 'sinusoid': return { kind, center_deg: r((lo + hi) / 2), amplitude_deg: r((hi - lo) / 2), frequency_hz: 0.1, cycles: 2 };
    case 'stepped_square': return { kind, low_deg: r(lo), levels_deg: [r(lo + (hi - lo) / 3), r(lo + (2 * (hi - lo)) / 3), r(hi)], hold_s: 2 };
    case 'range_extension': return { kind, low_deg: r(lo), base_high_deg: r(hi - 2), extended_high_deg: r(hi), period_s: 10, cycles_per_step: 1 };
    default: return { kind: 'hold', angle_deg: r(lo), duration_s: 2 };
  }
}

// Where a message of Sequence.validate / block construction points: {block, key}.
export function locate(msg) {
  let m = msg.match(/(?:ramp into )?block (\d+) \((\w+)\): (\w+?)(?:\[\d+\])?=/);
  if (m) return { block: Number(m[1]), key: m[3] };
  m = msg.match(/(ramp into )?block (\d+) \((\w+)\): peak (speed|acceleration)/);
  if (m) return { block: Number(m[2]), key: m[4] === 'speed' ? 'speed_limit_deg_s' : null };
  m = msg.match(/blocks\[(\d+)\]: (?:\w+: )?(\w+?)(?:\[\d+\])?=/);
  if (m) return { block: Number(m[1]), key: m[2] };
  m = msg.match(/blocks\[(\d+)\]/);
  if (m) return { block: Number(m[1]), key: null };
  return null;
}

export async function render(main, params, ctx) {
  const creating = ctx.page === 'plan-new';
  let plan = null;
  let patient;
  let fromVersion = null;
  if (creating) {
    patient = await call('GET /api/patients/{patient_id}', { path: { patient_id: Number(params[0]) } });
  } else {
    plan = await call('GET /api/plans/{plan_id}', { path: { plan_id: Number(params[0]) } });
    patient = await call('GET /api/patients/{patient_id}', { path: { patient_id: plan.patient_id } });
    if (params[1]) fromVersion = plan.versions.find((v) => v.version === Number(params[1])) || null;
  }
  const base = fromVersion || (plan && (plan.versions.find((v) => v.status === 'active') || plan.versions[plan.versions.length - 1]));
  let blocks = base ? base.blocks.map((b) => ({ ...b })) : [defaultBlock('convex', patient)];
  const kinds = blockKinds();
  const disposers = [];

  // -- form: name, note, progression rule ---------------------------------------------------------------
  const nameF = schemaField('PlanCreate', 'name', plan ? plan.name : 'Range of motion', { required: true });
  const noteF = schemaField('PlanVersionCreate', 'note', fromVersion ? `edited proposal v${fromVersion.version}` : '');
  const rule = base && base.progression ? base.progression : null;
  const ruleOn = h('input', { type: 'checkbox', id: 'rule-on', checked: !!rule });
  const ruleFields = {};
  for (const k of Object.keys(component('ProgressionRule').properties).sort((a, c) => rank(a) - rank(c))) {
    ruleFields[k] = schemaField('ProgressionRule', k, rule ? rule[k] : component('ProgressionRule').properties[k].default);
  }
  const ruleBox = h('div', { class: 'fields' }, Object.values(ruleFields));
  const syncRule = () => { ruleBox.hidden = !ruleOn.checked; };
  ruleOn.addEventListener('change', syncRule);
  syncRule();

  // -- blocks ---------------------------------------------------------------------------------------------
  const blocksEl = h('div', { class: 'blocks', 'aria-label': t('plan.blocks') });
  let blockFields = []; // per block: {key: wrapper}
  const collect = () => blocks.map((b, i) => {
    const out = { kind: b.kind };
    for (const [k, w] of Object.entries(blockFields[i] || {})) { const v = w.get(); if (v !== undefined) out[k] = v; }
    return out;
  });
  const paintBlocks = (focusSel = null) => {
    clear(blocksEl);
    blockFields = [];
    blocks.forEach((b, i) => {
      const comp = kinds[b.kind];
      const schemaB = component(comp);
      const req = new Set(schemaB.required || []);
      const keys = Object.keys(schemaB.properties).filter((k) => k !== 'kind').sort((a, c) => rank(a) - rank(c));
      const fields = {};
      const hintFor = (k) => (ANGLES.has(k) ? t('hint.range', { lo: patient.theta_min_deg, hi: patient.theta_max_deg })
        : k === 'speed_limit_deg_s' ? t('hint.speed', { cap: patient.speed_limit_deg_s }) : null);
      for (const k of keys) fields[k] = schemaField(comp, k, b[k], { required: req.has(k), hint: hintFor(k) });
      blockFields.push(fields);
      const n = blocks.length;
      const title = `${i + 1}. ${kindName(b.kind)}`;
      blocksEl.append(h('article', { class: 'block', 'data-block': i, 'aria-label': t('plan.blockLabel', { n: i + 1, kind: b.kind }) },
        h('header', {}, h('h3', {}, title),
          h('button', { type: 'button', 'aria-label': t('plan.moveUp', { n: i + 1 }), disabled: i === 0, 'data-act': 'up', onclick: () => move(i, -1) }, '↑'),
          h('button', { type: 'button', 'aria-label': t('plan.moveDown', { n: i + 1 }), disabled: i === n - 1, 'data-act': 'down', onclick: () => move(i, 1) }, '↓'),
          h('button', { type: 'button', class: 'danger', 'aria-label': t('plan.removeN', { n: i + 1 }), disabled: n === 1, 'data-act': 'remove', onclick: () => remove(i) }, t('plan.remove'))),
        h('div', { class: 'fields' }, Object.values(fields))));
    });
    if (focusSel) { const el = blocksEl.querySelector(focusSel); if (el) el.focus(); }
  };
  const move = (i, d) => {
    blocks = collect();
    const j = i + d;
    [blocks[i], blocks[j]] = [blocks[j], blocks[i]];
    paintBlocks(`[data-block="${j}"] [data-act="${d < 0 ? 'up' : 'down'}"]:not([disabled])`);
    schedulePreview();
  };
  const remove = (i) => {
    blocks = collect();
    blocks.splice(i, 1);
    paintBlocks(`[data-block="${Math.max(0, i - 1)}"] input`);
    schedulePreview();
  };
  const addKind = h('select', { id: 'add-kind' }, ORDER.filter((k) => kinds[k]).map((k) => h('option', { value: k }, kindName(k))));
  const addBtn = h('button', { type: 'button', onclick: () => {
    blocks = collect();
    blocks.push(defaultBlock(addKind.value, patient));
    paintBlocks(`[data-block="${blocks.length - 1}"] input`);
    schedulePreview();
  } }, t('plan.addBlock'));
  blocksEl.addEventListener('input', () => schedulePreview());
  paintBlocks();

  // -- preview ----------------------------------------------------------------------------------------------
  const status = h('p', { class: 'preview-status', role: 'status', 'aria-live': 'polite', id: 'preview-status' });
  const plotBox = h('div', { class: 'plot-box', id: 'preview-plot', role: 'img', 'aria-label': t('plan.previewLabel') });
  const facts = h('dl', { class: 'kv', id: 'preview-facts' });
  let u = null;
  let previewSeq = 0;
  const L = patient;
  const clearBlockErrors = () => { for (const f of blockFields) for (const w of Object.values(f)) w.setError(''); };
  const markProblem = (msg, block = null) => {
    const at = locate(msg);
    const bi = block ?? (at && at.block);
    if (at && blockFields[bi]) {
      const w = at.key && blockFields[bi][at.key];
      if (w && !w.input.getAttribute('aria-invalid')) w.setError(plain(block === null ? msg : renumber(msg, block)));
      return true;
    }
    return false;
  };
  // a message about block 0 of a one-block preview, about block `i` of this plan
  const renumber = (msg, i) => msg.replace(/^(ramp into )?block 0 \(/, (_, r) => `${r || ''}block ${i} (`).replace(/^blocks\[0\]/, `blocks[${i}]`);
  // The whole plan's preview stops at its first problem: each block is also previewed alone, so that every
  // block's problem is shown at once (beside its field and in the status line).
  const blockProblems = async (body) => {
    if (body.blocks.length < 2) return [];
    const each = await Promise.allSettled(body.blocks.map((blk) => call('POST /api/plans/preview', { body: { ...body, blocks: [blk] } })));
    const out = [];
    each.forEach((r, i) => {
      if (r.status === 'fulfilled' && !r.value.within_limits && r.value.problem) out.push(renumber(r.value.problem, i));
      if (r.status === 'rejected' && r.reason instanceof ApiError && r.reason.status === 422) {
        for (const f of r.reason.fields()) if (!f.path.length || f.path[0] !== 'blocks') out.push(renumber(f.msg, i));
      }
    });
    return out;
  };
  const runPreview = async () => {
    const seq = ++previewSeq;
    const body = { patient_id: patient.id, blocks: collect(), dt_s: 0.02 };
    try {
      const r = await call('POST /api/plans/preview', { body });
      if (seq !== previewSeq) return;
      clearBlockErrors();
      plotBox.classList.remove('stale');
      facts.classList.remove('stale');
      const lim = r.patient_limits;
      const n = r.t_s.length;
      const data = [r.t_s, r.theta_deg, r.dtheta_deg_s, new Array(n).fill(lim.theta_min_deg), new Array(n).fill(lim.theta_max_deg),
        new Array(n).fill(lim.speed_limit_deg_s), new Array(n).fill(-lim.speed_limit_deg_s)];
      if (!u) {
        u = plot(plotBox, {
          height: 260,
          scales: { x: { time: false }, deg: {}, speed: {} },
          axes: [axis('time [s]'), axis('θd [°]', { scale: 'deg' }), axis('speed [°/s]', { scale: 'speed', side: 1, grid: { show: false } })],
          series: [{ label: 't [s]' }, series('θd [°]', COLORS.desired, { scale: 'deg' }),
            series('speed [°/s]', COLORS.speed, { scale: 'speed', width: 1.5 }),
            series('range min', COLORS.limit, { scale: 'deg', dash: [6, 4], width: 1 }),
            series('range max', COLORS.limit, { scale: 'deg', dash: [6, 4], width: 1 }),
            series('speed cap', '#d39a4a', { scale: 'speed', dash: [2, 4], width: 1 }),
            series('−speed cap', '#d39a4a', { scale: 'speed', dash: [2, 4], width: 1 })],
          legend: { live: false },
        }, data);
        disposers.push(() => u.rehabDispose());
      } else u.setData(data);
      facts.replaceChildren(
        h('dt', {}, t('plan.duration')), h('dd', {}, `${fmt(r.duration_s, 1)} s`),
        h('dt', {}, t('plan.range')), h('dd', {}, t('plan.rangeValue', { lo: fmt(r.range_deg[0]), hi: fmt(r.range_deg[1]), min: L.theta_min_deg, max: L.theta_max_deg })),
        h('dt', {}, t('plan.peakSpeed')), h('dd', {}, t('plan.peakSpeedValue', { v: fmt(r.peak_speed_deg_s), cap: L.speed_limit_deg_s })));
      if (r.within_limits) { status.className = 'preview-status ok'; status.textContent = t('preview.ok'); }
      else {
        const all = [r.problem || '', ...(await blockProblems(body))].filter(Boolean);
        if (seq !== previewSeq) return;
        const shown = [...new Set(all.map((m) => plain(m)))];
        status.className = 'preview-status formerr';
        status.textContent = t('preview.outside', { problems: shown.join(' · ') });
        for (const m of all) markProblem(m);
      }
    } catch (e) {
      if (seq !== previewSeq) return;
      clearBlockErrors();
      plotBox.classList.add('stale'); // the plot shows the last valid plan, not this one
      facts.classList.add('stale');
      if (e instanceof ApiError && e.status === 422) {
        const left = [];
        for (const f of e.fields()) {
          const [top, i, key] = f.path;
          if (top === 'blocks' && typeof i === 'number' && blockFields[i] && key && blockFields[i][key]) {
            blockFields[i][key].setError(plainField(f));
            left.push(`${t('msg.blockN', { n: i + 1 })}, ${label(key, 'Block').replace(/\s*\[[^\]]*\]$/, '')}: ${plainField(f)}`);
          } else { markProblem(f.msg); left.push(plain(f.msg)); }
        }
        status.className = 'preview-status formerr';
        status.textContent = t('preview.invalid', { problems: left.length ? [...new Set(left)].join(' · ') : t('preview.marked') });
      } else { status.className = 'preview-status formerr'; status.textContent = e.message; }
    }
  };
  const schedulePreview = debounce(runPreview, 250);

  // -- 3D playback on the simulated arm (POST /api/engine/demo-run: the live engine's code, no session) ----
  let loadingViewer = false;
  const viewerBox = h('div', { class: 'viewer-off', id: 'plan-viewer' }, t('plan.viewerHint'));
  const playBtn = h('button', { type: 'button', onclick: async () => {
    const e = link.engine;
    if (!e || e.arm !== 'sim') { toast(t('plan.needsSim')); return; }
    if (!['idle', 'armed'].includes(e.state)) { toast(t('plan.needsIdle', { state: statusText(e.state) })); return; }
    try {
      // load the 3D view first, with the arm at rest: loading it holds this page for a moment, which must
      // not delay the heartbeat (WDG-4) of the playback
      if (e.viewer && e.viewer.port && !document.getElementById('plan-viewer-frame')) {
        const frameEl = h('iframe', { class: 'viewer', id: 'plan-viewer-frame', title: '3D view of the arm (viser)', src: viewerUrl(e.viewer) });
        const loaded = new Promise((res) => frameEl.addEventListener('load', res, { once: true }));
        viewerBox.replaceWith(frameEl);
        loadingViewer = true; paintPlay();
        await Promise.race([loaded, new Promise((res) => setTimeout(res, 15000))]);
        await new Promise((res) => setTimeout(res, 1000));
        loadingViewer = false; paintPlay();
      }
      await call('POST /api/engine/demo-run', { body: { plan: { blocks: collect(), start_deg: null },
        limits: { theta_min_deg: L.theta_min_deg, theta_max_deg: L.theta_max_deg, speed_limit_deg_s: L.speed_limit_deg_s, p_max_bar: Math.min(L.p_max_bar, 6) } } });
      toast(t('plan.playing'));
    } catch (err) { loadingViewer = false; paintPlay(); toast(err.message); }
  } }, t('plan.play'));
  // Stop ends the playback as the live page's Stop does (stop port first, then the acknowledged REST stop):
  // both muscles vent, the engine goes back to idle, nothing latches (the E-STOP stays for emergencies)
  const playStopBtn = h('button', { type: 'button', id: 'play-stop', disabled: true, onclick: async () => {
    playStopBtn.disabled = true;
    try {
      link.stopFast('clinician');
      await call('POST /api/engine/stop', { body: { reason: 'clinician' } });
      toast(t('plan.playStopped'));
    } catch (err) { toast(err.message); }
    link.poll();
  } }, t('plan.stop'));
  const paintPlay = () => {
    const st = link.state;
    playStopBtn.disabled = !['running', 'paused'].includes(st);
    playBtn.disabled = loadingViewer || MOVING.has(st);
  };
  disposers.push(link.on((kind) => { if (kind === 'state' || kind === 'engine') paintPlay(); }));
  paintPlay();

  // -- save -------------------------------------------------------------------------------------------------
  const formErr = h('p', { class: 'formerr', role: 'alert', id: 'plan-error' });
  const saveBtn = h('button', { type: 'submit', class: 'primary' }, creating ? t('plan.create') : t('plan.saveVersion'));
  const form = h('form', { novalidate: true, class: 'panel' },
    h('div', { class: 'fields' }, nameF, noteF),
    h('h2', {}, t('plan.blocks')), blocksEl,
    h('div', { class: 'row gap-top' }, field(t('plan.kindToAdd'), addKind, { cls: 'field inline' }), addBtn),
    h('h2', { class: 'gap-top' }, h('label', { for: 'rule-on', class: 'h2label' }, ruleOn, ` ${t('plan.rule')}`)),
    h('p', { class: 'hint' }, t('plan.ruleHint')),
    ruleBox, formErr, h('div', { class: 'row end' }, h('a', { href: `#/patient/${patient.id}` }, t('plan.cancel')), saveBtn));
  form.addEventListener('submit', async (ev) => {
    ev.preventDefault();
    formErr.textContent = '';
    const body = { blocks: collect(), note: noteF.get() || '' };
    if (ruleOn.checked) {
      body.progression = {};
      for (const [k, w] of Object.entries(ruleFields)) { const v = w.get(); if (v !== undefined) body.progression[k] = v; }
    }
    saveBtn.disabled = true;
    try {
      if (creating) {
        const p = await call('POST /api/plans', { body: { ...body, patient_id: patient.id, name: nameF.get() } });
        toast(t('plan.created', { v: p.active_version }));
        ctx.navigate(`#/plan/${p.id}`);
      } else {
        if (nameF.get() && nameF.get() !== plan.name) await call('PATCH /api/plans/{plan_id}', { path: { plan_id: plan.id }, body: { name: nameF.get() } });
        const v = await call('POST /api/plans/{plan_id}/versions', { path: { plan_id: plan.id }, body });
        toast(t('plan.saved', { v: v.version }));
        ctx.navigate(`#/plan/${plan.id}`);
      }
    } catch (e) {
      clearBlockErrors();
      const left = [];
      for (const f of e.fields ? e.fields() : []) {
        const [top, i, key] = f.path;
        if (top === 'blocks' && typeof i === 'number' && blockFields[i]) {
          const k = key || (locate(f.msg) || {}).key;
          if (k && blockFields[i][k]) { blockFields[i][k].setError(key ? plainField(f) : plain(f.msg)); continue; }
        }
        if (top === 'progression' && ruleFields[i]) { ruleFields[i].setError(plainField(f)); continue; }
        if (top === 'name') { nameF.setError(plainField(f)); continue; }
        if (!markProblem(f.msg)) left.push(plain(f.msg)); else continue;
      }
      formErr.textContent = left.length ? left.join(' ') : (e.fields && e.fields().length ? t('plan.correctFields') : e.message);
      const bad = form.querySelector('[aria-invalid="true"]');
      if (bad) bad.focus();
    } finally { saveBtn.disabled = false; }
  });

  main.append(
    h('div', { class: 'pagehead' }, h('h1', {}, creating ? t('plan.new') : t('plan.title', { name: plan.name })),
      h('span', { class: 'muted' }, t('plan.patientLine', { name: patient.display_name, code: patient.code, lo: patient.theta_min_deg, hi: patient.theta_max_deg, cap: patient.speed_limit_deg_s })),
      plan ? h('span', { class: 'muted' }, fromVersion ? `· ${t('plan.editingProposal', { v: fromVersion.version })}` : `· ${t('plan.fromVersion', { v: base ? base.version : '–' })}`) : '',
      h('span', { class: 'spacer' }), h('a', { href: `#/patient/${patient.id}` }, t('plan.back'))),
    h('div', { class: 'editor' }, form,
      h('div', { class: 'sticky' },
        h('section', { class: 'panel', 'aria-labelledby': 'pv-h' }, h('h2', { id: 'pv-h' }, t('plan.preview')), status, plotBox, facts),
        h('section', { class: 'panel' }, h('div', { class: 'row' }, h('h2', {}, t('plan.playback')), h('span', { class: 'spacer' }), playBtn, playStopBtn), viewerBox))));
  await runPreview();
  return () => disposers.forEach((d) => d());
}
