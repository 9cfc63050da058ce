// The patient list: each patient's last and next session and status (GET /api/patients/overview), those
// needing attention first; filtered by text, status and affected side. Today's page shows its first rows.
import { call } from '../api.js';
import { h, badge, field, when, debounce } from '../dom.js';
import { t } from '../i18n.js';

export const STATUSES = ['attention', 'new', 'active', 'inactive'];
const PAGE = 50;

function lastCell(r) {
  if (!r.last_run_at) return h('span', { class: 'muted' }, t('patients.never'));
  return h('span', {}, when(r.last_run_at), ' ', r.last_run_status ? badge(r.last_run_status) : '');
}

function statusCell(r) {
  // the alarms beside the badge, not in it: a badge does not wrap, the count may
  return [badge(r.status), r.open_alarms ? h('div', { class: 'hint' }, t('patients.alarms', { n: r.open_alarms })) : null];
}

// The table's rows; `compact` (Today's half-width panel): the patient in one cell, the next session and
// the status only.
export function patientRows(items, { compact = false } = {}) {
  return items.map((r) => {
    const p = r.patient;
    const next = h('td', {}, r.next_session_at ? when(r.next_session_at) : h('span', { class: 'muted' }, t('patients.noneBooked')));
    if (compact) {
      return h('tr', { 'data-patient': p.id, 'data-status': r.status },
        h('td', {}, h('a', { href: `#/patient/${p.id}` }, p.code), ' ', h('span', { class: 'muted' }, p.display_name)),
        next, h('td', {}, statusCell(r)));
    }
    return h('tr', { 'data-patient': p.id, 'data-status': r.status },
      h('td', {}, h('a', { href: `#/patient/${p.id}` }, p.code)),
      h('td', {}, p.display_name),
      h('td', {}, t(`patients.side.${p.affected_side}`)),
      h('td', { class: 'num' }, `${p.theta_min_deg}–${p.theta_max_deg}°`),
      h('td', {}, lastCell(r)),
      next,
      h('td', {}, statusCell(r)),
      h('td', {}, h('a', { href: `#/report/${p.id}` }, t('patients.progress'))));
  });
}

export function patientHead({ compact = false } = {}) {
  if (compact) {
    return h('thead', {}, h('tr', {}, h('th', {}, t('patients.thPatient')), h('th', {}, t('patients.thNext')),
      h('th', {}, t('patients.thStatus'))));
  }
  return h('thead', {}, h('tr', {},
    h('th', {}, t('patients.thCode')), h('th', {}, t('patients.thName')), h('th', {}, t('patients.thSide')),
    h('th', { class: 'num' }, t('patients.thRange')), h('th', {}, t('patients.thLast')), h('th', {}, t('patients.thNext')),
    h('th', {}, t('patients.thStatus')), h('th', {}, '')));
}

export async function render(main) {
  const search = h('input', { type: 'search', placeholder: t('patients.searchHint'), autocomplete: 'off', maxlength: 100 });
  const status = h('select', {}, h('option', { value: '' }, t('patients.anyStatus')),
    STATUSES.map((s) => h('option', { value: s }, t(`status.${s}`))));
  const side = h('select', {}, h('option', { value: '' }, t('patients.anySide')),
    ['left', 'right'].map((s) => h('option', { value: s }, t(`patients.side.${s}`))));
  const tbody = h('tbody');
  const count = h('p', { class: 'muted', role: 'status', id: 'patients-count' });
  const more = h('button', { type: 'button', hidden: true }, t('patients.more'));
  let shown = 0;
  let seq = 0;

  async function load(append) {
    const mine = ++seq;
    const query = { q: search.value.trim() || undefined, status: status.value || undefined,
      side: side.value || undefined, offset: append ? shown : 0, limit: PAGE };
    const page = await call('GET /api/patients/overview', { query });
    if (mine !== seq) return; // a newer filter's answer is on its way
    const rows = patientRows(page.items);
    if (append) tbody.append(...rows); else tbody.replaceChildren(...rows);
    shown = (append ? shown : 0) + page.items.length;
    if (!page.total) tbody.replaceChildren(h('tr', {}, h('td', { colspan: 8, class: 'muted' }, query.q || query.status || query.side ? t('patients.noMatch') : t('patients.noneYet'))));
    count.textContent = t('patients.count', { shown, total: page.total });
    more.hidden = shown >= page.total;
  }
  const refresh = (append) => load(append).catch((e) => { count.textContent = e.message; });
  search.addEventListener('input', debounce(() => refresh(false), 200));
  status.addEventListener('change', () => refresh(false));
  side.addEventListener('change', () => refresh(false));
  more.addEventListener('click', () => refresh(true));
  await load(false);

  main.append(
    h('div', { class: 'pagehead' }, h('h1', {}, t('patients.title')), h('span', { class: 'spacer' }),
      h('a', { class: 'button primary', href: '#/patient/new' }, t('patients.new'))),
    h('section', { class: 'panel', 'aria-label': t('patients.filters') },
      h('div', { class: 'row filters' }, field(t('patients.search'), search), field(t('patients.thStatus'), status),
        field(t('patients.thSide'), side)),
      count,
      h('table', { id: 'patient-list' }, patientHead(), tbody),
      more));
}
