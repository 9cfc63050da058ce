// Inputs built from the server's JSON Schema (web/api-schema.json): types, bounds and enums come from the
// API, and API validation errors ({loc, msg}) are put back beside the field they name.
import { prop } from './api.js';
import { h, field } from './dom.js';
import { plainField, plain } from './messages.js';

const LABELS = {
  code: 'Patient code (pseudonymous)', display_name: 'Name', affected_side: 'Affected side', notes: 'Notes',
  theta_min_deg: 'Allowed range from [°]', theta_max_deg: 'Allowed range to [°]',
  speed_limit_deg_s: 'Speed cap [°/s]', p_max_bar: 'Pressure cap [bar]',
  low_deg: 'Low [°]', high_deg: 'High [°]', center_deg: 'Centre [°]', amplitude_deg: 'Amplitude [°]',
  frequency_hz: 'Frequency [Hz]', cycles: 'Cycles', saturation: 'Saturation (≥ 1)', ramp_fraction: 'Ramp fraction',
  levels_deg: 'Levels [°] (comma-separated)', hold_s: 'Hold per level [s]', period_s: 'Period [s]',
  hold_fraction: 'Hold fraction', base_high_deg: 'Base high [°]', extended_high_deg: 'Extended high [°]',
  cycles_per_step: 'Cycles per step', angle_deg: 'Angle [°]', duration_s: 'Duration [s]',
  repetitions: 'Repetitions', blockSpeed: 'Speed limit [°/s]',
  after_sessions: 'After sessions', max_steady_state_error_deg: 'Max steady-state error [°]',
  max_assistance_share: 'Max assistance share', extend_deg: 'Extend by [°]',
  station: 'Station', starts_at: 'Starts at', duration: 'Duration [s]', name: 'Plan name', note: 'Note',
};
export function label(key, component) {
  if (key === 'speed_limit_deg_s' && component && component.endsWith('Block')) return LABELS.blockSpeed;
  return LABELS[key] || key.replaceAll('_', ' ');
}

function bounds(p) {
  const parts = [];
  const lo = p.minimum ?? p.exclusiveMinimum;
  const hi = p.maximum ?? p.exclusiveMaximum;
  if (lo !== undefined && hi !== undefined) parts.push(`${p.exclusiveMinimum !== undefined ? '>' : ''}${lo} to ${hi}`);
  else if (lo !== undefined) parts.push(`≥ ${lo}`);
  return parts.join(' ');
}

// A labelled input for `component.key`; returns the field wrapper with .get() (typed value or undefined).
export function schemaField(component, key, value, { required = false, hint = null, id = null } = {}) {
  const p = prop(component, key);
  let input;
  if (p.enum) {
    input = h('select', { name: key }, p.nullable || !required ? h('option', { value: '' }, '—') : null,
      p.enum.map((v) => h('option', { value: v }, v)));
    if (value !== undefined && value !== null) input.value = value;
  } else if (p.type === 'number' || p.type === 'integer') {
    input = h('input', { name: key, type: 'number', inputmode: 'decimal', step: p.type === 'integer' ? '1' : 'any',
      min: p.minimum ?? p.exclusiveMinimum, max: p.maximum, value: value ?? '', placeholder: required ? '' : 'default' });
  } else if (p.type === 'array') {
    input = h('input', { name: key, inputmode: 'decimal', value: Array.isArray(value) ? value.join(', ') : (value ?? '') });
  } else if (key === 'notes') {
    input = h('textarea', { name: key, rows: 3, maxlength: p.maxLength }, value ?? '');
  } else {
    input = h('input', { name: key, maxlength: p.maxLength, value: value ?? '', pattern: p.pattern });
  }
  if (required) input.required = true;
  if (id) input.id = id;
  const wrap = field(label(key, component), input, { hint: hint ?? bounds(p.type === 'array' ? p.items || {} : p) });
  wrap.key = key;
  wrap.get = () => {
    const v = input.value.trim();
    if (v === '') return undefined;
    if (p.type === 'number') return Number(v);
    if (p.type === 'integer') return Number.isInteger(Number(v)) ? Number(v) : Number(v);
    if (p.type === 'array') return v.split(/[,\s;]+/).filter(Boolean).map(Number);
    return v;
  };
  return wrap;
}

// Put API errors beside fields: `fields` is {key: wrapper}; `prefix` the loc before the key.
// Returns the messages that found no field.
export function showErrors(err, fields, prefix = []) {
  for (const w of Object.values(fields)) w.setError('');
  const rest = [];
  for (const f of err.fields ? err.fields() : []) {
    const path = f.path;
    const ok = prefix.every((x, i) => path[i] === x);
    const key = ok ? path[prefix.length] : undefined;
    if (key !== undefined && fields[key]) fields[key].setError(plainField(f));
    else rest.push(plain(f.msg));
  }
  if (!err.fields || !err.fields().length) rest.push(err.message);
  const first = Object.values(fields).find((w) => w.input.getAttribute('aria-invalid') === 'true');
  if (first) first.input.focus();
  return rest;
}
