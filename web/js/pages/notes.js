// Session notes (pain, fatigue 0-10, comment) and therapy goals with goal attainment scaling (-2 … +2):
// the forms of the run summary and the patient page, and their part of the progress report.
import { call } from '../api.js';
import { t } from '../i18n.js';
import { h, field, toast, when, fmt } from '../dom.js';
import { showErrors } from '../forms.js';

export const GAS = [
  ['-2', 'much less than expected'], ['-1', 'less than expected'], ['0', 'expected outcome'],
  ['1', 'more than expected'], ['2', 'much more than expected']];
const scoreText = (s) => (s === null || s === undefined ? 'not rated' : `${s > 0 ? '+' : ''}${s} (${GAS.find(([k]) => Number(k) === s)[1]})`);

const scale = (name, value) => h('input', { name, type: 'number', min: 0, max: 10, step: 1, inputmode: 'numeric', value: value ?? '' });

// The note of one run (created on first save, edited after): pain, fatigue, comment.
export function noteForm(patientId, runId, note) {
  let current = note || null;
  const pain = field(t('notes.pain_0_none_10_worst'), scale('pain', current && current.pain));
  const fatigue = field(t('notes.fatigue_0_none_10_exhausted'), scale('fatigue', current && current.fatigue));
  const comment = field(t('notes.comment'), h('textarea', { name: 'comment', rows: 3, maxlength: 4000 }, current ? current.comment : ''));
  const msg = h('p', { class: 'formerr', role: 'alert' });
  const save = h('button', { type: 'submit', class: 'primary' }, current ? t('notes.save_note') : t('notes.add_note'));
  const form = h('form', { class: 'panel', id: 'session-note', 'aria-labelledby': 'note-h', novalidate: true },
    h('h2', { id: 'note-h' }, t('notes.session_note')),
    h('div', { class: 'fields' }, pain, fatigue), comment, msg, h('div', { class: 'row' }, save));
  const num = (w) => (w.input.value.trim() === '' ? null : Number(w.input.value));
  form.addEventListener('submit', async (ev) => {
    ev.preventDefault();
    msg.textContent = '';
    const body = { pain: num(pain), fatigue: num(fatigue), comment: comment.input.value };
    save.disabled = true;
    try {
      current = current
        ? await call('PATCH /api/notes/{note_id}', { path: { note_id: current.id }, body })
        : await call('POST /api/patients/{patient_id}/notes', { path: { patient_id: patientId }, body: { ...body, run_id: runId } });
      for (const w of [pain, fatigue, comment]) w.setError('');
      save.textContent = t('notes.save_note');
      toast(t('notes.note_saved'));
    } catch (e) {
      msg.textContent = showErrors(e, { pain, fatigue, comment }).join(' ');
    } finally { save.disabled = false; }
  });
  return form;
}

// The patient's goals: each with its five levels, its latest rating and buttons to rate it now; a form
// to add a goal.
export function goalsPanel(patientId) {
  const sec = h('section', { class: 'panel', id: 'goals', 'aria-labelledby': 'goals-h' });
  const paint = async () => {
    const { goals, t_score: tScore } = await call('GET /api/patients/{patient_id}/goals', { path: { patient_id: patientId } });
    const list = goals.filter((g) => g.status !== 'dropped').map((g) => h('article', { class: 'goal', 'data-goal': g.id },
      h('h3', {}, g.title, h('span', { class: 'muted' }, ` · weight ${g.weight} · ${g.status}`)),
      h('p', { class: 'goal-score' }, `Latest: ${scoreText(g.latest_score)}${g.ratings.length ? ` on ${when(g.ratings[g.ratings.length - 1].at)}` : ''}`),
      h('div', { class: 'row gas', role: 'group', 'aria-label': `Rate ${g.title}` }, GAS.map(([k, text]) => h('button', {
        type: 'button', title: g.levels[k], 'aria-label': `Rate ${k > 0 ? '+' : ''}${k}: ${g.levels[k]}`,
        onclick: async () => {
          try { await call('POST /api/goals/{goal_id}/ratings', { path: { goal_id: g.id }, body: { score: Number(k) } }); toast(`Rated ${k > 0 ? '+' : ''}${k}: ${text}.`); paint(); }
          catch (e) { toast(e.message); }
        } }, `${k > 0 ? '+' : ''}${k}`))),
      h('details', {}, h('summary', {}, t('notes.levels')), h('dl', { class: 'kv' }, GAS.map(([k]) => [h('dt', {}, `${k > 0 ? '+' : ''}${k}`), h('dd', {}, g.levels[k])])))));
    sec.replaceChildren(h('h2', { id: 'goals-h' }, t('notes.therapy_goals')),
      h('p', { class: 'muted', id: 'gas-t' }, tScore === null ? 'Goal attainment: no goal rated yet.' : `Goal attainment T-score ${fmt(tScore, 1)} (50 = as expected).`),
      ...(list.length ? list : [h('p', { class: 'muted' }, t('notes.no_goals_yet'))]), addForm());
  };
  const addForm = () => {
    const title = field(t('notes.goal'), h('input', { name: 'title', maxlength: 200, required: true }));
    const lv = Object.fromEntries(GAS.map(([k, text]) => [k, field(`${k > 0 ? '+' : ''}${k}: ${text}`, h('input', { name: `level${k}`, maxlength: 500, required: true }))]));
    const weight = field(t('notes.weight_1_10'), h('input', { name: 'weight', type: 'number', min: 1, max: 10, step: 1, value: 1 }));
    const msg = h('p', { class: 'formerr', role: 'alert' });
    const form = h('form', { id: 'goal-new', novalidate: true }, h('h3', {}, t('notes.new_goal')), title, ...Object.values(lv), weight, msg,
      h('button', { type: 'submit' }, t('notes.add_goal')));
    form.addEventListener('submit', async (ev) => {
      ev.preventDefault();
      msg.textContent = '';
      const levels = Object.fromEntries(Object.entries(lv).map(([k, w]) => [k, w.input.value.trim()]));
      try {
        await call('POST /api/patients/{patient_id}/goals', { path: { patient_id: patientId }, body: { title: title.input.value.trim(), levels, weight: Number(weight.input.value || 1) } });
        toast(t('notes.goal_added'));
        paint();
      } catch (e) {
        const byLevel = Object.fromEntries(Object.entries(lv).map(([k, w]) => [k, w]));
        msg.textContent = showErrors(e, { title, weight, ...byLevel }, []).join(' ');
        // a level's error names it under "levels"
        for (const f of e.fields ? e.fields() : []) if (f.path[0] === 'levels' && byLevel[String(f.path[1])]) byLevel[String(f.path[1])].setError('describe this level');
      }
    });
    return h('details', { class: 'gap-top' }, h('summary', {}, t('notes.add_a_goal')), form);
  };
  paint().catch((e) => { sec.replaceChildren(h('h2', {}, t('notes.therapy_goals')), h('p', { class: 'formerr' }, e.message)); });
  return sec;
}

// The report's part: goals with their ratings and T-score, and the notes per session.
export function reportSection(notes, goalsOut) {
  const { goals, t_score: tScore } = goalsOut;
  return h('section', { class: 'panel', id: 'report-goals', 'aria-labelledby': 'r-goals' }, h('h2', { id: 'r-goals' }, t('notes.goals_and_session_notes')),
    h('p', { id: 'r-gas' }, tScore === null ? t('notes.no_goal_rated_yet') : `Goal attainment T-score ${fmt(tScore, 1)} (50 = goals met as expected; above 50 better than expected).`),
    goals.length ? h('table', { id: 'report-goal-table' }, h('thead', {}, h('tr', {}, h('th', {}, t('notes.goal')), h('th', { class: 'num' }, t('notes.weight')), h('th', {}, t('notes.status')), h('th', {}, t('notes.first_rating')), h('th', {}, t('notes.latest_rating')))),
      h('tbody', {}, goals.map((g) => h('tr', {}, h('td', {}, g.title), h('td', { class: 'num' }, String(g.weight)), h('td', {}, g.status),
        h('td', {}, g.ratings.length ? `${scoreText(g.ratings[0].score)}, ${when(g.ratings[0].at)}` : '–'),
        h('td', {}, g.ratings.length ? `${scoreText(g.latest_score)}, ${when(g.ratings[g.ratings.length - 1].at)}` : '–')))))
      : h('p', { class: 'muted' }, t('notes.no_therapy_goals_set')),
    notes.length ? h('table', { id: 'report-notes' }, h('thead', {}, h('tr', {}, h('th', {}, t('notes.when')), h('th', { class: 'num' }, t('notes.pain')), h('th', { class: 'num' }, t('notes.fatigue')), h('th', {}, t('notes.comment')))),
      h('tbody', {}, notes.map((n) => h('tr', {}, h('td', {}, n.run_id ? h('a', { href: `#/run/${n.run_id}` }, when(n.at)) : when(n.at)),
        h('td', { class: 'num' }, n.pain ?? '–'), h('td', { class: 'num' }, n.fatigue ?? '–'), h('td', {}, n.comment)))))
      : h('p', { class: 'muted' }, t('notes.no_session_notes')));
}
