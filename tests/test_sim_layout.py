"""The obstacle layout does not depend on how its candidates are blocked: scored in blocks of
1, 2, 4, ... (as `obstacles` does), in any other blocks, or one per round as it was first
written, a scenario gets the same obstacles, so none moved when the search was vectorised."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sim import layout
from sim.spec import ScenarioSpec, SpecError


@st.composite
def scenarios(draw) -> ScenarioSpec:
    kind = draw(st.sampled_from(["formation", "containment"]))
    m = 1 if kind == "formation" else draw(st.integers(2, 5))
    n = m * draw(st.integers(2, 8)) if kind == "containment" else draw(st.integers(2, 40))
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


def placed(spec: ScenarioSpec, blocks: list[int] | None) -> np.ndarray | str:
    try:
        return layout.obstacles(spec) if blocks is None else layout.place_obstacles(spec, blocks)
    except SpecError as exc:
        return exc.message


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenarios(), st.lists(st.integers(1, 60), min_size=1, max_size=12))
def test_the_blocks_do_not_change_the_layout(spec: ScenarioSpec, cuts: list[int]) -> None:
    one_per_round = placed(spec, [1] * 200)
    others = [cut for cut in cuts if cut < 200]
    blocks = [b for b in np.diff([0, *sorted(set(others)), 200]).tolist() if b]  # sums to 200
    for got in (placed(spec, None), placed(spec, blocks)):
        if isinstance(one_per_round, str):
            assert got == one_per_round
        else:
            assert not isinstance(got, str) and np.array_equal(got, one_per_round)
