// The REST client. Every call names its operation as "METHOD /path/{param}" exactly as the server's OpenAPI
// does; the operation must exist in web/api-schema.json (generated from /openapi.json, checked against the
// server by tests/web/test_schema_drift.py), or the call fails loudly before any request is sent.

let SCHEMA = null;
let csrf = null;
let onUnauthorised = () => {};

export async function loadSchema() {
  if (SCHEMA) return SCHEMA;
  const r = await fetch('api-schema.json'); // preloaded by index.html; revalidated (Cache-Control: no-cache)
  SCHEMA = await r.json();
  return SCHEMA;
}
export function schema() { return SCHEMA; }

export function setCsrf(token) { csrf = token; }
export function csrfFromCookie() {
  const m = document.cookie.match(/(?:^|;\s*)rehab_csrf=([^;]+)/);
  return m ? decodeURIComponent(m[1]) : null;
}
export function onAuthLost(fn) { onUnauthorised = fn; }

export class ApiError extends Error {
  constructor(status, detail, op) {
    super(ApiError.message(status, detail));
    this.status = status;
    this.detail = detail;
    this.op = op;
  }
  static message(status, detail) {
    if (typeof detail === 'string') return detail;
    if (Array.isArray(detail) && detail.length) return detail.map((d) => d.msg).join('; ');
    return `request failed (${status})`;
  }
  // [{path: ['blocks', 0, 'high_deg'] , msg}] with the "body"/"query"/"path" prefix and union tags removed.
  fields() {
    if (!Array.isArray(this.detail)) return [];
    return this.detail.map((d) => ({ path: cleanLoc(d.loc || []), msg: d.msg, type: d.type, ctx: d.ctx }));
  }
}

const BLOCK_TAGS = new Set(['sinusoid', 'saturated_sinusoid', 'trapezoid', 'stepped_square', 'convex',
  'range_extension', 'hold']);
function cleanLoc(loc) {
  const out = [];
  for (const part of loc.slice(['body', 'query', 'path'].includes(loc[0]) ? 1 : 0)) {
    if (typeof part === 'string' && BLOCK_TAGS.has(part) && typeof out[out.length - 1] === 'number') continue;
    // "blocks[0]" (data-layer messages) -> "blocks", 0
    const m = typeof part === 'string' && part.match(/^(\w+)\[(\d+)\]$/);
    if (m) out.push(m[1], Number(m[2])); else out.push(part);
  }
  return out;
}

export function hasOp(op) { return !!(SCHEMA && SCHEMA.operations[op]); }

// call('POST /api/plans/{plan_id}/preview', {path: {plan_id: 3}, query: {...}, body: {...}})
export async function call(op, { path = {}, query = null, body = undefined, raw = false, quiet401 = false } = {}) {
  if (!SCHEMA) await loadSchema();
  if (!SCHEMA.operations[op]) {
    const msg = `the dashboard uses ${op}, which the server's OpenAPI does not have (web/api-schema.json)`;
    console.error(msg);
    throw new ApiError(0, msg, op);
  }
  const [method, template] = op.split(' ');
  let url = template.replace(/\{(\w+)\}/g, (_, k) => {
    if (path[k] === undefined) throw new Error(`${op}: missing path parameter ${k}`);
    return encodeURIComponent(path[k]);
  });
  if (query) {
    const known = new Set(SCHEMA.operations[op].query);
    const q = new URLSearchParams();
    for (const [k, v] of Object.entries(query)) {
      if (!known.has(k)) { console.error(`${op}: unknown query parameter ${k}`); continue; }
      if (v !== undefined && v !== null && v !== '') q.set(k, v);
    }
    const s = q.toString();
    if (s) url += `?${s}`;
  }
  const headers = { Accept: 'application/json' };
  if (method !== 'GET') {
    const token = csrf || csrfFromCookie();
    if (token) headers['X-CSRF-Token'] = token;
  }
  if (body !== undefined) headers['Content-Type'] = 'application/json';
  let r;
  try {
    r = await fetch(url, { method, headers, body: body === undefined ? undefined : JSON.stringify(body),
      credentials: 'same-origin' });
  } catch (e) {
    throw new ApiError(0, `the server cannot be reached (${e.message})`, op);
  }
  if (raw && r.ok) return r;
  let data = null;
  const text = r.status === 204 ? '' : await r.text();
  if (text) { try { data = JSON.parse(text); } catch { data = text; } }
  if (!r.ok) {
    // RFC 9457 problem details: the field errors when there are any (put beside their fields), else the sentence
    const detail = data && typeof data === 'object' ? (Array.isArray(data.errors) && data.errors.length ? data.errors : data.detail) : data;
    const err = new ApiError(r.status, detail, op);
    if (r.status === 401 && !quiet401 && op !== 'POST /api/auth/login') onUnauthorised(err.message);
    throw err;
  }
  return data;
}

// The JSON Schema of a component (refs resolved one level), for forms built from the server's bounds.
export function component(name) {
  const s = SCHEMA && SCHEMA.schemas[name];
  if (!s) { console.error(`component ${name} is not in web/api-schema.json`); return { properties: {}, required: [] }; }
  return s;
}

// {type, minimum, maximum, exclusiveMinimum, nullable, enum, items, description} of one property.
export function prop(name, key) {
  const p = (component(name).properties || {})[key];
  if (!p) { console.error(`${name}.${key} is not in the server's schema`); return { type: 'string' }; }
  let base = p;
  let nullable = false;
  if (p.anyOf) {
    nullable = p.anyOf.some((x) => x.type === 'null');
    base = p.anyOf.find((x) => x.type !== 'null') || {};
  }
  return { ...base, nullable, default: p.default, description: p.description || base.description };
}

// The block kinds of the plan vocabulary: {kind: componentName} from the discriminator of PlanVersionCreate.blocks.
export function blockKinds() {
  const items = component('PlanVersionCreate').properties.blocks.items;
  const out = {};
  for (const [kind, ref] of Object.entries(items.discriminator.mapping)) out[kind] = ref.split('/').pop();
  return out;
}
