"""What every bench measures with: a timed case, a stopwatch, the host it ran on, and the kept
steps of a resumable bench.

`time_case` warms a call up untimed, then times it (a count of calls, or as many as fit in a
number of seconds) and keeps each call's wall and CPU seconds; `Timing` reads medians, percentiles
and rates from them. `Host.now()` is the one description of the machine that every bench prints:
CPU model and vector extensions, cores, load average, torch threads (when torch is loaded) and the
date. Training is deterministic per host (its float kernels), and what shared the cores bears on
every wall time, so each figure is named by both.
"""

from __future__ import annotations

import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


def percentile(samples: Sequence[float], q: float) -> float:
    """The q-th percentile (0 to 100), interpolated between the two nearest ranks (NumPy's
    default); nan without samples."""
    xs = sorted(samples)
    if not xs:
        return math.nan
    pos = (len(xs) - 1) * q / 100
    lo = math.floor(pos)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


@dataclass
class Timing:
    """Seconds per call, wall and this process's CPU, in the order the calls ran."""

    wall: list[float] = field(default_factory=list)
    cpu: list[float] = field(default_factory=list)

    @property
    def calls(self) -> int:
        return len(self.wall)

    def ms(self, q: float) -> float:
        """The q-th percentile of the wall time per call, in milliseconds (50: the median)."""
        return 1000 * percentile(self.wall, q)

    @property
    def median_ms(self) -> float:
        return self.ms(50)

    @property
    def max_ms(self) -> float:
        return 1000 * max(self.wall, default=math.nan)

    def cpu_ms(self, q: float) -> float:
        return 1000 * percentile(self.cpu, q)

    def rate(self, per_call: float = 1.0) -> float:
        """Units per second of wall time, at `per_call` units a call (agent-steps, actions)."""
        total = sum(self.wall)
        return per_call * self.calls / total if total else math.nan

    def add(self, wall: float, cpu: float = math.nan) -> None:
        self.wall.append(wall)
        self.cpu.append(cpu)


def time_case(
    fn: Callable[[], object],
    *,
    repeats: int | None = None,
    seconds: float | None = None,
    min_calls: int = 1,
    max_calls: int | None = None,
    warmup: int = 0,
    warmup_s: float | None = None,
) -> Timing:
    """Call `fn` `warmup` times untimed (fewer once `warmup_s` seconds have passed: allocations,
    caches, a JIT's first call), then time it: `repeats` calls, or as many as fit in `seconds`
    (at least `min_calls`, at most `max_calls`)."""
    if (repeats is None) == (seconds is None):
        raise ValueError("time a case by repeats or by seconds, not both")
    warm_end = time.perf_counter() + (math.inf if warmup_s is None else warmup_s)
    for _ in range(warmup):
        fn()
        if time.perf_counter() > warm_end:
            break
    timing = Timing()
    end = time.perf_counter() + (seconds or 0.0)

    def more() -> bool:
        if repeats is not None:
            return timing.calls < repeats
        if max_calls is not None and timing.calls >= max_calls:
            return False
        return time.perf_counter() < end or timing.calls < min_calls

    while more():
        c0, w0 = time.process_time(), time.perf_counter()
        fn()
        timing.add(time.perf_counter() - w0, time.process_time() - c0)
    return timing


class Stopwatch:
    """Wall and CPU seconds since it started, less the spans spent inside `paused()` (an
    evaluation outside the clock, for instance)."""

    def __init__(self) -> None:
        self._wall0, self._cpu0 = time.perf_counter(), time.process_time()

    @property
    def wall_s(self) -> float:
        return time.perf_counter() - self._wall0

    @property
    def cpu_s(self) -> float:
        return time.process_time() - self._cpu0

    @contextmanager
    def paused(self) -> Iterator[None]:
        wall, cpu = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            self._wall0 += time.perf_counter() - wall
            self._cpu0 += time.process_time() - cpu


def cpu() -> tuple[str, list[str]]:
    """The CPU model and which of AVX2, AVX-512 and AMX it has: the float kernels training runs
    differ between these, so timings are compared on one host only."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
            elif line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break  # model name comes first in each processor's block
    except OSError:
        pass
    return model, [f for f in ("avx2", "avx512f", "amx_tile") if f in flags]


@dataclass(frozen=True)
class Host:
    """The machine a bench ran on, read at one moment (`Host.now()`)."""

    cpu: str  # model and vector extensions: "AMD EPYC (avx2)"
    cores: int
    load: tuple[float, float, float]  # load average over 1, 5 and 15 minutes
    torch_threads: int | None  # None where the bench never loaded torch
    at: float  # seconds since the epoch

    @classmethod
    def now(cls) -> Host:
        model, isa = cpu()
        torch = sys.modules.get("torch")
        return cls(
            cpu=f"{model} ({', '.join(isa) or 'no AVX2'})",
            cores=os.cpu_count() or 1,
            load=os.getloadavg(),
            torch_threads=torch.get_num_threads() if torch is not None else None,
            at=time.time(),
        )

    @property
    def machine(self) -> str:
        """`AMD EPYC (avx2), 2 cores`: the host without the moment."""
        return f"{self.cpu}, {self.cores} cores"

    @property
    def load_average(self) -> str:
        return " / ".join(f"{x:.2f}" for x in self.load)

    def date(self, fmt: str = "%Y-%m-%d %H:%M UTC") -> str:
        return time.strftime(fmt, time.gmtime(self.at))

    def describe(self, after: Host | None = None) -> str:
        """`AMD EPYC (avx2), 2 cores, load average 0.41 / 0.50 / 0.60, 1 torch thread,
        2026-12-24 03:05 UTC`; with `after`, the load at both ends and the span between them."""
        load = f"load average {self.load_average}"
        when = self.date()
        if after is not None:
            load += f" before, {after.load_average} after"
            same_day = self.date("%Y-%m-%d") == after.date("%Y-%m-%d")
            when = f"{self.date('%Y-%m-%d %H:%M')} to {after.date('%H:%M' if same_day else '%Y-%m-%d %H:%M')} UTC"
        threads = self.torch_threads
        torch = "" if threads is None else f", {threads} torch thread{'' if threads == 1 else 's'}"
        return f"{self.machine}, {load}{torch}, {when}"


def say(msg: str) -> None:
    """A bench's progress line, stamped with the time of day."""
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def observed(record: dict[str, Any]) -> int:
    """The observation version a record's policies saw; records from before the field are 1's."""
    return int(record.get("observation", 1))


class Kept:
    """The finished steps of a resumable bench, one JSON each under its git-ignored folder."""

    def __init__(self, out: Path) -> None:
        self.out = out

    def path(self, name: str) -> Path:
        return self.out / f"{name}.json"

    def load(self, name: str) -> Any:
        path = self.path(name)
        return json.loads(path.read_text()) if path.exists() else None

    def save(self, name: str, value: Any) -> None:
        self.path(name).parent.mkdir(parents=True, exist_ok=True)
        self.path(name).write_text(json.dumps(value, indent=1, default=str))
