"""Every registered algorithm exports (ONNX and TorchScript) and the files compute what torch does:
tiny real training runs, observations recorded from the simulator while the policy acts, outputs
compared to 1e-5, on other batch and team sizes where the policy allows them."""

from __future__ import annotations

import io
import json
import warnings
from functools import cache
from typing import Any

import numpy as np
import onnxruntime as ort
import pytest
import torch

from app.scenarios import service as specs
from learn import registry
from learn.common import obs_tensors
from learn.files import read_policy, write_policy
from learn.training import load_policy, train
from sim import preset
from sim.observation import CHANNELS, VECTOR, Obs
from sim.spec import ScenarioSpec
from sim.world import World
from tests.conftest import TINY_HP
from worker.export import ACTIONS, close, export_policy

ALGORITHMS = sorted(registry.ALGORITHMS)
EXTRA: dict[str, dict[str, Any]] = {"r_maddpg": {"seq_len": 4}, "transfer": {"rollout_steps": 25}}
TOL = 1e-5


def tiny(algorithm: str) -> dict[str, Any]:
    fields = registry.get(algorithm).params.model_fields
    return {k: v for k, v in TINY_HP.items() if k in fields} | EXTRA.get(algorithm, {})


@cache
def trained(algorithm: str) -> bytes:
    return train(preset("formation-5"), algorithm, tiny(algorithm), 200, seed=1).policy_blob


def recorded(
    policy: Any, spec: ScenarioSpec, steps: int, batch: int = 3, seed: int = 7
) -> list[Obs]:
    """Observations of `steps` consecutive steps while the policy acts (copies: the world reuses arrays)."""
    world = World(spec, batch, seed=seed)
    obs = world.reset()
    policy.reset(batch)
    out = []
    for _ in range(steps):
        out.append(Obs(obs.grid.copy(), obs.vec.copy(), obs.adj.copy()))
        obs = world.step(policy.act(obs)).obs
    return out


def torch_outputs(algorithm: str, policy: Any, obs: Obs) -> list[np.ndarray]:
    """What the policy's own networks compute for one step (the recurrent state advances)."""
    with torch.no_grad():
        if algorithm == "crl_cbam":
            return [policy.q_values(obs).numpy()]
        if algorithm == "transfer":
            return [t.numpy() for t in policy.net(*obs_tensors(obs))]
        logits = policy.logits(obs).numpy()
        return [logits] if algorithm == "maddpg" else [logits, policy.h.numpy()]


@cache
def exported(algorithm: str) -> Any:
    return export_policy(trained(algorithm))


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_exported_outputs_match_torch(algorithm: str) -> None:
    blob = trained(algorithm)
    files = exported(algorithm)
    session = ort.InferenceSession(files.onnx, providers=["CPUExecutionProvider"])
    script = load_script(files.torchscript)
    inputs = [i.name for i in session.get_inputs()]
    recurrent = algorithm == "r_maddpg"
    assert inputs == (["grid", "vec", "adj", "h"] if recurrent else ["grid", "vec", "adj"])

    transfers = registry.get(algorithm).capabilities.team_size_free
    for spec in [preset("formation-5")] + ([preset("containment-8")] if transfers else []):
        policy = load_policy(blob)
        steps = recorded(load_policy(blob), spec, steps=6)
        policy.reset(steps[0].vec.shape[0])
        h = (
            np.zeros((steps[0].vec.shape[0], spec.n_agents, policy.actors.memory.dim), np.float32)
            if recurrent
            else None
        )
        for obs in steps:
            feed = {"grid": obs.grid, "vec": obs.vec, "adj": obs.adj} | (
                {"h": h} if recurrent else {}
            )
            got = session.run(None, feed)
            with torch.no_grad():
                scripted = [
                    t.numpy()
                    for t in _as_list(script(*(torch.from_numpy(feed[k]) for k in inputs)))
                ]
            want = torch_outputs(algorithm, policy, obs)
            assert len(got) == len(want) == len(scripted)
            for g, s, w in zip(got, scripted, want):
                assert g.shape == w.shape
                np.testing.assert_allclose(g, w, rtol=0, atol=TOL)
                np.testing.assert_allclose(s, w, rtol=0, atol=TOL)
            if recurrent:
                h = got[1]  # the state carried to the next step, as the policy carries its own


def load_script(content: bytes, extra: dict[str, Any] | None = None) -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch.jit.load's deprecation notice
        return torch.jit.load(io.BytesIO(content), _extra_files=extra or {})


def _as_list(out: Any) -> list[torch.Tensor]:
    return list(out) if isinstance(out, (tuple, list)) else [out]


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_metadata_describes_the_policy(algorithm: str) -> None:
    files = exported(algorithm)
    meta = (
        ort.InferenceSession(files.onnx, providers=["CPUExecutionProvider"])
        .get_modelmeta()
        .custom_metadata_map
    )
    assert meta["cogrl_format"] == "cogrl-onnx/1" and meta["algorithm"] == algorithm
    assert json.loads(meta["hyperparameters"]) == json.loads(
        json.dumps(registry.parse(algorithm, tiny(algorithm)).model_dump(), sort_keys=True)
    )
    assert meta["spec_hash"] == specs.spec_hash(preset("formation-5"))
    obs = json.loads(meta["observation"])
    assert obs["grid"]["channels"] == list(CHANNELS) and obs["vec"]["fields"] == list(VECTOR)
    assert json.loads(meta["actions"]) == list(ACTIONS)
    assert meta["agents"] == ("any" if registry.get(algorithm).capabilities.team_size_free else "5")
    assert (meta["recurrent_state_dim"] != "") == (algorithm == "r_maddpg")
    script_meta: dict[str, Any] = {"cogrl.json": ""}
    load_script(files.torchscript, script_meta)
    assert json.loads(script_meta["cogrl.json"]) == meta


def test_fixed_team_size_is_in_the_file() -> None:
    files = exported("maddpg")
    session = ort.InferenceSession(files.onnx, providers=["CPUExecutionProvider"])
    assert session.get_inputs()[0].shape == ["batch", 5, 7, 9, 9]
    obs = recorded(load_policy(trained("crl_cbam")), preset("containment-8"), steps=1)[0]
    with pytest.raises(Exception, match="(?i)dimension"):  # onnxruntime's InvalidArgument
        session.run(None, {"grid": obs.grid, "vec": obs.vec, "adj": obs.adj})


def test_policy_with_trained_magnitudes_exports() -> None:
    """A trained policy's Q-values reach tens (-43 in a quickstart job's policy), where float32's
    spacing is 4e-6: the export check is relative as well as absolute, or every such export fails.
    The tiny run's head is scaled to those magnitudes; the files must still match torch."""
    saved = read_policy(trained("crl_cbam"))
    state = saved["state_dict"]
    state["head.weight"], state["head.bias"] = state["head.weight"] * 3000, state["head.bias"] - 40
    blob = write_policy(saved)
    files = export_policy(blob)  # raised "does not reproduce the policy" with an absolute 1e-5
    session = ort.InferenceSession(files.onnx, providers=["CPUExecutionProvider"])
    policy = load_policy(blob)
    obs = recorded(policy, preset("containment-8"), steps=3)[-1]
    want = torch_outputs("crl_cbam", policy, obs)[0]
    assert np.abs(want).max() > 20
    got = session.run(None, {"grid": obs.grid, "vec": obs.vec, "adj": obs.adj})[0]
    assert close(got, want), np.abs(got - want).max()
    assert (got.argmax(-1) == want.argmax(-1)).all()
