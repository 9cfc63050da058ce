"""``rehab device-emulator --port P``: a simulated valve/sensor board speaking the UDP device protocol.

It obeys one host at a time (FLT-4) and vents both muscles by itself when no valid command frame arrives
for 50 ms (WDG-2, cannot be disabled). SIGUSR1 presses the board's hardware e-stop (vented and latched,
as a watchdog vent). Events (bound port, claims, releases, watchdog vents, e-stops) are printed as JSON
lines on stdout.
"""

from __future__ import annotations

import argparse

MAX_SECONDS = 7 * 86400.0  # a week; without --seconds it runs until stopped


def _fraction(text: str) -> float:
    v = float(text)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"{text} is outside [0, 1]")
    return v


def _delay_ms(text: str) -> float:
    v = float(text)
    if not 0.0 <= v <= 1000.0:
        raise argparse.ArgumentTypeError(f"{text} is outside [0, 1000] ms")
    return v


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg,unused-ignore]
    p = sub.add_parser(
        "device-emulator",
        help="run a simulated device board (UDP protocol, 50 ms watchdog)",
        description=__doc__,
    )
    p.add_argument("--port", type=int, required=True, help="UDP port to bind (0: any free port, printed)")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback)")
    p.add_argument("--rate", type=float, default=1000.0, help="device rate [Hz] (default 1000)")
    p.add_argument("--loss", type=_fraction, default=0.0, help="fraction of sent frames lost")
    p.add_argument("--rx-loss", type=_fraction, default=0.0, help="fraction of received frames lost")
    p.add_argument(
        "--latency-ms", type=_delay_ms, default=0.0, help="constant added latency of sent frames [ms]"
    )
    p.add_argument(
        "--rx-latency-ms",
        type=_delay_ms,
        default=0.0,
        help="constant added latency of received frames [ms]",
    )
    p.add_argument("--duplicate", type=_fraction, default=0.0, help="fraction of sent frames duplicated")
    p.add_argument(
        "--corrupt", type=_fraction, default=0.0, help="fraction of sent frames with a flipped bit"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the fault injection")
    p.add_argument(
        "--no-realtime",
        action="store_true",
        help="do not ask for SCHED_FIFO (default: asked for, as the engine's loop does; refused quietly)",
    )
    p.add_argument(
        "--seconds", type=float, default=None, help="stop after this long (default: run until killed)"
    )
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import contextlib
    import signal
    import threading

    from backend.arms.emulator import DeviceEmulator, json_events

    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port={args.port} is outside [0, 65535]")
    if not 1.0 <= args.rate <= 10000.0:
        raise ValueError(f"--rate={args.rate:g} is outside [1, 10000] Hz")
    if not 0.0 <= args.latency_ms <= 10000.0:
        raise ValueError(f"--latency-ms={args.latency_ms:g} is outside [0, 10000]")
    if args.seconds is not None and not 0.0 < args.seconds <= MAX_SECONDS:
        raise ValueError(
            f"--seconds={args.seconds:g} is outside (0, {MAX_SECONDS:g}] (omit it to run until stopped)"
        )
    emit = json_events()
    dev = DeviceEmulator(
        args.rate,
        loss=args.loss,
        rx_loss=args.rx_loss,
        latency_s=args.latency_ms / 1e3,
        rx_latency_s=args.rx_latency_ms / 1e3,
        duplicate=args.duplicate,
        corrupt=args.corrupt,
        seed=args.seed,
        on_event=emit,
    )
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGUSR1, lambda *_: dev.request_hardware_estop())
    if args.seconds is not None:
        threading.Timer(args.seconds, stop.set).start()
    with contextlib.suppress(KeyboardInterrupt):
        dev.serve(
            args.port,
            args.host,
            stop,
            ready=lambda port: emit(
                {"event": "listening", "port": port, "epoch": f"{dev.epoch:016x}", "scheduling": dev.realtime}
            ),
            realtime=not args.no_realtime,
        )
    emit({"event": "stopped", **dev.stats})
    return 0
