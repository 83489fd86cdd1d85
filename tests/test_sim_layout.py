"""The obstacle layout, scored in blocks, is the layout of one candidate per round: the same draws
and the same choice, so that no scenario's obstacles moved when it was vectorised."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sim import layout
from sim.spec import ScenarioSpec, SpecError


def one_at_a_time(spec: ScenarioSpec) -> np.ndarray:
    """sim.layout.obstacles as it was written first: one candidate layout per round."""
    count = spec.n_obstacles
    assert count is not None
    if count == 0:
        return np.zeros((0, 2))
    rng = np.random.default_rng([spec.seed, 0x0B5])
    gap = 4 * spec.agent_radius
    half = spec.map_size / 2 - spec.obstacle_radius - gap
    if half <= 0:
        raise SpecError("n_obstacles", "the map is too small for obstacles")
    probes = layout._landmark_candidates(spec, np.random.default_rng([spec.seed, 0x9B0BE]), 1, 256)
    best, best_ok = None, -1.0
    for _ in range(200):
        cand = rng.uniform(-half, half, size=(count, 2))
        apart = np.linalg.norm(cand[:, None] - cand[None], axis=-1) + np.eye(count) * 1e9
        if (apart < 2 * spec.obstacle_radius + gap).any():
            continue
        ok = layout._landmarks_clear(spec, probes[0], cand[None]).mean()
        if ok > best_ok:
            best, best_ok = cand, ok
        if ok >= 0.5:
            break
    if best is None or best_ok <= 0.05:
        raise SpecError("n_obstacles", "cannot place them")
    return best


@st.composite
def scenarios(draw) -> ScenarioSpec:
    kind = draw(st.sampled_from(["formation", "containment"]))
    m = 1 if kind == "formation" else draw(st.integers(2, 5))
    per = draw(st.integers(2, 8)) if kind == "containment" else 1
    n = m * per if kind == "containment" else draw(st.integers(2, 40))
    try:
        return ScenarioSpec(
            kind=kind,
            n_agents=n,
            n_landmarks=m,
            map_size=draw(st.floats(2.0, 16.0)),
            n_obstacles=draw(st.integers(0, 7)),
            seed=draw(st.integers(0, 2**31 - 1)),
        )
    except SpecError:
        return ScenarioSpec(
            kind="formation", n_agents=5, n_landmarks=1, seed=draw(st.integers(0, 1000))
        )


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenarios())
def test_blocks_choose_what_one_candidate_per_round_chose(spec: ScenarioSpec) -> None:
    try:
        expected: np.ndarray | None = one_at_a_time(spec)
    except SpecError:
        expected = None
    try:
        got: np.ndarray | None = layout.obstacles(spec)
    except SpecError:
        got = None
    assert (expected is None) == (got is None)
    if expected is not None:
        assert got is not None and np.array_equal(got, expected)
