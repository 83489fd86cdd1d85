"""CRL-CBAM trains, checkpoints, resumes exactly, and beats the random policy."""

from __future__ import annotations

import pytest
import torch

from learn.common import Cancelled, StopRule
from learn.nets import CBAM
from learn.training import load_policy, train
from sim import preset
from sim.evaluation import evaluate
from sim.observation import GRID
from tests.conftest import TINY_HP, MemoryCheckpoint


def test_cbam_shapes_and_attention_ranges() -> None:
    block = CBAM(16, reduction=4, kernel=7)
    x = torch.randn(6, 16, GRID, GRID)
    y = block(x)
    assert y.shape == x.shape
    att = block.last_spatial
    assert att.shape == (6, 1, GRID, GRID) and float(att.min()) >= 0 and float(att.max()) <= 1
    ch = block.channel(x)
    assert ch.shape == (6, 16, 1, 1) and 0 <= float(ch.min()) and float(ch.max()) <= 1


def _params(blob: bytes) -> list[torch.Tensor]:
    from learn.files import read_policy

    return list(read_policy(blob)["state_dict"].values())


def test_same_seed_same_weights() -> None:
    spec = preset("formation-5")
    a = train(spec, "crl_cbam", TINY_HP, 400, seed=3)
    b = train(spec, "crl_cbam", TINY_HP, 400, seed=3)
    assert all(torch.equal(x, y) for x, y in zip(_params(a.policy_blob), _params(b.policy_blob)))


@pytest.mark.parametrize(
    "options",
    [{}, {"prioritised": 0.6, "dueling": True}, {"extra_team": 10}],
    ids=["uniform", "prioritised_dueling", "extra_team"],
)
def test_resume_from_checkpoint_matches_uninterrupted_run(options: dict) -> None:
    """Exact resume, with the priorities of prioritised replay part of the checkpoint."""
    spec = preset("containment-8")
    hp = TINY_HP | options
    full = train(spec, "crl_cbam", hp, 800, seed=11)
    ckpt = MemoryCheckpoint()

    def crash_after_first_checkpoint(p) -> None:
        if ckpt.saves >= 1:
            raise Cancelled()

    with pytest.raises(Cancelled):
        train(
            spec,
            "crl_cbam",
            hp,
            800,
            seed=11,
            progress=crash_after_first_checkpoint,
            checkpoint=ckpt,
        )
    resumed = train(spec, "crl_cbam", hp, 800, seed=11, checkpoint=ckpt)
    assert 0 < resumed.resumed_from < 800
    assert all(
        torch.equal(x, y) for x, y in zip(_params(full.policy_blob), _params(resumed.policy_blob))
    )
    assert resumed.updates == full.updates


def test_an_extra_team_trains_beside_the_scenarios_own() -> None:
    """Its env steps count towards the budget, each team gets one update per vector step, the
    curve keeps the single-team run's cadence, and the policy differs from a single-team run's."""
    spec = preset("formation-5")
    hp = TINY_HP | {"learning_starts": 0}
    one = train(spec, "crl_cbam", hp, 800, seed=5)
    two = train(spec, "crl_cbam", hp | {"extra_team": 8}, 800, seed=5)
    assert one.env_steps == two.env_steps == 800
    # Updates wait for a batch in the buffer: one vector step of 4 environments is not 8 rows.
    assert one.updates == 800 // 4 - 1 and two.updates == 2 * (800 // 8 - 1)
    assert [p["env_steps"] for p in two.curve] == [p["env_steps"] for p in one.curve]
    assert all(p["episodes"] for p in two.curve)
    assert not all(
        torch.equal(x, y) for x, y in zip(_params(one.policy_blob), _params(two.policy_blob))
    )


def test_an_extra_team_that_breaks_a_scenario_rule_is_refused_by_name() -> None:
    from sim.spec import SpecError

    with pytest.raises(SpecError) as err:
        train(preset("containment-8"), "crl_cbam", TINY_HP | {"extra_team": 9}, 200, seed=0)
    assert err.value.field == "extra_team" and "9/2" in str(err.value)


def test_prioritised_replay_draws_in_proportion_and_weights_the_rare() -> None:
    """Rows are drawn in proportion to their priority; the importance weights undo it exactly at
    beta 1 (weight * probability is the same for every row) and the largest weight is 1."""
    import numpy as np

    from learn.replay import Replay
    from sim.world import World

    spec = preset("formation-5")
    world = World(spec, 4, seed=0)
    replay = Replay(spec, 40, np.random.default_rng(0))
    for _ in range(10):
        state = world.state
        actions = np.zeros((4, spec.n_agents), dtype=np.int64)
        out = world.step(actions)
        replay.add(state, actions, out.reward, out.terminated, out.final_state)
    assert np.all(replay.priority == 1.0)  # new rows get the largest priority seen
    td = np.zeros(40)
    td[7] = 9.0  # one transition far more surprising than the rest
    replay.update_priorities(np.arange(40), td, alpha=1.0)
    assert replay.max_priority == pytest.approx(9.001)
    rows, weights, batch = replay.sample_prioritised(4000, beta=1.0)
    share = float(np.mean(rows == 7))
    expected = 9.001 / (9.001 + 39 * 1e-3)
    assert share == pytest.approx(expected, abs=0.02)
    p = replay.priority[rows] / replay.priority.sum()
    assert np.allclose(weights * p, (weights * p)[0], rtol=1e-5) and weights.max() == 1.0
    assert batch[1].shape == (4000, spec.n_agents)
    saved = replay.state_dict()
    other = Replay(spec, 40, np.random.default_rng(1))
    other.load_state_dict(saved)
    assert (
        np.array_equal(other.priority, replay.priority)
        and other.max_priority == replay.max_priority
    )


def test_dueling_head_centres_the_advantages() -> None:
    """Q = V + A - mean(A): the mean over actions of Q is the value stream's output."""
    from learn.common import obs_tensors
    from learn.crl_cbam.params import CrlCbamParams
    from learn.crl_cbam.trainer import QNetwork
    from sim.world import World

    net = QNetwork(CrlCbamParams(**(TINY_HP | {"dueling": True}))).eval()
    obs = World(preset("formation-5"), 2, seed=0).observe()
    with torch.no_grad():
        tensors = obs_tensors(obs)
        q = net(*tensors)
        value = net.value(net.features(*tensors))
    assert torch.allclose(q.mean(dim=-1, keepdim=True), value, atol=1e-6)


def test_policy_runs_on_other_team_sizes_and_maps() -> None:
    out = train(preset("formation-5"), "crl_cbam", TINY_HP, 300, seed=0)
    policy = load_policy(out.policy_blob)
    for name in ("formation-10", "containment-10-6m"):
        res, _ = evaluate(policy, preset(name), 2)
        assert res.episodes == 2
    att = policy.spatial_attention(__import__("sim").World(preset("formation-10"), 2, 0).observe())
    assert att.shape == (2, 10, GRID, GRID)


def test_nstep_returns_match_a_walk_through_each_environment() -> None:
    """The vectorised n-step sample against a plain walk: sum rewards of the same environment's
    next steps, stop at a success (no bootstrap) or at the cap (bootstrap from there)."""
    import numpy as np

    from learn.replay import Replay
    from sim import World

    spec = preset("formation-5", max_steps=6)
    n_envs, steps, gamma = 3, 4, 0.9
    world = World(spec, n_envs, seed=1)
    replay = Replay(spec, 40 * n_envs, np.random.default_rng(0))
    rng = np.random.default_rng(2)
    for _ in range(55):  # wraps the 40-block buffer
        before = world.state
        out = world.step(rng.integers(0, 5, (n_envs, spec.n_agents)))
        replay.add(
            before,
            out.final_state.last_action.astype(np.int64),
            out.reward,
            rng.random(n_envs) < 0.15,
            out.final_state,
        )
    draw = np.random.default_rng(0)
    draw.bit_generator.state = replay.rng.bit_generator.state
    now, actions, ret, discount, boot = replay.sample_nstep(
        64, steps, gamma, n_envs, spec.max_steps
    )
    blocks = replay.capacity // n_envs
    newest = (replay.cursor // n_envs - 1) % blocks
    ages = draw.integers(steps - 1, replay.size // n_envs, size=64)
    envs = draw.integers(0, n_envs, size=64)
    for b, (age, env) in enumerate(zip(ages, envs)):
        total, disc, row = 0.0, 1.0, None
        for k in range(steps):
            row = ((newest - age + k) % blocks) * n_envs + env
            total += disc * replay.reward[row].astype(np.float64)
            disc *= gamma
            if replay.terminated[row]:
                disc = 0.0
                break
            if replay.next["t"][row] >= spec.max_steps:
                break
        first = ((newest - age) % blocks) * n_envs + env
        assert np.allclose(ret[b], total, atol=1e-5)
        assert np.isclose(discount[b], disc, atol=1e-6)
        assert np.array_equal(now.pos[b], replay.now["pos"][first]) and np.array_equal(
            actions[b], replay.actions[first]
        )
        assert np.array_equal(boot.pos[b], replay.next["pos"][row])


# The budget of the validation run that chose the defaults (docs/lab/learners.md): 100 % there.
REGRESSION_BUDGET = 40000


@pytest.mark.slow
@pytest.mark.timeout(1800)  # about a minute on an idle core, far more on a loaded one
def test_learning_regression_crl_cbam_solves_formation_5() -> None:
    """A regression check, not a statistic: CRL-CBAM at its registry defaults, one fixed seed, a
    small budget, must solve at least half of 30 validation episodes of formation-5. It trains as
    a job does, under the stop rule: the run stops once 90 % is confirmed on fresh episodes (at
    24,000 env steps when this was written, 93 % on validation), instead of taking the whole
    budget to show the same thing. docs/results.md has the benchmark over seeds."""
    from sim.evaluation import validation_seeds

    spec = preset("formation-5")
    rule = StopRule(success_rate=90, cap=REGRESSION_BUDGET)
    out = train(spec, "crl_cbam", {}, REGRESSION_BUDGET, seed=0, stop=rule)
    result, _ = evaluate(load_policy(out.policy_blob), spec, 30, validation_seeds(30))
    assert result.success_rate >= 50, (result.summary(), out.stop)


def test_advantage_learning_lowers_only_the_non_greedy_targets() -> None:
    """By hand on one agent: target values (1.0, 0.6, 0.9, 0.2, 0.0) under the target network, so
    the greedy action is 0; taking action 2 (gap 0.1) at alpha 0.5 lowers its target by 0.05, and
    taking the greedy action leaves it as it was."""
    from learn.crl_cbam.trainer import advantage_learning

    q = torch.tensor([[[1.0, 0.6, 0.9, 0.2, 0.0], [1.0, 0.6, 0.9, 0.2, 0.0]]])  # (b=1, n=2, 5)
    y = torch.tensor([[-0.5, -0.5]])
    out = advantage_learning(y, q, torch.tensor([[2, 0]]), 0.5)
    assert torch.allclose(out, torch.tensor([[-0.55, -0.5]]))


def test_policy_from_the_target_network() -> None:
    """`policy_weights: target` keeps the target network's weights and trains the same run: at
    tau 1 the target is the online network after every update, so the policies are the same bit
    for bit; at a small tau they are not, and the updates match."""
    spec = preset("formation-5")
    base = TINY_HP | {"keep_best": False}

    def weights(hp: dict) -> tuple[list[torch.Tensor], int]:
        out = train(spec, "crl_cbam", base | hp, 400, seed=5)
        return _params(out.policy_blob), out.updates

    online, n = weights({"tau": 1.0, "policy_weights": "online"})
    target, m = weights({"tau": 1.0, "policy_weights": "target"})
    assert n == m > 0 and all(torch.equal(x, y) for x, y in zip(online, target))
    online, n = weights({"tau": 0.01, "policy_weights": "online"})
    target, m = weights({"tau": 0.01, "policy_weights": "target"})
    assert n == m and not all(torch.equal(x, y) for x, y in zip(online, target))
