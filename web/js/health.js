// What a run's loop timing says to a therapist: the control loop keeps its 1 ms period, or it missed
// periods, ran late or had outages. Reads whatever the timing summary carries (GET /api/runs/{id}
// timing_summary, GET /api/engine timing.session): "OK" only when nothing was missed.

export const LATE_US = 200; // p99 lateness above this (a fifth of the 1 ms period) is flagged

const num = (x) => (typeof x === 'number' && Number.isFinite(x) ? x : 0);

// Counts in a timing summary that mean the loop did not keep time: the missed periods and the outages
// (the engine's ``outages`` and ``longest_outage_ms``; any other count or duration naming an outage, a
// stall, an overrun or a gap too). Budgets, caps and totals are not events and are left out.
export function timingCounts(t) {
  const out = { missed: num(t && t.missed_periods), outages: 0, outageMs: 0 };
  if (!t) return out;
  const unit = { ms: 1, s: 1000, us: 1e-3, ns: 1e-6 };
  for (const [k, v] of Object.entries(t)) {
    if (!/outage|stall|overrun|gap/i.test(k) || /budget|cap|limit|total|allowed/i.test(k)) continue;
    const u = k.match(/_(ms|s|us|ns)$/);
    if (Array.isArray(v)) out.outages = Math.max(out.outages, v.length);
    else if (u) out.outageMs = Math.max(out.outageMs, num(v) * unit[u[1]]);
    else out.outages = Math.max(out.outages, num(v));
  }
  if (out.outages === 0) out.outageMs = 0; // a duration without an outage is no event
  return out;
}

// Problems of one timing summary, in plain words ([] when the loop kept every period).
export function timingProblems(t, { status = null } = {}) {
  const out = [];
  if (status === 'interrupted') out.push('interrupted (server restart during the session)');
  if (!t) return out;
  const c = timingCounts(t);
  if (c.missed > 0) out.push(`${c.missed} missed control period${c.missed === 1 ? '' : 's'}`);
  if (c.outages > 0) out.push(`${c.outages} outage${c.outages === 1 ? '' : 's'}${c.outageMs ? ` (longest ${Math.round(c.outageMs)} ms)` : ''}`);
  if (num(t.lateness_p99_us) > LATE_US) out.push(`late periods (p99 ${Math.round(t.lateness_p99_us)} µs)`);
  return out;
}
