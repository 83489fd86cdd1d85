"""Policy and checkpoint files run no code (learn.files): a pickle whose unpickling would write a
file is refused wherever a policy or a checkpoint is read, and the file is never written; every
algorithm's policy round-trips through safetensors, and through the converter from the pickled
format of before, with identical actions; checkpoints keep their size bound, at 200 agents too."""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import safetensors
import safetensors.torch
import torch
from sqlalchemy.orm import Session
from typer.testing import CliRunner

from app.artifacts import service as artifact_store
from app.artifacts.service import ArtifactKind
from learn import registry
from learn.common import CHECKPOINT_LIMIT, CHECKPOINT_OVERHEAD, Progress
from learn.files import (
    PICKLED_POLICY_FORMAT,
    POLICY_FORMAT,
    FileRefused,
    convert_pickled_policy,
    is_pickle,
    read_checkpoint,
    read_policy,
    write_checkpoint,
)
from learn.replay import REPLAY_LIMIT, Replay, replay_capacity, row_bytes
from learn.training import checkpoint_bound, load_policy, train
from sim import preset
from sim.world import World
from tests.conftest import MemoryCheckpoint
from tests.test_export import tiny, trained

ALGORITHMS = sorted(registry.ALGORITHMS)
# The largest scenario the service accepts (sim.spec.LIMITS): 200 agents, 20 landmarks, 20
# obstacles, on the largest map.
LARGEST = dict(n_agents=200, n_landmarks=20, n_obstacles=20, map_size=20.0)
POSTGRES_VALUE_LIMIT = 2**30  # the most bytes PostgreSQL keeps in one bytea value


class Payload:
    """Unpickled, it writes `marker`: what a crafted policy or checkpoint file would do."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, tuple[str]]:
        return exec, (f"open({str(self.marker)!r}, 'w').write('ran')",)


def crafted(marker: Path) -> bytes:
    """A torch.save file shaped like a policy of before, carrying the payload."""
    buf = io.BytesIO()
    torch.save(
        {"format": PICKLED_POLICY_FORMAT, "algorithm": "crl_cbam", "x": Payload(marker)}, buf
    )
    return buf.getvalue()


def pickled(blob: bytes) -> bytes:
    """A policy file as the service wrote it before safetensors (torch.save of its dict)."""
    buf = io.BytesIO()
    torch.save({**read_policy(blob), "format": PICKLED_POLICY_FORMAT}, buf)
    return buf.getvalue()


def test_the_payload_runs_when_unpickled(tmp_path: Path) -> None:
    """What the old loader did (weights_only=False) runs it: the tests below could fail."""
    marker = tmp_path / "ran"
    torch.load(io.BytesIO(crafted(marker)), weights_only=False)
    assert marker.read_text() == "ran"


def _export(blob: bytes) -> Any:
    from worker.export import export_policy

    return export_policy(blob)


READERS = {
    "load_policy": load_policy,
    "warm_start": lambda b: train(
        preset("formation-5"), "crl_cbam", tiny("crl_cbam"), 40, 0, warm_start=b
    ),
    "export": _export,
    "convert": lambda b: convert_pickled_policy(b, "policy artifact abc (run def)"),
}


@pytest.mark.parametrize("reader", sorted(READERS))
def test_a_pickle_that_runs_code_is_refused_where_a_policy_is_read(
    reader: str, tmp_path: Path
) -> None:
    marker = tmp_path / "ran"
    with pytest.raises(ValueError) as refused:
        READERS[reader](crafted(marker))
    assert not marker.exists()
    message = str(refused.value)
    if reader == "convert":  # the weights-only unpickler named the global it refused
        assert "policy artifact abc (run def) cannot be read safely" in message
        assert "Unsupported global: GLOBAL exec" in message
    else:  # read as a pickle by nothing: the reason names the converter
        assert "is a pickle" in message and "cogrl convert-policies" in message


def test_a_pickle_where_the_checkpoint_is_read_runs_no_code(tmp_path: Path) -> None:
    """It is not read; resume is exact, so training from the start gives the same weights."""
    marker = tmp_path / "ran"
    spec, hp = preset("containment-8"), tiny("crl_cbam")
    fresh = train(spec, "crl_cbam", hp, 300, seed=4)
    ckpt = MemoryCheckpoint(crafted(marker))
    again = train(spec, "crl_cbam", hp, 300, seed=4, checkpoint=ckpt)
    assert not marker.exists() and again.resumed_from == 0 and ckpt.saves > 0
    fresh_sd, again_sd = read_policy(fresh.policy_blob), read_policy(again.policy_blob)
    assert all(torch.equal(v, again_sd["state_dict"][k]) for k, v in fresh_sd["state_dict"].items())
    # Not a pickle, not ours: refused by name, nothing trains on it.
    for blob, why in [
        (b"\x10" + b"\0" * 7 + b"{}" * 8, "not a safetensors"),
        (trained("crl_cbam"), "not a cogrl checkpoint"),
    ]:
        with pytest.raises(FileRefused, match=why):
            train(spec, "crl_cbam", hp, 300, seed=4, checkpoint=MemoryCheckpoint(blob))


def test_a_header_length_that_starts_like_a_pickle_is_still_safetensors() -> None:
    """A header of 0x380 bytes begins 80 03, as a protocol-3 pickle does: it is read as what it is."""
    blobs = (write_checkpoint({"pad": "x" * pad}) for pad in range(2048))
    blob = next(b for b in blobs if b[0] == 0x80 and b[1] in (2, 3, 4, 5))
    assert not is_pickle(blob) and read_checkpoint(blob)["pad"].startswith("x")


def _actions(policy: Any, steps: int = 6) -> np.ndarray:
    world = World(preset("formation-5"), 3, seed=7)
    obs, out = world.reset(), []
    policy.reset(3)
    for _ in range(steps):
        act = np.asarray(policy.act(obs)).copy()
        out.append(act)
        obs = world.step(act).obs
    return np.stack(out)


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_each_algorithms_policy_round_trips_with_identical_actions(
    algorithm: str, tmp_path: Path
) -> None:
    """The trained network in memory, its safetensors file, and the same weights pickled as before
    then converted: the same actions step by step, the same tensors bit for bit; and the file reads
    with safetensors alone, metadata included (docs/guide.md, "A downloaded policy")."""
    seen: list[np.ndarray] = []
    budget = 200

    def at_end(p: Progress) -> None:
        if p.env_steps >= budget and p.policy is not None:
            seen.append(_actions(p.policy()))

    hp = tiny(algorithm) | {"keep_best": False}  # the file holds the last weights
    blob = train(preset("formation-5"), algorithm, hp, budget, seed=1, progress=at_end).policy_blob
    converted = convert_pickled_policy(pickled(blob), "policy artifact")
    assert seen and np.array_equal(_actions(load_policy(blob)), seen[-1])
    assert np.array_equal(_actions(load_policy(converted)), seen[-1])
    new, old = read_policy(blob), read_policy(converted)
    assert {k: v for k, v in new.items() if k != "state_dict"} == {
        k: v for k, v in old.items() if k != "state_dict"
    }
    assert all(torch.equal(v, old["state_dict"][k]) for k, v in new["state_dict"].items())

    path = tmp_path / "policy.safetensors"
    path.write_bytes(blob)
    weights = safetensors.torch.load_file(path)
    with safetensors.safe_open(path, "pt") as f:
        meta = f.metadata()
    assert meta["format"] == POLICY_FORMAT and meta["algorithm"] == algorithm
    assert json.loads(meta["hyperparameters"]) == registry.parse(algorithm, hp).model_dump()
    assert json.loads(meta["trained_on"])["n_agents"] == 5
    assert weights.keys() == new["state_dict"].keys()


def test_a_checkpoint_tree_keeps_every_type_it_holds() -> None:
    shared = torch.arange(6.0)
    tree: dict[str, Any] = {
        "ints": {0: {"step": torch.tensor(3.0)}, 1: {}},  # an optimiser's state by index
        "groups": [{"betas": (0.9, 0.999), "foreach": None, "amsgrad": False, "lr": 5e-4}],
        "odd": [float("nan"), float("inf"), -float("inf"), 2**70, "text", True],
        "arrays": {
            str(t): np.arange(4).astype(t)
            for t in ("float32", "float64", "int8", "int16", "int32", "int64", "bool")
        },
        "empty": np.zeros((0, 3), np.float32),
        "same": [shared, shared[:3]],  # aliases are stored as copies
        "rng": np.random.default_rng(5).bit_generator.state,
    }
    back = read_checkpoint(write_checkpoint(tree))
    assert back["ints"].keys() == {0, 1} and torch.equal(back["ints"][0]["step"], torch.tensor(3.0))
    assert back["groups"] == tree["groups"] and isinstance(back["groups"][0]["betas"], tuple)
    assert np.isnan(back["odd"][0]) and back["odd"][1:] == tree["odd"][1:]
    for k, a in tree["arrays"].items():
        assert back["arrays"][k].dtype == a.dtype and np.array_equal(back["arrays"][k], a)
    assert back["empty"].shape == (0, 3)
    assert torch.equal(back["same"][0], shared) and torch.equal(back["same"][1], shared[:3])
    assert back["rng"] == tree["rng"]
    with pytest.raises(TypeError, match="cannot hold a int64"):  # a trainer's slip, caught here
        write_checkpoint({"scalar": np.int64(1)})


def largest(algorithm: str) -> dict[str, Any]:
    """Every integer hyperparameter at its upper bound (buffer_size, n_envs, widths, extra_team)."""
    out: dict[str, Any] = {}
    for name, field in registry.get(algorithm).params.model_fields.items():
        if field.annotation is int:
            highs = [m.le for m in field.metadata if getattr(m, "le", None) is not None]
            out |= {name: highs[0]} if highs else {}
    return out


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_the_bound_at_200_agents_is_well_under_postgresqls_value_limit(algorithm: str) -> None:
    spec = preset("containment-8", **LARGEST)
    hp = largest(algorithm)
    assert hp["n_envs"] == 64 and hp.get("buffer_size", 200_000) == 200_000
    bound = checkpoint_bound(spec, algorithm, hp)
    assert bound <= CHECKPOINT_LIMIT <= POSTGRES_VALUE_LIMIT // 2, bound
    if "buffer_size" in hp:  # the cap is what holds it: 200,000 rows a team would not fit
        teams = 2 if hp.get("extra_team") else 1
        assert teams * 200_000 * row_bytes(spec) > CHECKPOINT_LIMIT


def test_replay_capacity_caps_only_large_teams() -> None:
    big = preset("containment-8", **LARGEST)
    assert row_bytes(big) == 23 * 200 + 16 * 20 + 16 * 20 + 9
    rows = replay_capacity([big, big], 200_000, 64, 2)  # crl_cbam beside an extra team of 200
    assert rows % 64 == 0 and 2 * rows * row_bytes(big) <= REPLAY_LIMIT < 2 * (
        rows + 64
    ) * row_bytes(big)
    for name in ("formation-15", "containment-14"):  # every preset keeps its full buffer
        assert replay_capacity([preset(name)], 200_000, 8, 2) == 200_000


def test_a_full_replay_buffer_checkpoints_at_its_row_bytes() -> None:
    spec = preset("formation-5")
    world = World(spec, 8, seed=0)
    replay = Replay(spec, 400, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    for _ in range(50):
        before, acts = world.state, rng.integers(0, 5, (8, 5))
        out = world.step(acts)
        replay.add(before, acts, out.reward, out.terminated, out.final_state)
    assert replay.size == 400 and replay.nbytes() == 400 * row_bytes(spec)
    blob = write_checkpoint({"replay": replay.state_dict()})
    assert 0 <= len(blob) - 400 * row_bytes(spec) < 8192  # the header and the tree


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_a_checkpoints_size_is_within_its_bound(algorithm: str) -> None:
    """A real checkpoint of a tiny run is no larger than its bound, and the bound is no looser than
    the rows its replay buffer has not filled yet and the overhead allowance."""
    spec, hp = preset("containment-8"), tiny(algorithm)
    ckpt = MemoryCheckpoint()
    train(spec, algorithm, hp, 600, seed=11, checkpoint=ckpt)
    assert ckpt.blob is not None
    saved = read_checkpoint(ckpt.blob)
    bound = checkpoint_bound(spec, algorithm, hp)
    replay = saved["objects"].get("replay")
    unfilled = 0
    if replay is not None:
        rows = replay_capacity([spec], hp["buffer_size"], hp["n_envs"], 2)
        unfilled = (rows - replay["size"]) * row_bytes(spec)
    assert len(ckpt.blob) <= bound <= len(ckpt.blob) + unfilled + CHECKPOINT_OVERHEAD


def test_convert_policies_rewrites_stored_pickles_once(database: str, tmp_path: Path) -> None:
    """`cogrl convert-policies` on a real database: a policy of before becomes safetensors that
    loads, its stale export failure goes; a crafted one is refused by name and left as it was,
    its payload never run; a second pass converts nothing. Downloaded files convert beside."""
    from app.db import engine_for
    from app.models import Artifact
    from app.policies import inference
    from worker.cli import cli

    marker = tmp_path / "ran"
    blob = trained("crl_cbam")
    engine = engine_for(database)
    with Session(engine) as s, s.begin():
        old, bad = (
            artifact_store.save_artifact(
                s,
                kind="policy",
                content=c,
                filename=f"policy-{r}.pt",
                media_type="application/octet-stream",
                job_id=None,
                run_id=r,
            )
            for c, r in ((pickled(blob), "oldrun"), (crafted(marker), "badrun"))
        )
        artifact_store.save_artifact(
            s,
            kind=ArtifactKind.EXPORT_ERROR,
            content=inference.export_error_content("is a pickle"),
            filename="e.json",
            media_type="application/json",
            job_id=None,
            run_id="oldrun",
        )
        ids = old.id, bad.id
    runner = CliRunner()
    try:
        res = runner.invoke(cli, ["convert-policies", "--database-url", database])
        assert res.exit_code == 1, res.output
        assert f"policy artifact {ids[1]} (run badrun) cannot be read safely" in res.output
        assert f"policy artifact {ids[0]}: converted" in res.output and not marker.exists()
        with Session(engine) as s:
            new = s.get(Artifact, ids[0])
            assert new is not None and new.filename == "policy-oldrun.safetensors"
            content = artifact_store.artifact_bytes(new)
            assert new.size == len(content) and read_policy(content)["algorithm"] == "crl_cbam"
            assert np.array_equal(_actions(load_policy(content)), _actions(load_policy(blob)))
            assert (
                artifact_store.newest_run_artifact(s, "oldrun", ArtifactKind.EXPORT_ERROR) is None
            )
            left = s.get(Artifact, ids[1])
            assert left is not None and artifact_store.artifact_bytes(left) == crafted(marker)
        res = runner.invoke(cli, ["convert-policies", "--database-url", database])
        assert "0 converted" in res.output and not marker.exists(), res.output
    finally:
        with Session(engine) as s, s.begin():
            artifact_store.delete_artifacts(s, [s.get(Artifact, art_id) for art_id in ids])
    (tmp_path / "policy.pt").write_bytes(pickled(blob))
    res = runner.invoke(cli, ["convert-policies", str(tmp_path / "policy.pt")])
    assert res.exit_code == 0 and read_policy((tmp_path / "policy.safetensors").read_bytes())
