"""Every registered algorithm, by being registered: tiny real training runs that checkpoint, resume
to the same parameters, evaluate, load, respect the team-size rule, stop on NaN, and go through
the job path. A new algorithm is tested by adding it to the registry (BenchMARL's habit)."""

from __future__ import annotations

import importlib
from typing import Any

import numpy as np
import pytest
import torch
from sqlalchemy import select

from app.jobs import service as jobs
from learn import registry
from learn.common import Cancelled
from learn.files import read_policy
from learn.training import load_policy, train
from sim import preset
from sim.evaluation import RandomPolicy, evaluate
from tests.conftest import TINY_HP, MemoryCheckpoint

ALGORITHMS = sorted(registry.ALGORITHMS)
# What keeps each algorithm's tiny run short beyond TINY_HP's shared fields.
EXTRA: dict[str, dict[str, Any]] = {"r_maddpg": {"seq_len": 4}, "transfer": {"rollout_steps": 25}}


def tiny(algorithm: str) -> dict[str, Any]:
    fields = registry.get(algorithm).params.model_fields
    return {k: v for k, v in TINY_HP.items() if k in fields} | EXTRA.get(algorithm, {})


def params(blob: bytes) -> list[torch.Tensor]:
    return list(read_policy(blob)["state_dict"].values())


def test_every_entry_is_complete() -> None:
    for name, entry in registry.ALGORITHMS.items():
        module = entry.trainer()  # every algorithm has its trainer and its exporter
        assert callable(module.train) and callable(module.load_policy) and module.NAME == name
        assert callable(entry.exporter().graph), name
        for p in entry.space():
            assert p["description"], (name, p["name"])
            if p["type"] in ("int", "float"):
                assert p["low"] is not None and p["high"] is not None, (name, p["name"])
        registry.parse(name, tiny(name))  # the tiny settings are inside the bounds


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_same_seed_same_weights(algorithm: str) -> None:
    spec = preset("formation-5")
    a = train(spec, algorithm, tiny(algorithm), 300, seed=3)
    b = train(spec, algorithm, tiny(algorithm), 300, seed=3)
    assert a.updates > 0 and a.updates == b.updates
    assert all(torch.equal(x, y) for x, y in zip(params(a.policy_blob), params(b.policy_blob)))


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_credit_reaches_the_learner(algorithm: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """`credit` decides what the learner is paid: with `own` it sees the world's per-agent rewards,
    with `team` their mean given to every agent; the two runs then learn different weights."""
    import learn.common as common

    seen: dict[str, list[np.ndarray]] = {"own": [], "team": []}
    real = common.credited

    def spy(reward: np.ndarray, credit: str) -> np.ndarray:
        out = real(reward, credit)
        seen[credit].append((reward.copy(), out.copy()))
        return out

    monkeypatch.setattr(common, "credited", spy)
    # The trainer's own module too, where it imported the name (transfer's rollouts).
    monkeypatch.setattr(
        registry.get(algorithm).trainer().__name__ + ".credited", spy, raising=False
    )
    spec = preset("containment-8")
    runs = {
        c: train(spec, algorithm, tiny(algorithm) | {"credit": c, "keep_best": False}, 300, seed=5)
        for c in ("own", "team")
    }
    own_in, own_out = seen["own"][-1]
    team_in, team_out = seen["team"][-1]
    assert np.array_equal(own_out, own_in) and not np.allclose(
        own_in, own_in.mean(axis=1, keepdims=True)
    )
    assert (
        np.allclose(team_out, team_in.mean(axis=1, keepdims=True))
        and team_out.shape == team_in.shape
    )
    assert not all(
        torch.equal(x, y)
        for x, y in zip(params(runs["own"].policy_blob), params(runs["team"].policy_blob))
    )


REPLAY_LEARNERS = [a for a in ALGORITHMS if "lr_final" in registry.get(a).params.model_fields]


def test_anneal_lr_is_linear_from_each_groups_rate_to_its_fraction() -> None:
    from learn.common import anneal_lr

    opt = torch.optim.Adam(
        [
            {"params": [torch.zeros(1, requires_grad=True)], "lr": 1e-3},
            {"params": [torch.zeros(1, requires_grad=True)], "lr": 4e-3},
        ]
    )
    other = torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=2e-3)
    for progress, scale in ((0.0, 1.0), (0.5, 0.55), (1.0, 0.1), (2.0, 0.1)):
        anneal_lr(0.1, progress, opt, other)
        assert [g["lr"] for g in opt.param_groups + other.param_groups] == pytest.approx(
            [1e-3 * scale, 4e-3 * scale, 2e-3 * scale]
        )
    resumed = torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=2e-3)
    resumed.load_state_dict(other.state_dict())  # the first rate travels with a checkpoint
    anneal_lr(0.1, 0.5, resumed)
    assert resumed.param_groups[0]["lr"] == pytest.approx(2e-3 * 0.55)


@pytest.mark.parametrize("algorithm", REPLAY_LEARNERS)
def test_lr_final_decays_the_learners_rates(
    algorithm: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """`lr_final` < 1 lowers every optimiser's rate as the budget is spent (the default, 1, keeps
    it), so the two runs learn different weights from the same data."""
    import learn.common as common

    rates: list[float] = []
    real = common.optimise

    def spy(opt: torch.optim.Optimizer, *args: Any) -> float:
        rates.append(opt.param_groups[0]["lr"])
        return real(opt, *args)

    module = registry.get(algorithm).trainer()
    # R-MADDPG trains through MADDPG's update.
    monkeypatch.setattr(
        module if hasattr(module, "optimise") else importlib.import_module("learn.maddpg.trainer"),
        "optimise",
        spy,
    )
    spec = preset("formation-5")
    const = train(spec, algorithm, tiny(algorithm) | {"keep_best": False}, 400, seed=4)
    assert len(set(rates)) <= 2  # one rate per optimiser (MADDPG's actors and critics)
    rates.clear()
    decayed = train(
        spec, algorithm, tiny(algorithm) | {"keep_best": False, "lr_final": 0.1}, 400, seed=4
    )
    first = max(rates[:2])
    assert all(r <= first for r in rates) and max(rates[-2:]) < 0.2 * first  # near 0.1x at the end
    assert not all(
        torch.equal(x, y) for x, y in zip(params(const.policy_blob), params(decayed.policy_blob))
    )


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_keep_best_returns_the_best_curve_points_weights(algorithm: str) -> None:
    """keep_best: the policy has the weights of the best learning-curve point (success, then
    steps, then reward, later points winning ties); without it, the last weights."""
    from learn.common import curve_score

    seen: list[tuple[dict[str, float], list[torch.Tensor]]] = []

    def watch(p) -> None:
        if p.evaluation is not None:
            policy = p.policy()
            net = getattr(policy, "net", None) or policy.actors
            seen.append((p.evaluation, [t.detach().clone() for t in net.state_dict().values()]))

    spec = preset("formation-5")
    kept = train(
        spec, algorithm, tiny(algorithm) | {"keep_best": True}, 400, seed=2, progress=watch
    )
    best = max(range(len(seen)), key=lambda i: (curve_score(seen[i][0]), i))
    assert kept.kept_at == seen[best][0]["env_steps"]
    assert all(torch.equal(x, y) for x, y in zip(params(kept.policy_blob), seen[best][1]))
    seen.clear()
    last = train(
        spec, algorithm, tiny(algorithm) | {"keep_best": False}, 400, seed=2, progress=watch
    )
    assert last.kept_at is None
    assert all(torch.equal(x, y) for x, y in zip(params(last.policy_blob), seen[-1][1]))


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_resume_from_checkpoint_matches_uninterrupted_run(algorithm: str) -> None:
    spec = preset("containment-8")
    full = train(spec, algorithm, tiny(algorithm), 600, seed=11)
    ckpt = MemoryCheckpoint()

    def crash_after_first_checkpoint(p) -> None:
        if ckpt.saves >= 1:
            raise Cancelled()

    with pytest.raises(Cancelled):
        train(
            spec,
            algorithm,
            tiny(algorithm),
            600,
            seed=11,
            progress=crash_after_first_checkpoint,
            checkpoint=ckpt,
        )
    resumed = train(spec, algorithm, tiny(algorithm), 600, seed=11, checkpoint=ckpt)
    assert 0 < resumed.resumed_from < 600
    assert resumed.updates == full.updates and resumed.env_steps == full.env_steps
    assert all(
        torch.equal(x, y) for x, y in zip(params(full.policy_blob), params(resumed.policy_blob))
    )
    assert [p["env_steps"] for p in resumed.curve] == [p["env_steps"] for p in full.curve]


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_evaluates_loads_and_keeps_the_team_size_rule(algorithm: str) -> None:
    out = train(preset("formation-5"), algorithm, tiny(algorithm), 200, seed=0)
    policy = load_policy(out.policy_blob)
    res, _ = evaluate(policy, preset("formation-5"), 3)
    assert res.episodes == 3 and res.mean_reward < 0
    assert out.curve and {"env_steps", "success_rate", "mean_reward"} <= set(out.curve[-1])
    if registry.get(algorithm).capabilities.team_size_free:
        for name in ("formation-10", "containment-10-6m"):
            assert evaluate(policy, preset(name), 2)[0].episodes == 2
    else:
        with pytest.raises(ValueError, match="n = 5"):
            evaluate(policy, preset("formation-10"), 2)


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_nan_guard_stops_the_run(algorithm: str, monkeypatch: pytest.MonkeyPatch) -> None:
    import sim.world

    real = sim.world.outcome

    def poisoned(*args: Any) -> Any:
        reward, success, dist = real(*args)
        return np.full_like(reward, np.nan), success, dist

    monkeypatch.setattr(sim.world, "outcome", poisoned)
    with pytest.raises(FloatingPointError, match="became nan"):
        train(preset("formation-5"), algorithm, tiny(algorithm), 300, seed=0)


@pytest.mark.slow
def test_short_crl_cbam_run_beats_random_over_seeds() -> None:
    """4,000 env steps on formation-5 beat the random policy's reward by a clear margin: the median
    of three seeds by 0.1 (a greedy DQN policy this early can still collapse on one seed). More
    updates per env step than the defaults (n_envs 4, lr 1e-3), so that a short run learns."""
    spec = preset("formation-5")
    floor = evaluate(RandomPolicy(spec.n_agents), spec, 30)[0].mean_reward
    hp = {"n_envs": 4, "lr": 1e-3, "learning_starts": 300}
    rewards = sorted(
        evaluate(load_policy(train(spec, "crl_cbam", hp, 4000, seed=seed).policy_blob), spec, 30)[
            0
        ].mean_reward
        for seed in range(3)
    )
    assert rewards[1] > floor + 0.1, (rewards, floor)


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_post_jobs_accepts_the_algorithm(client, algorithm: str) -> None:
    body = {
        "preset": "formation-5",
        "algorithm": algorithm,
        "hyperparameters": tiny(algorithm),
        "budget": {"env_steps": 300},
        "restarts": 1,
        "eval_episodes": 3,
    }
    resp = client.post("/v1/jobs", json=body)
    assert resp.status_code == 202, resp.text
    sel = resp.json()["selection"]
    assert sel["algorithm"] == algorithm and sel["source"] == "user"
    listed = {a["name"]: a for a in client.get("/v1/algorithms").json()["items"]}
    assert (
        listed[algorithm]["transfers_across_n"]
        == registry.get(algorithm).capabilities.team_size_free
    )


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_the_job_path_trains_evaluates_and_stores_each_algorithm(database, algorithm: str) -> None:
    """The worker's own code path (worker.runner) on PostgreSQL: train, evaluate, store, reload."""
    from app.artifacts.service import artifact_bytes
    from app.db import session_factory
    from app.jobs.schemas import JobIn
    from app.models import Artifact, Job, PolicyRecord, Run
    from worker.runner import run_training

    body = JobIn(
        preset="formation-5",
        algorithm=algorithm,
        hyperparameters=tiny(algorithm),
        budget={"env_steps": 300},
        restarts=1,
        eval_episodes=3,
        seed=7,
    )
    with session_factory()() as s, s.begin():
        job_id = jobs.create_job(s, body.submission()).id
    with session_factory()() as s:
        run_id = s.scalar(select(Run.id).where(Run.job_id == job_id))
    assert run_training(run_id) == "succeeded"
    with session_factory()() as s:
        job = s.get(Job, job_id)
        assert job.status == "succeeded" and job.algorithm == algorithm
        stored = s.scalar(select(PolicyRecord).where(PolicyRecord.job_id == job_id))
        assert stored.algorithm == algorithm
        blob = artifact_bytes(s.get(Artifact, stored.artifact_id))
    assert evaluate(load_policy(blob), preset("formation-5"), 2)[0].episodes == 2


@pytest.mark.parametrize(
    "algorithm", [a for a in ALGORITHMS if registry.get(a).capabilities.warm_start]
)
def test_a_run_can_start_from_another_teams_policy(algorithm: str) -> None:
    """`init` loads a policy's weights before training: the run on formation-10 starts where the
    formation-5 policy ended (DQN with no update in its budget keeps it to the bit; PPO updates once
    at the end, at the smallest rate, and stays within rounding of it, far from a fresh start); an
    architecture that does not fit, or another algorithm's file, is refused by name."""
    source = train(preset("formation-5"), algorithm, tiny(algorithm), 300, seed=2)
    frozen = tiny(algorithm) | {"keep_best": False}
    if "learning_starts" in registry.get(algorithm).params.model_fields:
        frozen["learning_starts"] = 10_000
    else:  # PPO updates after its one (cut) rollout: at the smallest rate
        frozen["lr"] = 1e-5
    out = train(
        preset("formation-10"), algorithm, frozen, 40, seed=3, warm_start=source.policy_blob
    )
    fresh = train(preset("formation-10"), algorithm, frozen, 40, seed=3)
    start, tuned, scratch = (
        params(source.policy_blob),
        params(out.policy_blob),
        params(fresh.policy_blob),
    )
    assert all(torch.allclose(x, y, atol=1e-3) for x, y in zip(start, tuned))
    assert not all(torch.allclose(x, y, atol=1e-3) for x, y in zip(start, scratch))
    if out.updates == 0:
        assert all(torch.equal(x, y) for x, y in zip(start, tuned))
    with pytest.raises(ValueError, match="does not fit"):
        train(
            preset("formation-10"),
            algorithm,
            tiny(algorithm) | {"hidden": 48},
            40,
            seed=3,
            warm_start=source.policy_blob,
        )
    other = next(
        a for a in ALGORITHMS if a != algorithm and registry.get(a).capabilities.warm_start
    )
    with pytest.raises(ValueError, match="cannot start"):
        train(preset("formation-10"), other, tiny(other), 40, seed=3, warm_start=source.policy_blob)


def test_team_sized_learners_refuse_a_starting_policy() -> None:
    source = train(preset("formation-5"), "crl_cbam", tiny("crl_cbam"), 200, seed=2)
    for algorithm in [a for a in ALGORITHMS if not registry.get(a).capabilities.warm_start]:
        with pytest.raises(ValueError, match="sized for one team"):
            train(
                preset("formation-5"),
                algorithm,
                tiny(algorithm),
                40,
                seed=3,
                warm_start=source.policy_blob,
            )


def _shapes(algorithm: str, hp: dict[str, Any]) -> dict[str, tuple[int, ...]]:
    module = importlib.import_module(f"learn.{algorithm}.trainer")
    net_class = module.QNetwork if algorithm == "crl_cbam" else module.ActorCritic
    net = net_class(registry.parse(algorithm, hp))
    return {k: tuple(v.shape) for k, v in net.state_dict().items()}


def _other_value(item: dict[str, Any]) -> Any:
    if item["type"] in ("bool", "categorical"):
        return next(c for c in item["choices"] if c != item["default"])
    bound = item["high"] if item["high"] is not None else item["default"] * 2
    value = bound if bound != item["default"] else item["low"]
    return int(value) if item["type"] == "int" else float(value)


@pytest.mark.parametrize(
    "algorithm", [a for a in ALGORITHMS if registry.get(a).capabilities.warm_start]
)
def test_architecture_names_exactly_what_shapes_the_network(algorithm: str) -> None:
    """Policy transfer checks compatibility from the registry, without torch: a hyperparameter
    outside `architecture` never changes the network's tensors, and each one inside it does."""
    entry = registry.get(algorithm)
    base = _shapes(algorithm, {})
    for item in entry.space():
        changes = _shapes(algorithm, {item["name"]: _other_value(item)}) != base
        assert changes == (item["name"] in entry.architecture), item["name"]
    assert set(entry.architecture) <= {i["name"] for i in entry.space()}


def test_a_warm_run_fine_tunes_with_its_own_rate_and_exploration() -> None:
    """A run that starts from a policy steps at warm_lr and explores from warm_eps_start: lr and
    eps_start do not touch it, and warm_lr does; a run from scratch is the other way round."""
    source = train(preset("formation-5"), "crl_cbam", tiny("crl_cbam"), 300, seed=2).policy_blob
    base = tiny("crl_cbam") | {"keep_best": False}

    def weights(hp: dict[str, Any], init: bytes | None) -> list[torch.Tensor]:
        return params(
            train(
                preset("formation-10"), "crl_cbam", base | hp, 240, 3, warm_start=init
            ).policy_blob
        )

    def same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
        return all(torch.equal(x, y) for x, y in zip(a, b))

    warm = weights({}, source)
    assert same(warm, weights({"lr": 3e-3, "eps_start": 0.5}, source))
    assert not same(warm, weights({"warm_lr": 3e-3}, source))
    assert not same(warm, weights({"warm_eps_start": 0.9}, source))
    cold = weights({}, None)
    assert same(cold, weights({"warm_lr": 3e-3, "warm_eps_start": 0.9}, None))
    assert not same(cold, weights({"lr": 3e-3}, None))
