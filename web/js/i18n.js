// Languages: message catalogues (web/i18n/<lang>.json, English the fallback) and the platform's Intl for
// numbers, dates and plurals in the chosen locale. The language is the clinician's choice (the switch in
// the header, remembered in this browser), else the browser's language where a catalogue exists.

export const LANGS = { en: 'English', de: 'Deutsch' };
const catalogues = {};
let lang = 'en';
let locale = 'en-GB';

export function chooseLang() {
  const saved = localStorage.getItem('rehab.lang');
  if (saved && LANGS[saved]) return saved;
  for (const l of navigator.languages || [navigator.language || 'en']) {
    const base = String(l).toLowerCase().split('-')[0];
    if (LANGS[base]) return base;
  }
  return 'en';
}

async function load(l) {
  if (catalogues[l]) return catalogues[l];
  const r = await fetch(`i18n/${l}.json`);
  if (!r.ok) throw new Error(`the ${l} message catalogue did not load (${r.status})`);
  catalogues[l] = await r.json();
  return catalogues[l];
}

// Load the catalogues of `l` (and English, the fallback) and use them from now on.
export async function setLang(l) {
  lang = LANGS[l] ? l : 'en';
  await Promise.all([load('en'), load(lang)]);
  // the browser's own region where it speaks this language (de-AT, en-US), else the language's default
  const nav = (navigator.languages || [navigator.language]).find((x) => String(x).toLowerCase().startsWith(lang));
  locale = nav || (lang === 'de' ? 'de-DE' : 'en-GB');
  document.documentElement.lang = lang;
  numberFormats.clear();
  dateFormats.clear();
  return lang;
}
export function currentLang() { return lang; }
export function currentLocale() { return locale; }

const numberFormats = new Map();
export function num(x, digits = 1) {
  let f = numberFormats.get(digits);
  if (!f) { f = new Intl.NumberFormat(locale, { minimumFractionDigits: digits, maximumFractionDigits: digits, useGrouping: false }); numberFormats.set(digits, f); }
  return f.format(x);
}
const dateFormats = new Map();
export function dateFmt(opts) {
  const k = JSON.stringify(opts);
  let f = dateFormats.get(k);
  if (!f) { f = new Intl.DateTimeFormat(locale, opts); dateFormats.set(k, f); }
  return f;
}

// t('id', {name: value}): the message `id` of the current language (English where it has none), with
// {name} replaced by the value (numbers formatted in the locale); {n|one|other} picks a plural form.
export function t(id, vars = {}) {
  const msg = (catalogues[lang] && catalogues[lang][id]) ?? (catalogues.en && catalogues.en[id]) ?? id;
  return msg.replace(/\{(\w+)(?:\|([^|}]*)\|([^}]*))?\}/g, (_, k, one, other) => {
    const v = vars[k];
    if (one !== undefined) return new Intl.PluralRules(locale).select(Number(v)) === 'one' ? one : other;
    if (v === undefined || v === null) return '';
    return typeof v === 'number' ? (Number.isInteger(v) ? new Intl.NumberFormat(locale).format(v) : String(v).replace('.', num(1.5, 1)[1])) : String(v);
  });
}

// Elements with data-i18n="id" (the static shell in index.html) get their text from the catalogue.
export function translateStatic(root = document) {
  for (const el of root.querySelectorAll('[data-i18n]')) el.textContent = t(el.dataset.i18n);
  for (const el of root.querySelectorAll('[data-i18n-title]')) el.title = t(el.dataset.i18nTitle);
  for (const el of root.querySelectorAll('[data-i18n-label]')) el.setAttribute('aria-label', t(el.dataset.i18nLabel));
}
