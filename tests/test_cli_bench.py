"""``rehab bench``'s options: bad values exit 2 with one line naming the option, before anything starts."""

from __future__ import annotations

import pytest

from backend.cli import main


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["bench", "loop", "--rps", "5"], "--rps=5.0 is outside [10, 5000]"),
        (["bench", "api", "--rps", "9000"], "--rps=9000.0 is outside [10, 5000]"),
        (["bench", "loop", "--trials", "-1"], "--trials=-1 is outside [0, 100000]"),
        (["bench", "loop", "--seconds", "0.5"], "--seconds=0.5 is outside [1, 3600]"),
    ],
)
def test_bench_refuses_bad_options(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert needle in err, err


def test_benches_measure_with_a_1_ms_switch_interval_and_restore_it() -> None:
    """The load's event loop must not wait up to 5 ms for the bench's own threads (bench_http)."""
    import sys

    from backend.bench_http import measuring_switch_interval

    before = sys.getswitchinterval()
    sys.setswitchinterval(5e-3)
    try:
        with measuring_switch_interval():
            assert sys.getswitchinterval() == pytest.approx(1e-3)
        assert sys.getswitchinterval() == pytest.approx(5e-3)
        with pytest.raises(RuntimeError), measuring_switch_interval():
            raise RuntimeError("a bench that fails still restores it")
        assert sys.getswitchinterval() == pytest.approx(5e-3)
    finally:
        sys.setswitchinterval(before)


def test_bench_core_reports_the_best_and_the_median_of_its_repeats() -> None:
    """The single-run figure is the best of the repeats (other load only adds time), the median beside it."""
    from backend.bench_core import realtime_factor

    best, median = realtime_factor(0.5, repeats=3)
    assert best >= median > 0.0


def test_bench_loop_tries_again_until_each_stop_path_has_its_figures() -> None:
    """--trials counts figures per path: a trial the loaded machine spoiled (a run tripped before it ran)
    is tried again on its path, within the attempts allowed, and the paths stay in turn."""
    from backend.bench_loop import MAX_ATTEMPTS_PER_TRIAL, TRIAL_PATHS, next_trial_path

    figures = {p: 0 for p in TRIAL_PATHS}
    attempts = {p: 0 for p in TRIAL_PATHS}
    order = []
    spoiled = {1, 4, 5}  # the 2nd, 5th and 6th trials give no figure
    while (path := next_trial_path(TRIAL_PATHS, figures, attempts, 2)) is not None:
        attempts[path] += 1
        if len(order) not in spoiled:
            figures[path] += 1
        order.append(path)
    assert figures == {p: 2 for p in TRIAL_PATHS}
    assert order == [
        *("api_estop", "port_estop", "port_estop", "port_stop"),  # the 2nd trial spoiled: port_estop again
        *("api_estop", "api_estop", "api_estop", "port_estop", "port_stop"),  # the 5th and 6th: api again
    ]
    # a path that never gives a figure stops after its attempts; the others are not held up
    figures = {p: 0 for p in TRIAL_PATHS}
    attempts = {p: 0 for p in TRIAL_PATHS}
    while (path := next_trial_path(TRIAL_PATHS, figures, attempts, 3)) is not None:
        attempts[path] += 1
        figures[path] += path != "port_stop"
    assert figures == {"api_estop": 3, "port_estop": 3, "port_stop": 0}
    assert attempts["port_stop"] == MAX_ATTEMPTS_PER_TRIAL * 3
