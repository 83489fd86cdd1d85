"""The observation and assignment kernels on numba's threads (sim.set_threads) give the serial
kernels' arrays bit for bit, on random states and along a world's trajectory, and the serial
kernels still give what they gave before they were split into per-environment bodies
(2026-12-24): the digests below were taken from the kernels of that day."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from sim import World, preset, set_threads
from sim.assignment import match
from sim.kernels import THREADED_MIN_BATCH, threaded, threads
from sim.observation import observe
from sim.spec import ScenarioSpec
from sim.state import State

# sha256 of `observe` and `match` on random states, taken with the kernels before they were split
# into per-environment bodies. Uniform draws only: no sin or cos enters the inputs, since NumPy
# picks its SIMD kernels by CPU and those may round the last bit differently on another host.
DIGESTS = {
    "formation-15": "47949dd7755001141485140b57d8663d19f1ccfa4ac2740424c925600c5f6074",
    "containment-8": "2b97af3cf81bcdfaef9ba329c4f544ea622155d271795c0858fabca0158600f0",
    "formation-5-6m": "c9a507bccb7b3aa6ec5d5abb376c1e305b747d5c02fb73fc585d1a7b946f0a69",
}


def random_state(name: str, batch: int, seed: int) -> tuple[ScenarioSpec, State, np.ndarray]:
    spec = preset(name)
    rng = np.random.default_rng(seed)
    half, n, m = spec.map_size / 2, spec.n_agents, spec.n_landmarks
    assert spec.n_obstacles is not None  # resolved by the spec
    state = State(
        pos=rng.uniform(-half, half, (batch, n, 2)),
        landmarks=rng.uniform(-half, half, (batch, m, 2)),
        obstacles=rng.uniform(-half, half, (batch, spec.n_obstacles, 2)),
        t=rng.integers(0, spec.max_steps, batch),
        last_action=rng.integers(0, 5, (batch, n)).astype(np.int8),
    )
    return spec, state, rng.uniform(-half, half, (batch, n, 2))


def kernels_digest(name: str) -> str:
    h = hashlib.sha256()
    for seed in range(8):
        spec, state, slot_pos = random_state(name, 16, seed)
        obs = observe(spec, state, slot_pos)
        dist, col = match(state.pos, slot_pos)
        for part in (*obs, dist, col):
            h.update(np.ascontiguousarray(part).tobytes())
    return h.hexdigest()


def trajectory(name: str) -> list[bytes]:
    """40 steps of 16 environments, auto-reset on: every observation and matched distance."""
    spec = preset(name)
    world = World(spec, 16, seed=3)
    actions = np.random.default_rng(4).integers(0, 5, (40, 16, spec.n_agents))
    obs, out = world.observe(), []
    for a in actions:
        out += [np.ascontiguousarray(p).tobytes() for p in obs]
        step = world.step(a)
        out.append(step.distance.tobytes())
        obs = step.obs
    return out


@pytest.mark.parametrize("name", sorted(DIGESTS))
def test_the_serial_kernels_give_what_they_gave_before_the_split(name: str) -> None:
    assert threads() == 1
    assert kernels_digest(name) == DIGESTS[name]


@pytest.mark.parametrize("name", sorted(DIGESTS))
def test_threads_give_the_serial_kernels_bits(name: str) -> None:
    serial, world_serial = kernels_digest(name), trajectory(name)
    set_threads(2)
    try:
        assert threads() == 2 and threaded(16) and not threaded(THREADED_MIN_BATCH - 1)
        assert kernels_digest(name) == serial
        assert trajectory(name) == world_serial
    finally:
        set_threads(1)


def test_a_thread_count_below_one_is_refused() -> None:
    with pytest.raises(ValueError, match="at least 1"):
        set_threads(0)
    assert threads() == 1
