"""The benchmarks' networked device: a ``rehab device-emulator`` child process on loopback.

:class:`EmulatorProcess` starts it on a free port (it prints the port it bound), reads its JSON event
lines on a thread of its own (so its pipe never fills) and stops it on ``close`` / leaving the ``with``
block, also when the benchmark fails or is interrupted (Ctrl-C): SIGTERM, then SIGKILL after a timeout,
and the pipe closed. No emulator outlives the benchmark that started it.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

REHAB = "import sys; from backend.cli import main; sys.exit(main(sys.argv[1:]))"


def _interrupted(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """While a benchmark's children run: SIGTERM (``kill``, ``timeout``) raises the KeyboardInterrupt of
    Ctrl-C in the main thread, so the ``finally`` blocks that stop them run. Elsewhere: nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.signal(signal.SIGTERM, _interrupted)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, before)


class BenchError(RuntimeError):
    """A benchmark could not do its work (a child process that did not start, a server that refused a
    step): the CLI prints its text as one line (``backend.cli.failures.describe``), no traceback."""


class EmulatorError(BenchError):
    """The emulator did not start (its own message is in the text)."""


class EmulatorProcess:
    """A ``rehab device-emulator`` on ``127.0.0.1``; ``port`` is the UDP port it bound."""

    def __init__(self, *extra: str, port: int = 0, start_timeout_s: float = 30.0) -> None:
        self.argv = [sys.executable, "-c", REHAB, "device-emulator", "--port", str(port), *extra]
        self.events: queue.Queue[dict[str, Any]] = queue.Queue()
        self.proc = subprocess.Popen(
            self.argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=os.getcwd(),
        )
        self._reader = threading.Thread(target=self._read, name="rehab-bench-emulator", daemon=True)
        self._reader.start()
        try:
            ev = self.wait_event("listening", start_timeout_s)
        except BaseException:
            err = self._stderr_tail()
            self.close()
            raise EmulatorError(f"the device emulator did not start: {err or 'no output'}") from None
        self.port = int(ev["port"])
        self.epoch = str(ev.get("epoch"))
        self.scheduling = ev.get("scheduling")

    @property
    def pid(self) -> int:
        return self.proc.pid

    def _read(self) -> None:
        assert self.proc.stdout is not None
        with contextlib.suppress(ValueError, OSError):  # the pipe closed under it: the emulator is gone
            for line in self.proc.stdout:
                with contextlib.suppress(ValueError):
                    self.events.put(json.loads(line))

    def _stderr_tail(self) -> str:
        if self.proc.poll() is None or self.proc.stderr is None:
            return ""
        with contextlib.suppress(ValueError, OSError):
            lines = self.proc.stderr.read().strip().splitlines()
            return lines[-1] if lines else ""
        return ""

    def wait_event(self, name: str, timeout_s: float) -> dict[str, Any]:
        """The next event called ``name`` (earlier others are dropped); TimeoutError if none in time."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no {name!r} event from the device emulator within {timeout_s:g} s")
            try:
                ev = self.events.get(timeout=min(left, 0.5))
            except queue.Empty:
                if self.proc.poll() is not None and self.events.empty():
                    raise TimeoutError(f"the device emulator exited ({self.proc.returncode})") from None
                continue
            if ev.get("event") == name:
                return ev

    def drain(self) -> list[dict[str, Any]]:
        out = []
        with contextlib.suppress(queue.Empty):
            while True:
                out.append(self.events.get_nowait())
        return out

    def signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)

    def close(self, timeout_s: float = 5.0) -> int | None:
        """Stop it (SIGTERM, then SIGKILL) and wait for it; its exit code. Safe to call more than once."""
        p = self.proc
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(signal.SIGCONT)  # a stopped process would not see the SIGTERM
                p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout_s)
        for stream in (p.stdout, p.stderr):
            if stream is not None:
                with contextlib.suppress(OSError, ValueError):
                    stream.close()
        self._reader.join(timeout_s)
        return p.returncode

    def __enter__(self) -> EmulatorProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
