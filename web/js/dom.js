import { num, dateFmt, t } from './i18n.js';

// Small DOM helpers: elements are built with textContent only (no HTML from data), so nothing a server or a
// user typed can run as markup.

export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k === 'class') el.className = v;
    else if (k === 'dataset') Object.assign(el.dataset, v);
    else if (k.startsWith('on') && typeof v === 'function') el.addEventListener(k.slice(2), v);
    else if (k === 'value') el.value = v;
    else if (k === 'checked') el.checked = !!v;
    else if (v === true) el.setAttribute(k, '');
    else el.setAttribute(k, String(v));
  }
  append(el, children);
  return el;
}

export function append(el, children) {
  for (const c of children.flat(Infinity)) {
    if (c === null || c === undefined || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return el;
}

export function clear(el) { while (el.firstChild) el.removeChild(el.firstChild); return el; }

let uid = 0;
export function nextId(prefix = 'f') { uid += 1; return `${prefix}-${uid}`; }

// A labelled input with an error slot beside it (aria-describedby), so API errors can be shown at the field.
export function field(label, input, { hint = '', cls = 'field' } = {}) {
  const id = input.id || nextId('in');
  input.id = id;
  const err = h('div', { class: 'err', id: `${id}-err`, role: 'alert' });
  const hintEl = hint ? h('div', { class: 'hint', id: `${id}-hint` }, hint) : null;
  input.setAttribute('aria-describedby', [hintEl ? `${id}-hint` : '', `${id}-err`].filter(Boolean).join(' '));
  const wrap = h('div', { class: cls }, h('label', { for: id }, label), input, hintEl, err);
  wrap.setError = (msg) => {
    err.textContent = msg || '';
    if (msg) input.setAttribute('aria-invalid', 'true'); else input.removeAttribute('aria-invalid');
  };
  wrap.input = input;
  return wrap;
}

// Numbers and dates in the dashboard's language and the browser's region (i18n.js): "2.5" in English,
// "2,5" in German; a dash for no value, never a negative zero from a noisy sensor.
export function fmt(x, digits = 1, unit = '') {
  if (x === null || x === undefined || Number.isNaN(x)) return '–';
  let s;
  if (typeof x === 'number') {
    const r = Number(x.toFixed(digits));
    s = num(r === 0 ? 0 : r, digits);
  } else s = String(x);
  return unit ? `${s} ${unit}` : s;
}

export function pct(x, digits = 0) {
  return x === null || x === undefined ? '–' : `${num(Number((x * 100).toFixed(digits)) || 0, digits)} %`;
}

export function badge(status) { return h('span', { class: `badge ${status}` }, statusText(status)); }

export function statusText(status) {
  const k = `status.${status}`;
  const s = t(k);
  return s !== k ? s : String(status).replaceAll('_', ' ');
}

export function when(iso) { return iso ? dateFmt({ dateStyle: 'medium', timeStyle: 'short' }).format(new Date(iso)) : '–'; }
export function clock(iso) { return iso ? dateFmt({ hour: '2-digit', minute: '2-digit' }).format(new Date(iso)) : '–'; }

// Local calendar day YYYY-MM-DD of a Date.
export function dayKey(d) {
  const p = (n) => String(n).padStart(2, '0');
  return `${d.getFullYear()}-${p(d.getMonth() + 1)}-${p(d.getDate())}`;
}

let toastTimer = 0;
export function toast(msg) {
  const t = document.getElementById('toast');
  t.textContent = msg;
  t.classList.add('show');
  clearTimeout(toastTimer);
  toastTimer = setTimeout(() => t.classList.remove('show'), 3500);
}

export function debounce(fn, ms) {
  let t = 0;
  return (...a) => { clearTimeout(t); t = setTimeout(() => fn(...a), ms); };
}
