"""What every bench measures with: a timed case (warm-up, then repeats or a time budget), its
percentiles, a stopwatch that pauses, and the host description each bench prints."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from bench.runner import Host, Stopwatch, percentile, time_case


def test_percentiles_interpolate_between_ranks_as_numpy_does() -> None:
    xs = [5.0, 1.0, 4.0, 2.0, 3.0, 9.0, 7.0]
    for q in (0, 25, 50, 95, 99, 100):
        assert percentile(xs, q) == pytest.approx(float(np.percentile(xs, q)))
    assert math.isnan(percentile([], 50))


def test_a_case_is_warmed_up_then_timed_by_repeats_or_by_seconds() -> None:
    calls = []
    timing = time_case(lambda: calls.append(1), repeats=5, warmup=2)
    assert len(calls) == 7 and timing.calls == 5 and len(timing.cpu) == 5
    assert timing.median_ms >= 0 and timing.max_ms >= timing.median_ms
    assert timing.rate(10) > 0 and timing.cpu_ms(50) >= 0
    by_time = time_case(lambda: time.sleep(0.001), seconds=0.02, max_calls=5)
    assert 1 <= by_time.calls <= 5
    assert time_case(lambda: None, seconds=0.0, min_calls=3).calls == 3
    with pytest.raises(ValueError):
        time_case(lambda: None)


def test_a_stopwatch_leaves_out_its_paused_spans() -> None:
    clock = Stopwatch()
    with clock.paused():
        time.sleep(0.05)
    assert clock.wall_s < 0.04 and clock.cpu_s < 0.04


def test_the_host_names_its_cpu_cores_load_threads_and_time() -> None:
    host = Host("AMD EPYC (avx2)", 2, (0.41, 0.5, 0.6), 1, 0.0)
    later = Host("AMD EPYC (avx2)", 2, (1.2, 0.9, 0.7), 1, 600.0)
    assert host.machine == "AMD EPYC (avx2), 2 cores"
    assert host.describe() == (
        "AMD EPYC (avx2), 2 cores, load average 0.41 / 0.50 / 0.60, 1 torch thread, "
        "1970-01-01 00:00 UTC"
    )
    assert host.describe(later) == (
        "AMD EPYC (avx2), 2 cores, load average 0.41 / 0.50 / 0.60 before, 1.20 / 0.90 / 0.70 "
        "after, 1 torch thread, 1970-01-01 00:00 to 00:10 UTC"
    )
    now = Host.now()
    assert now.cores >= 1 and "cores, load average" in now.describe()
