"""Keep the loop's CPU awake on a virtual machine: a ``SCHED_IDLE`` thread spinning, compiled and without the
GIL, on the CPU the loop thread is pinned to.

Why (docs/engine.md): on a 2-vCPU KVM guest a bare ``SCHED_FIFO`` 1 kHz loop (sleep to the deadline minus
80 µs, then spin) with nothing else running was > 1 ms late in 334-945 periods a minute.
While the loop sleeps its vCPU has nothing to run and halts; the hypervisor then takes it off its host CPU,
and the wake-up at the next deadline waits for the host's scheduler. With a ``SCHED_IDLE`` thread spinning
on the loop's CPU the vCPU never halts: 18 such periods a minute. ``SCHED_IDLE`` runs only when nothing
else wants the CPU, any other thread preempts it, and the loop (``SCHED_FIFO``) preempts it at every
wake-up. Its price: that CPU shows 100 % busy, so it draws power and, on a shared host, host CPU time.

``REHAB_LOOP_KEEP_AWAKE``: ``auto`` (the default) keeps the CPU awake only under a hypervisor (the ``hypervisor``
CPU flag), when the loop has ``SCHED_FIFO`` and the process may use two CPUs or more; ``on`` and ``off``
force it. On real hardware the same job is done by the kernel (``idle=poll``, isolated cores).
"""

from __future__ import annotations

import logging
import os
import threading

import numpy as np

from backend.engine.core import fence, jit

log = logging.getLogger("rehab.keep_awake")
MODES = ("auto", "on", "off")


@jit
def spin_until_set(flag: np.ndarray) -> int:
    """Spin until ``flag[0]`` is set (the fence makes every pass read it again)."""
    passes = 0
    while flag[0] == 0:
        fence()
        passes += 1
    return passes


def under_hypervisor(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """The CPU says it runs under a hypervisor (x86's ``hypervisor`` flag)."""
    try:
        with open(cpuinfo) as f:
            return any(line.startswith("flags") and "hypervisor" in line.split() for line in f)
    except OSError:
        return False


def decide(mode: str, realtime: bool, cpus: set[int], hypervisor: bool) -> tuple[int | None, str]:
    """(the CPU to keep awake, or None; why), for the loop thread's CPU set ``cpus``."""
    if mode not in MODES:
        raise ValueError(f"loop_keep_awake must be one of {', '.join(MODES)}, not {mode!r}")
    if mode == "off":
        return None, "off (REHAB_LOOP_KEEP_AWAKE=off)"
    if not cpus:
        return None, "off: no CPU to pin the loop to"
    if mode == "auto":
        if not hypervisor:
            return None, "off: not a virtual machine (auto)"
        if not realtime:
            return None, "off: the loop has no real-time priority (auto)"
        if len(cpus) < 2:
            return None, "off: one CPU only (auto)"
    return max(cpus), "on (REHAB_LOOP_KEEP_AWAKE=on)" if mode == "on" else "on: a virtual machine (auto)"


class KeepAwake:
    """Pins the calling (loop) thread to ``cpu`` and spins a ``SCHED_IDLE`` thread there until ``stop``."""

    def __init__(self, cpu: int) -> None:
        self.cpu = cpu
        self._flag = np.zeros(1, dtype=np.int64)
        self._thread: threading.Thread | None = None
        self.error: str | None = None

    def pin_caller(self) -> None:
        os.sched_setaffinity(0, {self.cpu})

    def start(self) -> None:
        """From a thread of normal priority: the spinner must never inherit the loop's ``SCHED_FIFO``."""
        spin_until_set(np.ones(1, dtype=np.int64))  # compiled (or loaded) here, not in the spinner
        self._thread = threading.Thread(target=self._main, name="rehab-keep-awake", daemon=True)
        self._thread.start()

    def _main(self) -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
            os.sched_setaffinity(0, {self.cpu})
        except (OSError, AttributeError) as exc:  # never spin at any other priority
            self.error = f"{type(exc).__name__}: {exc}"
            log.warning("keep-awake spinner not started on CPU %d (%s)", self.cpu, self.error)
            return
        spin_until_set(self._flag)

    @property
    def spinning(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def stop(self) -> None:
        self._flag[0] = 1
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
