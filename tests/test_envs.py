"""The scenarios as environments for other libraries: PettingZoo's AEC and parallel forms through
PettingZoo's own tests, the registered names, and the TorchRL environment over the batched world
through TorchRL's spec check, step for step against the raw world (docs/guide.md, "Using the
scenarios from other libraries"). The TorchRL tests are skipped where torchrl is not installed."""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path
from types import ModuleType

import numpy as np
import pettingzoo
import pytest
from pettingzoo import AECEnv
from pettingzoo.env_registry.exceptions import PettingZooRegistryError
from pettingzoo.test import api_test, parallel_api_test

from sim import observation
from sim.assignment import match, slots
from sim.observation import Obs, global_state, observe
from sim.pettingzoo_env import CogrlParallelEnv, env, make, parallel_env
from sim.spec import ENV_IDS, ENV_VERSION, PRESETS, SpecError, env_id, preset, preset_of
from sim.world import World

ROOT = Path(__file__).resolve().parent.parent
SMALL = dict(max_steps=25)  # a short cap keeps PettingZoo's tests quick
INFO_KEYS = {"episode_seed", "collided", "distance"}


@pytest.fixture
def trl() -> ModuleType:
    pytest.importorskip("torchrl")
    from sim import torchrl_env

    return torchrl_env


# PettingZoo


@pytest.mark.parametrize("name", ["formation-5", "containment-8"])
def test_the_aec_env_passes_pettingzoos_api_test(name: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "Observation is not a NumPy array": ours is a Dict
        api_test(env(name, **SMALL), num_cycles=60)


@pytest.mark.parametrize("name", ["cogrl/formation-5-v0", "cogrl/containment-8-v0"])
def test_the_registered_parallel_env_passes_pettingzoos_parallel_api_test(name: str) -> None:
    parallel_api_test(make(name, **SMALL), num_cycles=100)


def test_the_aec_env_refuses_an_action_outside_the_space() -> None:
    aec = env("formation-5", **SMALL)
    aec.reset(seed=0)
    with pytest.raises(AssertionError, match="not in action space"):
        aec.step(5)


def test_infos_have_the_same_keys_at_reset_and_at_every_step() -> None:
    penv = parallel_env("containment-8", **SMALL)
    obs, infos = penv.reset(seed=4)
    assert all(set(infos[a]) == INFO_KEYS for a in penv.possible_agents)
    seed = infos["agent_0"]["episode_seed"]
    world = penv._world
    starting, _ = match(world.state.pos, slots(penv.spec, world.state.pos, world.state.landmarks))
    for i, agent in enumerate(penv.possible_agents):  # neutral: nothing moved, nothing collided
        assert infos[agent]["collided"] is False
        assert infos[agent]["distance"] == starting[0, i]
    steps = 0
    while penv.agents:
        _, _, _, _, infos = penv.step({a: 1 for a in penv.agents})
        steps += 1
        assert all(set(infos[a]) == INFO_KEYS for a in penv.possible_agents)
        assert all(infos[a]["episode_seed"] == seed for a in penv.possible_agents)
    assert steps == 25

    aec = env("formation-5", **SMALL)  # the AEC form hands on the same infos
    aec.reset(seed=1)
    assert all(set(aec.infos[a]) == INFO_KEYS for a in aec.agents)
    aec.step(0)
    assert all(set(aec.infos[a]) == INFO_KEYS for a in aec.agents)


# Registered names


def test_every_registered_name_makes_its_preset() -> None:
    assert sorted(ENV_IDS.values()) == sorted(PRESETS) and len(ENV_IDS) == len(PRESETS) == 12
    for name, preset_name in ENV_IDS.items():
        assert name == env_id(preset_name) == f"cogrl/{preset_name}-v0"
        made = make(name)
        assert isinstance(made, CogrlParallelEnv) and made.spec == preset(preset_name)
        assert pettingzoo.make("parallel", name).spec == preset(preset_name)
        aec = pettingzoo.make("aec", name)
        assert isinstance(aec, AECEnv) and aec.unwrapped.spec == preset(preset_name)
    assert make("cogrl/containment-8-6m-v0", api="aec", detection_radius=1.0).unwrapped.spec == (
        preset("containment-8-6m", detection_radius=1.0)
    )
    # Without a version, the current one, as PettingZoo's and Gymnasium's registries resolve it.
    assert make("cogrl/formation-15").spec == preset("formation-15")
    assert preset_of("cogrl/formation-15") == "formation-15"


@pytest.mark.parametrize(
    ("name", "says"),
    [
        (
            "cogrl/formation-5-v1",
            "version 1 is not this cogrl's; it registers cogrl/formation-5-v0",
        ),
        ("formation-5", "a registered name has its namespace: cogrl/formation-5-v0"),
        ("cogrl/formation-7-v0", "unknown name"),
        ("mpe/formation-5-v0", "unknown name"),
    ],
)
def test_another_name_is_refused_by_what_is_wrong_with_it(name: str, says: str) -> None:
    with pytest.raises(SpecError, match=says) as err:
        preset_of(name)
    assert err.value.field == "env_id"
    with pytest.raises(PettingZooRegistryError):
        make(name)


def test_the_names_version_moves_with_the_observation() -> None:
    # A new observation layout changes what an agent sees under every name: bump ENV_VERSION
    # (sim/spec.py) with sim.observation.VERSION, then this pair.
    assert (ENV_VERSION, observation.VERSION) == (0, 2)


def test_sim_imports_without_torch_and_says_what_the_torchrl_env_needs() -> None:
    code = (
        "import sys\n"
        "for m in ('torch', 'tensordict', 'torchrl'): sys.modules[m] = None\n"
        "import sim, sim.pettingzoo_env, sim.evaluation\n"
        "try:\n"
        "    import sim.torchrl_env\n"
        "except ImportError as exc:\n"
        "    print(exc)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert "sim.torchrl_env needs torch, tensordict and torchrl (torch is missing)" in out.stdout


# TorchRL


@pytest.mark.parametrize("name", ["formation-5", "containment-8"])
def test_the_torchrl_env_passes_check_env_specs(trl: ModuleType, name: str) -> None:
    from torchrl.envs.utils import check_env_specs

    tenv = trl.make(f"cogrl/{name}-v0", num_envs=4, seed=0, max_steps=5)
    assert tenv.batch_size == (4,)
    check_env_specs(tenv)
    n = tenv.n_agents
    assert tenv.full_action_spec["agents", "action"].shape == (4, n)
    assert tenv.full_observation_spec["agents", "observation", "grid"].shape == (4, n, 7, 9, 9)
    rollout = tenv.rollout(12, break_when_any_done=False)  # crosses two episode ends
    assert rollout["next", "truncated"].sum() == 2 * 4


def _obs_equal(td, obs: Obs, rows: slice | np.ndarray = slice(None)) -> bool:
    return all(
        np.array_equal(td[key].numpy()[rows], getattr(obs, key)[rows])
        for key in ("grid", "vec", "adj")
    )


def test_a_torchrl_rollout_is_the_raw_world_step_for_step(trl: ModuleType) -> None:
    import torch

    spec = preset("containment-8", max_steps=10)
    tenv = trl.CogrlEnv(spec, 4, seed=11)
    torch.manual_seed(0)
    rollout = tenv.rollout(25, break_when_any_done=False)  # random actions, two resets per row
    world = World(spec, 4, seed=11)  # auto-reset: a row that ends shows its next episode at once
    obs = world.reset()
    ends = 0
    for t in range(25):
        step = rollout[:, t]
        assert _obs_equal(step["agents", "observation"], obs)
        out = world.step(step["agents", "action"].numpy())
        nxt = step["next"]
        assert np.array_equal(nxt["agents", "reward"].numpy()[..., 0], out.reward)
        assert np.array_equal(nxt["terminated"].numpy()[:, 0], out.terminated)
        assert np.array_equal(nxt["truncated"].numpy()[:, 0], out.truncated)
        assert np.array_equal(nxt["agents", "info", "collided"].numpy(), out.collided)
        assert np.array_equal(
            nxt["agents", "info", "distance"].numpy(), out.distance.astype(np.float32)
        )
        # "next" is where the step ended, before any reset: the raw world's final state.
        assert _obs_equal(nxt["agents", "observation"], observe(spec, out.final_state))
        assert np.array_equal(nxt["state"].numpy(), global_state(spec, out.final_state))
        ends += int(out.done.sum())
        obs = out.obs
    assert ends == 2 * 4


def test_a_partial_reset_restarts_only_the_masked_environments(trl: ModuleType) -> None:
    import torch
    from torchrl.envs.utils import step_mdp

    spec = preset("formation-5")
    tenv = trl.CogrlEnv(spec, 4, seed=3)
    world = World(spec, 4, seed=3, auto_reset=False)
    world.reset()
    td = tenv.reset()
    for a in range(1, 4):
        td.set(("agents", "action"), torch.full((4, 5), a))
        td = step_mdp(tenv.step(td))
        world.step(np.full((4, 5), a))
    before = td.clone()
    mask = torch.tensor([[False], [True], [False], [True]])
    td.set("_reset", mask)
    after = tenv.reset(td)
    fresh = world.reset_rows([1, 3])
    assert _obs_equal(after["agents", "observation"], fresh)
    kept = after["agents", "observation"][[0, 2]]
    assert (kept == before["agents", "observation"][[0, 2]]).all()
    assert not after["done"].any()
    assert not after["agents", "info", "collided"][[1, 3]].any()
    assert torch.equal(
        after["agents", "info", "distance"][[1, 3]],
        torch.from_numpy(world.distance[[1, 3]].astype(np.float32)),
    )


def test_torchrls_pettingzoo_wrapper_over_the_parallel_env_passes_check_env_specs(
    trl: ModuleType,
) -> None:
    """It builds its info spec from reset's infos and filled it from step's, so the differing keys
    failed in its `_step` ('NoneType' object does not support item assignment)."""
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        wrapped = PettingZooWrapper(parallel_env("formation-5"))
        check_env_specs(wrapped)
    info = wrapped.full_observation_spec["agent", "info"]
    assert set(info.keys()) == INFO_KEYS


def test_every_registered_name_makes_its_torchrl_env(trl: ModuleType) -> None:
    assert trl.CogrlEnv.available_envs == list(ENV_IDS)
    for name, preset_name in ENV_IDS.items():
        tenv = trl.make(name, num_envs=2, seed=0)
        assert tenv.spec == preset(preset_name) and tenv.batch_size == (2,)
    assert trl.CogrlEnv("formation-10", 2, map_size=6.0).spec == preset("formation-10-6m")
