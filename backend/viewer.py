"""The 3D view (viser): the arm, both muscles as tubes, a ghost of the desired pose, readouts.

- Bound to loopback by default; viser silently moves to the next port when one is taken, so the port
  actually bound is read back (``Viewer.port``) and reported by ``GET /api/engine`` and ``rehab serve``.
- Updated at up to ``rate_hz`` by its own thread from the engine's live stream (a latest-wins subscription): it never
  touches the loop thread or its arrays.
- A frame is pushed only when what it shows moved by more than ``DEADBAND`` (or the state changed).
  viser's client renders on demand; at rest the sensors' noise (σ 0.01°, 0.005 bar, 20 µm) would
  otherwise make every open view re-render its scene 30 times a second, which on a machine without a GPU
  costs a browser most of a core for a picture that does not change.
- GUI callbacks run on viser's thread pool: they only post commands (the e-stop button). The panel is
  small and collapsible: the state, the readouts and one E-STOP (the dashboard carries the controls).
- The push rate (``rate_hz``, 20 Hz by default) is what a browser without a GPU can draw beside the live
  plot: a frame that comes while the last one is still due is dropped (latest wins), never queued.

Geometry (x forward, z up, elbow at the origin, y towards the patient): the device's upper link goes up,
its forearm link hangs down at θ = 0 and rotates forward with θ; the patient's upper arm and forearm lie
beside the links (solid, skin-coloured, the hand at the wrist). The biceps runs from the upper link (d1 in
front, d5 above the joint) to the forearm link (d2 in front, d6 along it); the triceps from the back of
the upper link (d4 behind, d7 above) to the elbow's pulley of radius d3. A tube's length is the muscle's
length, its radius grows with contraction (the braid shortens and bulges) and its colour goes from blue
(vented) to red (6 bar). A translucent green forearm shows the desired pose; an orange arc the patient's
allowed range (the running session's limits, read when the engine's state changes).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import threading
from typing import Any

import numpy as np

log = logging.getLogger("rehab.viewer")

FOREARM_M = 0.30
UPPER_ARM_M = 0.30
P_FULL_BAR = 6.0
LIMB_Y_M = 0.075  # the patient's arm beside the device's links
SKIN = (233, 196, 170)
METAL = (150, 158, 170)
ARC_RGB = (240, 150, 40)
ARC_R_M = FOREARM_M + 0.04
MUSCLE_R_M = 0.008  # vented; up to 2x at full contraction
SEGMENTS = 16  # around a cylinder

# What the view shows, and by how much each value must move before a new frame is worth pushing: 5 σ of
# the simulated sensors' noise, below what the picture resolves (0.05° moves the hand 0.3 mm; 0.02 bar is
# about one step of the pressure colour, 6 bar / 215 levels).
SHOWN = ("theta_deg", "theta_d_deg", "p1_bar", "p2_bar", "x1_m", "x2_m")
DEADBAND = (0.05, 0.05, 0.02, 0.02, 1e-4, 1e-4)


def moved(new: tuple[Any, ...], old: tuple[Any, ...] | None) -> bool:
    """Whether a frame showing ``new`` (the ``SHOWN`` values, then state and run) differs visibly from the
    last one pushed, ``old``. A value that becomes or stops being NaN counts as a change."""
    if old is None or new[len(SHOWN) :] != old[len(SHOWN) :]:
        return True
    for a, b, band in zip(new, old, DEADBAND, strict=False):
        if math.isnan(a) or math.isnan(b):
            if math.isnan(a) != math.isnan(b):
                return True
        elif abs(a - b) > band:
            return True
    return False


def pressure_rgb(p_bar: float | None) -> tuple[int, int, int]:
    """Blue (0 bar) -> red (6 bar)."""
    s = 0.0 if p_bar is None or not math.isfinite(p_bar) else min(max(p_bar / P_FULL_BAR, 0.0), 1.0)
    return (int(40 + 215 * s), int(90 * (1 - s) + 40), int(255 * (1 - s)))


def readout(v: float, digits: int, floor: float | None = None) -> str:
    """A readout's number: "–" when not finite, at least ``floor`` (a pressure sensor's noise around a
    vented muscle reads below 0 bar, as the dashboard shows it), never "-0.00"."""
    if not math.isfinite(v):
        return "–"
    text = f"{v if floor is None else max(v, floor):.{digits}f}"
    return text.lstrip("-") if float(text) == 0.0 else text


def quat_z_to(v: np.ndarray) -> tuple[float, float, float, float]:
    """wxyz quaternion turning +z onto the direction ``v``."""
    v = v / (np.linalg.norm(v) + 1e-12)
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(z, v))
    if c < -0.999999:
        return (0.0, 1.0, 0.0, 0.0)
    axis = np.cross(z, v)
    w = 1.0 + c
    q = np.array([w, axis[0], axis[1], axis[2]])
    q /= np.linalg.norm(q)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


class ArmGeometry:
    def __init__(self, elbow: Any = None):
        if elbow is None:
            from control_core.elbow import ElbowParams

            elbow = ElbowParams()
        self.e = elbow

    def forearm_dir(self, theta_deg: float) -> np.ndarray:
        th = math.radians(theta_deg)
        return np.array([math.sin(th), 0.0, -math.cos(th)])

    def points(self, theta_deg: float) -> dict[str, np.ndarray]:
        e = self.e
        f = self.forearm_dir(theta_deg)
        n = np.array([-f[2], 0.0, f[0]])  # forearm's forward normal
        th = math.radians(theta_deg)
        return {
            "n1": np.array([e.d1_m, 0.0, e.d5_m]),
            "n2": f * e.d6_m + n * e.d2_m,
            "n3": np.array([-e.d4_m, 0.0, e.d7_m]),
            "n4": np.array([-e.d3_m * math.cos(th), 0.0, -e.d3_m * math.sin(th)]),
            "hand": f * FOREARM_M,
        }


class Viewer:
    def __init__(self, engine: Any, host: str = "127.0.0.1", port: int = 8080, rate_hz: float = 20.0):
        self.engine = engine
        self.host = host
        self.requested_port = port
        self.port: int | None = None
        self.rate_hz = rate_hz
        self.server: Any = None
        self.geometry = ArmGeometry(getattr(getattr(engine, "plant_params", None), "elbow", None))
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.frames = 0  # pushed to the clients
        self.unchanged = 0  # samples not pushed: nothing visible had moved (DEADBAND)
        self._shown: tuple[Any, ...] | None = None
        self.h: dict[str, Any] = {}

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        import viser

        self.server = viser.ViserServer(
            host=self.host, port=self.requested_port, label="rehab-pam", verbose=False
        )
        self.port = int(self.server.get_port())
        if self.port != self.requested_port:
            log.warning("viser port %d was taken; bound %d", self.requested_port, self.port)
        self._build()
        self._sub = self.engine.live.subscribe(maxlen=4)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="rehab-viewer", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        with contextlib.suppress(Exception):
            self._sub.close()
        if self.server is not None:
            with contextlib.suppress(Exception):
                self.server.stop()
            self.server = None

    # ------------------------------------------------------------------ scene
    def _build(self) -> None:
        sc = self.server.scene
        h = self.h
        gui = self.server.gui
        # coarse enough for a browser that renders WebGL on the CPU (no GPU), smooth at this size
        cyl = functools.partial(sc.add_cylinder, radial_segments=SEGMENTS)
        ball = functools.partial(sc.add_icosphere, subdivisions=2)
        with contextlib.suppress(Exception):  # a small, collapsible panel that leaves the arm in view
            gui.configure_theme(
                control_layout="collapsible", control_width="small", show_logo=False, show_share_button=False
            )
        with contextlib.suppress(Exception):  # side view of the elbow, arm and range filling the frame
            cam = self.server.initial_camera
            cam.position = (0.16, -1.0, 0.05)  # from the device side: links and muscles in front of the arm
            cam.look_at = (0.08, 0.03, -0.04)
            cam.up = (0.0, 0.0, 1.0)
        sc.add_grid("/grid", width=1.0, height=1.0, position=(0.0, 0.0, -0.42), cell_color=(200, 200, 200))
        # the device: a base plate, the upper link, the hinge with its pulley, the forearm link
        sc.add_box(
            "/device/base",
            dimensions=(0.16, 0.22, 0.02),
            color=METAL,
            position=(-0.04, 0.02, UPPER_ARM_M + 0.01),
        )
        sc.add_box(
            "/device/upper",
            dimensions=(0.022, 0.022, UPPER_ARM_M),
            color=METAL,
            position=(0.0, 0.0, UPPER_ARM_M / 2),
        )
        cyl(
            "/device/hinge",
            radius=0.026,
            height=0.05,
            color=(95, 100, 110),
            wxyz=quat_z_to(np.array([0.0, 1.0, 0.0])),
        )
        h["fore"] = sc.add_box("/device/forearm", dimensions=(0.02, 0.02, FOREARM_M), color=METAL)
        # the patient's arm beside the links
        cyl(
            "/patient/upper",
            radius=0.042,
            height=UPPER_ARM_M,
            color=SKIN,
            position=(0.0, LIMB_Y_M, UPPER_ARM_M / 2),
        )
        ball("/patient/elbow", radius=0.04, color=SKIN, position=(0.0, LIMB_Y_M, 0.0))
        h["limb"] = cyl("/patient/forearm", radius=0.034, height=FOREARM_M, color=SKIN)
        h["hand"] = ball("/patient/hand", radius=0.04, color=SKIN)
        h["ghost"] = cyl(
            "/patient/desired", radius=0.037, height=FOREARM_M, color=(60, 200, 110), opacity=0.35
        )
        h["bic"] = cyl("/muscles/biceps", radius=1.0, height=1.0, color=pressure_rgb(0))
        h["tri"] = cyl("/muscles/triceps", radius=1.0, height=1.0, color=pressure_rgb(0))
        h["range"] = None
        self._range: tuple[float, float] | None = None
        h["state"] = gui.add_markdown("**state**: -")
        h["angle"] = gui.add_markdown("θ -, θd -")
        h["press"] = gui.add_markdown("p1 -, p2 -")
        h["estop"] = gui.add_button("E-STOP", color="red")
        h["estop"].on_click(lambda _ev: self._estop())
        self.pose(10.0, 10.0, 0.0, 0.0, 0.005, 0.02)

    def show_range(self, lo_deg: float, hi_deg: float) -> None:
        """The patient's allowed range as an arc around the elbow, from ``lo_deg`` to ``hi_deg``."""
        if not (math.isfinite(lo_deg) and math.isfinite(hi_deg)) or hi_deg <= lo_deg:
            return
        if self._range == (lo_deg, hi_deg):
            return
        self._range = (lo_deg, hi_deg)
        if self.h.get("range") is not None:
            with contextlib.suppress(Exception):
                self.h["range"].remove()
        n = max(2, int((hi_deg - lo_deg) / 3) + 2)
        pts = np.array(
            [
                self.geometry.forearm_dir(lo_deg + (hi_deg - lo_deg) * i / (n - 1)) * ARC_R_M
                + (0.0, LIMB_Y_M, 0.0)
                for i in range(n)
            ]
        )
        self.h["range"] = self.server.scene.add_spline_catmull_rom(
            "/patient/allowed_range", points=pts, color=ARC_RGB, thickness=4.0, thickness_units="screen"
        )

    def _limits(self) -> tuple[float, float] | None:
        """The running session's allowed range, read from the engine's limits (a copy, read-only)."""
        try:
            from backend.engine.layout import L_THETA_MAX, L_THETA_MIN

            L = self.engine.host.L.copy()
            return float(L[L_THETA_MIN]), float(L[L_THETA_MAX])
        except Exception:  # noqa: BLE001 - an engine without limits (tests, no host): no arc
            return None

    def _estop(self) -> None:  # a GUI callback only requests it: the engine's one e-stop call
        with contextlib.suppress(Exception):
            self.engine.request_estop("viewer")

    def pose(self, theta: float, theta_d: float, p1: float, p2: float, x1: float, x2: float) -> None:
        g = self.geometry
        h = self.h
        side = np.array([0.0, LIMB_Y_M, 0.0])
        f = g.forearm_dir(theta)
        q = quat_z_to(f)
        h["fore"].position = tuple(f * FOREARM_M / 2)
        h["fore"].wxyz = q
        h["limb"].position = tuple(f * FOREARM_M / 2 + side)
        h["limb"].wxyz = q
        h["hand"].position = tuple(f * (FOREARM_M + 0.03) + side)
        fd = g.forearm_dir(theta_d)
        h["ghost"].position = tuple(fd * FOREARM_M / 2 + side)
        h["ghost"].wxyz = quat_z_to(fd)
        pts = g.points(theta)
        for key, a, b, x, p in (("bic", "n1", "n2", x1, p1), ("tri", "n3", "n4", x2, p2)):
            d = pts[b] - pts[a]
            length = float(np.linalg.norm(d))
            contraction = min(max(x if math.isfinite(x) else 0.0, 0.0) / 0.04, 1.0)  # ~4 cm: fully contracted
            r = MUSCLE_R_M * (1.0 + contraction)
            h[key].position = tuple((pts[a] + pts[b]) / 2)
            h[key].wxyz = quat_z_to(d)
            h[key].scale = (r, r, max(length, 1e-3))
            h[key].color = pressure_rgb(p)

    # ------------------------------------------------------------------ update thread
    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        while not self._stop.wait(period):
            try:
                self._frame()
            except Exception:  # noqa: BLE001 - the view must never die on a bad sample
                log.exception("viewer frame failed")

    def _frame(self) -> None:
        s = self._sub.latest()
        if s is None:
            return
        values = tuple(s.get(k) if isinstance(s.get(k), float) else math.nan for k in SHOWN)
        th, thd, p1, p2, x1, x2 = values
        if not math.isfinite(th):
            return
        shown = (*values, s.get("state"), s.get("run_id"))
        if not moved(shown, self._shown):
            self.unchanged += 1
            return
        state_changed = self._shown is None or shown[len(SHOWN) :] != self._shown[len(SHOWN) :]
        with self.server.atomic():
            if state_changed and (rng := self._limits()) is not None:
                self.show_range(*rng)
            self.pose(th, thd if math.isfinite(thd) else th, p1, p2, x1, x2)
            self.h["state"].content = f"**state**: {s.get('state')}" + (
                f" · run {s['run_id']}" if s.get("run_id") else ""
            )
            self.h["angle"].content = f"θ {readout(th, 2)}° · θd {readout(thd, 2)}°"
            self.h["press"].content = f"p1 {readout(p1, 2, 0.0)} bar · p2 {readout(p2, 2, 0.0)} bar"
        self._shown = shown
        self.frames += 1
