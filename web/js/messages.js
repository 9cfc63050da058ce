// The API's validation messages in a therapist's words: block numbers as the page shows them (1, 2, …),
// parameters by their field label, degrees as °, and no engineering detail (formulas, internal names).
// Engine text comes from control_core (e.g. "block 0 (convex): high_deg=55 is outside the allowed angle
// range [0, 40] deg"); pydantic's 422 entries carry a type and its bounds (ctx), worded here.
import { t, num } from './i18n.js';
import { label } from './forms.js';

export const KIND_SHORT = { convex: 'Convex', stepped_square: 'Stepped square', trapezoid: 'Trapezoid', saturated_sinusoid: 'Saturated sinusoid',
  sinusoid: 'Sinusoid', range_extension: 'Range extension', hold: 'Hold' };
const kindName = (k) => t(`kind.${k}`) === `kind.${k}` ? (KIND_SHORT[k] || k) : t(`kind.${k}`);
const n = (x) => { const v = Number(x); return Number.isFinite(v) ? num(v, Number.isInteger(v) ? 0 : Math.min(2, (String(x).split('.')[1] || '').length)) : x; };
const fieldName = (key) => label(key, key === 'speed_limit_deg_s' ? 'Block' : '').replace(/\s*\[[^\]]*\]$/, '').replace(/\s*\(.*\)$/, '');

// Where a message is about: "Block 2 (Convex)" / "the ramp into block 2", from the engine's 0-based index.
function where(msg) {
  let m = msg.match(/^(ramp into )?block (\d+) \((\w+)\):\s*/);
  if (m) {
    const b = Number(m[2]) + 1;
    return { text: m[1] ? t('msg.ramp', { n: b }) : t('msg.block', { n: b, kind: kindName(m[3]) }), rest: msg.slice(m[0].length), block: b - 1 };
  }
  m = msg.match(/^blocks\[(\d+)\]:\s*(?:(\w+):\s*)?/);
  if (m) return { text: t('msg.blockN', { n: Number(m[1]) + 1 }), rest: msg.slice(m[0].length), block: Number(m[1]) };
  return { text: '', rest: msg, block: null };
}

// One engine or data-layer message, worded for the clinician.
export function plain(msg) {
  if (!msg) return '';
  const w = where(String(msg));
  let r = w.rest;
  let m;
  if ((m = r.match(/^(\w+?)(?:\[\d+\])?=(-?[\d.e+]+) is outside the allowed angle range \[(-?[\d.]+), (-?[\d.]+)\] deg/))) {
    r = t('msg.outside', { field: fieldName(m[1]), value: n(m[2]), lo: n(m[3]), hi: n(m[4]) });
  } else if ((m = r.match(/^(\w+)=(-?[\d.e+]+) is outside the device's engineering cap \[(-?[\d.e+]+), (-?[\d.e+]+)\] (\S+)/))) {
    r = t('msg.cap', { field: fieldName(m[1]), value: n(m[2]), lo: n(m[3]), hi: n(m[4]), unit: m[5].replace('deg/s', '°/s').replace(/^deg$/, '°') });
  } else if ((m = r.match(/^period_s=([\d.e+-]+) is too short: a ([\d.e+-]+) deg convex move needs at least [\d.e+-]+ s at speed_limit_deg_s=([\d.e+-]+).*period_s must be >= ([\d.e+-]+) s/))) {
    r = t('msg.periodShort', { value: n(m[1]), move: n(Number(m[2]).toFixed(1)), speed: n(m[3]), min: n(Math.ceil(Number(m[4]) * 10) / 10) });
  } else if ((m = r.match(/^peak speed ([\d.e+-]+) deg\/s exceeds the speed limit ([\d.e+-]+) deg\/s/))) {
    r = t('msg.tooFast', { value: n(Math.round(Number(m[1]))), cap: n(m[2]) });
  } else if ((m = r.match(/^peak acceleration ([\d.e+inf-]+) deg\/s\^2 exceeds the acceleration limit ([\d.e+-]+)/))) {
    r = t('msg.tooAbrupt', { cap: n(m[2]) });
  } else {
    // anything else: parameter names by their labels, units as the page writes them
    r = r.replace(/\b([a-z][a-z0-9_]*_(?:deg|s|hz|bar|deg_s|fraction|share))=(-?[\d.e+]+)/g, (_, k, v) => `${fieldName(k)} ${n(v)}`)
      .replace(/\bdeg\/s\b/g, '°/s').replace(/ deg\b/g, '°');
  }
  return w.text ? `${w.text}: ${r}` : r;
}

// A pydantic 422 entry ({path, msg, type, ctx}) beside its field: what is wrong, in plain words.
export function plainField(f) {
  // the bound from pydantic's context, else from its message ("Input should be greater than or equal to 0.1")
  const bound = (String(f.msg || '').match(/(-?[\d.]+(?:e[+-]?\d+)?)\s*$/) || [])[1];
  const c = { ge: bound, gt: bound, le: bound, lt: bound, ...(f.ctx || {}) };
  const fewest = c['min_length'] ?? (String(f.msg).match(/at least (\d+)/) || [])[1];
  const most = c['max_length'] ?? (String(f.msg).match(/at most (\d+)/) || [])[1];
  switch (f.type) {
    case 'greater_than_equal': return t('msg.atLeast', { v: n(c.ge) });
    case 'greater_than': return t('msg.moreThan', { v: n(c.gt) });
    case 'less_than_equal': return t('msg.atMost', { v: n(c.le) });
    case 'less_than': return t('msg.lessThan', { v: n(c.lt) });
    case 'missing': return t('msg.required');
    case 'float_parsing': case 'float_type': return t('msg.number');
    case 'int_parsing': case 'int_type': case 'int_from_float': return t('msg.whole');
    case 'too_short': return t('msg.tooFew', { v: fewest });
    case 'too_long': case 'string_too_long': return t('msg.tooLong', { v: most });
    default: return plain(String(f.msg || '').replace(/^Value error, /, ''));
  }
}
