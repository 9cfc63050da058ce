// Shared look-ups of the pages.
import { call } from '../api.js';
import { dayKey } from '../dom.js';

export async function patientsById() {
  const list = await call('GET /api/patients', { query: { limit: 500 } });
  return { list, byId: new Map(list.map((p) => [p.id, p])) };
}

// Scheduled sessions of a local calendar day (the API's ?day= is a UTC day: ask for every UTC day the
// local day touches, keep those starting on it).
export async function scheduleOfDay(day, { station = null, includeCancelled = false } = {}) {
  const start = new Date(`${day}T00:00:00`);
  const end = new Date(start.getTime() + 24 * 3600e3 - 1);
  const utcDays = [...new Set([start.toISOString().slice(0, 10), end.toISOString().slice(0, 10)])];
  const parts = await Promise.all(utcDays.map((d) => call('GET /api/schedule',
    { query: { day: d, station, include_cancelled: includeCancelled || undefined } })));
  const seen = new Set();
  return parts.flat().filter((s) => {
    if (seen.has(s.id)) return false;
    seen.add(s.id);
    return dayKey(new Date(s.starts_at)) === day;
  }).sort((a, b) => a.starts_at.localeCompare(b.starts_at));
}

export function patientLabel(p) { return p ? `${p.display_name} (${p.code})` : '–'; }
