"""The observation and assignment kernels on numba's threads (sim.set_threads) give the serial
kernels' arrays bit for bit, and the serial kernel is still the one the digests below were
taken from (before the kernel was split into per-environment bodies, 2026-12-24)."""

from __future__ import annotations

import hashlib
from collections.abc import Iterator

import numpy as np
import pytest

from sim import World, preset, set_threads
from sim.kernels import THREADED_MIN_BATCH, threaded, threads

# sha256 over 40 steps of 16 environments (seed 3, random actions from seed 4, auto-reset on)
# of every observation's grid, vector and adjacency and every step's matched distances.
DIGESTS = {
    "formation-15": "ff9e5f43ec037b916de5d43dfe45ce59487dba7d7d247e4d6a4c89386ea9a9f8",
    "containment-8": "667b31c0f3afa322de4239ae1c80a90960deee7705163c03299d8e4ca5c6aad0",
    "formation-5-6m": "55b40b312f1fa2bd3e2da39d8a05b890b9ff3a5e37147626e499e5c639765200",
}


def trajectory_digest(name: str) -> str:
    spec = preset(name)
    world = World(spec, 16, seed=3)
    actions = np.random.default_rng(4).integers(0, 5, (40, 16, spec.n_agents))
    h = hashlib.sha256()
    obs = world.observe()
    for a in actions:
        for part in (obs.grid, obs.vec, obs.adj):
            h.update(np.ascontiguousarray(part).tobytes())
        out = world.step(a)
        h.update(np.ascontiguousarray(out.distance).tobytes())
        obs = out.obs
    return h.hexdigest()


@pytest.fixture
def two_threads() -> Iterator[None]:
    set_threads(2)
    try:
        yield
    finally:
        set_threads(1)


@pytest.mark.parametrize("name", sorted(DIGESTS))
def test_the_serial_kernels_give_the_recorded_trajectory(name: str) -> None:
    assert threads() == 1
    assert trajectory_digest(name) == DIGESTS[name]


@pytest.mark.parametrize("name", sorted(DIGESTS))
def test_threads_give_the_serial_kernels_bits(name: str, two_threads: None) -> None:
    assert threads() == 2 and threaded(16) and not threaded(THREADED_MIN_BATCH - 1)
    assert trajectory_digest(name) == DIGESTS[name]


def test_a_thread_count_below_one_is_refused() -> None:
    with pytest.raises(ValueError, match="at least 1"):
        set_threads(0)
    assert threads() == 1
