// Why the engine stopped a session, in a therapist's words (the engine's cause codes, backend/engine/layout.py).
import { t } from './i18n.js';

const CAUSES = {
  estop: 'the E-STOP was pressed',
  angle_outside_patient_range: "the arm left the patient's allowed range",
  angle_outside_device_range: "the arm left the device's range",
  speed_above_limit: "the arm moved faster than the patient's speed cap",
  pressure_out_of_range: 'a muscle pressure left its safe range',
  tracking_error: 'the arm did not follow the plan (tracking error too large)',
  sensor_stale: 'the angle sensor stopped reporting',
  loop_outage: 'the control computer fell behind for longer than the arm may go uncontrolled',
  heartbeat_lost: 'the dashboard supervising the session stopped answering',
  nonfinite_measurement: 'a sensor gave an invalid reading',
  nonfinite_command: 'the controller computed an invalid command',
  sensor_implausible: 'the angle sensor gave an implausible reading',
  sensor_stuck: 'the angle sensor reading froze',
  control_exception: 'the controller failed',
  device_link_error: 'the connection to the device failed',
  device_vented: 'the device vented by itself',
  controller_oscillation: 'the arm kept oscillating after the controller softened its gains',
};

export function causeText(code) {
  const k = `cause.${code}`;
  const s = t(k);
  return s !== k ? s : (CAUSES[code] || String(code || '').replaceAll('_', ' '));
}
