"""What every trainer shares: progress, checkpoints, seeding, tensors and the policy file format."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar, cast

import numpy as np
import torch

from learn.files import (
    POLICY_FORMAT,
    FileRefused,
    is_pickle,
    read_checkpoint,
    write_checkpoint,
    write_policy,
)
from sim.evaluation import confirmation_seeds, evaluate, validation_seeds
from sim.observation import VERSION as OBSERVATION_VERSION
from sim.observation import Obs, version_mismatch
from sim.spec import ScenarioSpec
from sim.state import N_ACTIONS

log = logging.getLogger("cogrl.learn")
# The most bytes a checkpoint may take: PostgreSQL stores none over 1 GB, and the worker holds
# the file and the driver its copy. Trainers' `checkpoint_bound` stays under it at every size.
CHECKPOINT_LIMIT = 512 * 2**20
CURVE_EPISODES = 10  # validation episodes per learning-curve point
# Env steps between learning-curve points; None: a tenth of the budget. Benchmarks that read
# "env steps until a target" set a finer cadence (bench/warm_start.py).
CURVE_EVERY: int | None = None

ModuleT = TypeVar("ModuleT", bound=torch.nn.Module)

# Why a restart stopped training (docs/cognition.md, "The stop rule").
TARGET_MET, PLATEAU, BUDGET_SPENT, RECALLED = "target_met", "plateau", "budget_spent", "recalled"


@dataclass(frozen=True)
class StopRule:
    """When a run may stop before its cap (docs/cognition.md, "The stop rule").

    `success_rate` (percent, as every metric): a curve point at or above it is confirmed on
    `confirm_episodes` fresh validation episodes (`sim.evaluation.confirmation_seeds`, never the
    curve's nor test seeds); confirmed, the run stops with "target_met". A plateau stops it too:
    no gain in the best curve success over `patience` points, and the mean gain per env step so
    far, over what is left of the cap, falls short of the gap to the target. `cap`: the most env
    steps the run may take; None: the schedules' budget. Past the budget the schedules (epsilon,
    learning-rate decay) stay at their final values and curve points keep their cadence.
    """

    success_rate: float | None = None
    confirm_episodes: int = 30
    patience: int = 4
    cap: int | None = None
    # Asked at every curve point with the curve so far: a reason to stop now (a pruner's
    # "pruned", from the service's side), or None to go on. It must be deterministic in the
    # curve for a resumed run to replay the uninterrupted one.
    judge: Callable[[list[dict[str, float]]], str | None] | None = None


def plateaued(
    points: list[dict[str, float]],
    target: float,
    patience: int,
    left: int,
    schedules_done: bool = False,
) -> bool:
    """The plateau half of the stop rule over the curve so far (success in percent): the best
    success has not grown over the last `patience` points; the curve has risen since its first
    point, or the schedules are spent (a flat start is how runs learn while epsilon is high:
    formation-15's validation success stays at 0 for half its budget, then reaches 96 %); and even
    the run's mean rate of gain (best minus first, per env step since the first point) over the
    `left` env steps could not close the gap to `target`."""
    if len(points) <= patience:
        return False
    rates = [p["success_rate"] for p in points]
    best = max(rates)
    if rates.index(best) > len(rates) - 1 - patience:  # a new best among the last `patience`
        return False
    if best <= rates[0] and not schedules_done:
        return False
    span = points[-1]["env_steps"] - points[0]["env_steps"]
    rate = (best - rates[0]) / span if span > 0 else 0.0
    return best + rate * max(left, 0) < target


class Cancelled(Exception):
    """Raised by a progress callback to stop training cleanly."""


@dataclass
class Progress:
    env_steps: int
    budget: int  # the most env steps the run may take (its cap)
    updates: int
    metrics: dict[str, float] = field(default_factory=dict)
    evaluation: dict[str, float] | None = None  # the latest learning-curve point, when new
    # The greedy policy of the weights right now (it shares them: use it before returning).
    policy: Callable[[], Any] | None = None
    wall_s: float = 0.0  # training time so far, resumes included
    stop: dict[str, Any] | None = None  # set once the stop rule has stopped the run


ProgressFn = Callable[[Progress], None]


class Checkpoint(Protocol):
    """Where a trainer keeps its resumable state (the worker backs it with the run's row)."""

    def load(self) -> bytes | None: ...

    def save(self, blob: bytes) -> None: ...


@dataclass
class TrainOutcome:
    policy_blob: bytes
    env_steps: int
    updates: int
    wall_s: float
    curve: list[dict[str, float]]
    resumed_from: int = 0  # env steps restored from a checkpoint
    kept_at: int | None = (
        None  # env steps of the curve point whose weights the policy has (keep_best)
    )
    # Why training stopped (TARGET_MET, PLATEAU, BUDGET_SPENT, RECALLED), at how many env steps,
    # and the confirmations the stop rule ran (docs/cognition.md, "The stop rule").
    stop: dict[str, Any] = field(default_factory=dict)


def curve_score(point: dict[str, float]) -> tuple[float, float, float]:
    """How curve points compare: success first, then fewer steps, then reward (as restarts do)."""
    return (point["success_rate"], -point["mean_steps"], point["mean_reward"])


def seed_everything(seed: int) -> np.random.Generator:
    """One explicit seeding block: torch for weights and sampling, a NumPy generator for the rest."""
    torch.manual_seed(seed)
    return np.random.default_rng([seed, 0x7EA1])


# --- the device training runs on ------------------------------------------------------------

DEVICES = "cpu, cuda or cuda:N"


class InvalidDevice(ValueError):
    """A device that training cannot run on here; the message names it and says why. Not an
    InvalidRun: the worker's setting is wrong, not the run, and another worker may train it."""


def resolve_device(device: str | torch.device) -> torch.device:
    """The torch device a run trains on: the CPU, or a CUDA device that this process sees.
    Anything else (meta, mps, a typo, a GPU index past the last) is refused here, before a
    network is built, never mid-run. "cuda" is "cuda:0", so tensors' devices compare equal to it.

    Counting the GPUs goes through NVML where it can (torch.cuda.device_count), which leaves CUDA
    uninitialised, so a worker may check before its pool forks."""
    try:
        found = torch.device(device)
    except (RuntimeError, TypeError, ValueError) as exc:
        raise InvalidDevice(f"device {device!r} is not a torch device: use {DEVICES}") from exc
    if found.type == "cpu":
        return torch.device("cpu")
    if found.type != "cuda":
        raise InvalidDevice(f"device {str(found)!r} cannot train: use {DEVICES}")
    count = torch.cuda.device_count()
    if count == 0:
        why = "" if torch.backends.cuda.is_built() else f" (torch {torch.__version__} has no CUDA)"
        raise InvalidDevice(f"device {str(found)!r}: this process sees no CUDA device{why}")
    index = found.index or 0
    if index >= count:
        raise InvalidDevice(
            f"device {str(found)!r}: this process sees {count} CUDA device(s), cuda:0 to "
            f"cuda:{count - 1}"
        )
    return torch.device("cuda", index)


def obs_tensors(
    obs: Obs, device: torch.device | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """An observation's arrays as tensors on `device`: one copy each to a GPU; on the CPU (and
    with None) they share the arrays' memory, as they always did."""
    grid, vec, adj = on_device(device, obs.grid, obs.vec, obs.adj)
    return grid, vec, adj


def on_device(device: torch.device | None, *arrays: np.ndarray) -> tuple[torch.Tensor, ...]:
    """NumPy arrays (a replayed batch, rewards) as tensors on `device`, one copy each; on the
    CPU they share the arrays' memory."""
    tensors = tuple(torch.from_numpy(a) for a in arrays)
    if device is None or device.type == "cpu":
        return tensors
    return tuple(t.to(device, non_blocking=True) for t in tensors)


def module_device(module: torch.nn.Module) -> torch.device:
    """Where a module's weights are (the CPU for one without any)."""
    for p in module.parameters():
        return p.device
    return torch.device("cpu")


def linear_schedule(start: float, end: float, fraction: float, progress: float) -> float:
    return end + (start - end) * max(0.0, 1.0 - progress / max(fraction, 1e-9))


def checkpoint_interval(budget: int, n_envs: int, pieces: int = 10) -> int:
    """Env steps between checkpoints: a deterministic cadence, so a resumed run replays exactly."""
    return max(n_envs, (budget // pieces) // n_envs * n_envs)


class Curve:
    """Learning-curve points on validation seeds at a fixed cadence of env steps."""

    def __init__(self, spec: ScenarioSpec, budget: int, n_envs: int, points: int = 10) -> None:
        self.spec = spec
        self.every = max(n_envs, CURVE_EVERY or budget // points)
        self.next_at = self.every
        self.points: list[dict[str, float]] = []

    def due(self, env_steps: int) -> bool:
        return env_steps >= self.next_at

    def add(self, policy: Any, env_steps: int, updates: int, wall_s: float) -> dict[str, float]:
        result, _ = evaluate(policy, self.spec, CURVE_EPISODES, validation_seeds(CURVE_EPISODES))
        point = {
            "env_steps": env_steps,
            "updates": updates,
            "wall_s": round(wall_s, 2),
            **result.summary(),
        }
        self.points.append(point)
        while self.next_at <= env_steps:
            self.next_at += self.every
        return point

    def state_dict(self) -> dict[str, Any]:
        return {"next_at": self.next_at, "points": self.points}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        self.next_at, self.points = d["next_at"], list(d["points"])


class Clock:
    """Wall time that survives a resume (the checkpoint carries what was spent before)."""

    def __init__(self, spent: float = 0.0) -> None:
        self.start = time.perf_counter() - spent

    def __call__(self) -> float:
        return time.perf_counter() - self.start


def check_finite(loss: torch.Tensor, what: str) -> None:
    """NaN guard on the data path: a diverged update stops the run with a clear reason."""
    if not torch.isfinite(loss):
        raise FloatingPointError(f"{what} became {loss.item()}; lower lr or grad_clip")


def policy_blob(
    algorithm: str, hyperparameters: dict[str, Any], spec: ScenarioSpec, state_dict: dict[str, Any]
) -> bytes:
    return write_policy(
        {
            "format": POLICY_FORMAT,
            "observation": OBSERVATION_VERSION,
            "algorithm": algorithm,
            "hyperparameters": hyperparameters,
            "trained_on": spec.to_dict(),
            "state_dict": state_dict,
        }
    )


def observation_mismatch(saved: dict[str, Any]) -> str | None:
    """Why a saved policy cannot act on today's observation; None when it can. Policies from
    before the version was recorded saw version 1 (14 vector fields)."""
    return version_mismatch(saved.get("observation", 1))


class RngState:
    """A NumPy generator as a checkpointable object."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def state_dict(self) -> dict[str, Any]:
        # numpy's stubs say Mapping; the property returns a fresh dict.
        return cast(dict[str, Any], self.rng.bit_generator.state)

    def load_state_dict(self, d: dict[str, Any]) -> None:
        self.rng.bit_generator.state = d


class WorldState:
    """A World as a checkpointable object (its snapshot is its state)."""

    def __init__(self, world: Any) -> None:
        self.world = world

    def state_dict(self) -> dict[str, Any]:
        return self.world.snapshot()

    def load_state_dict(self, d: dict[str, Any]) -> None:
        self.world.restore(d)


# Checkpoint bytes besides the arrays: the JSON tree (curve, checks, RNG states, optimiser
# settings) and safetensors' header entry per tensor, measured at tens of kB; 1 MiB is room.
CHECKPOINT_OVERHEAD = 2**20


def tensor_bytes(module: torch.nn.Module) -> int:
    """Bytes of a module's state_dict (one copy of its weights)."""
    return sum(t.numel() * t.element_size() for t in module.state_dict().values())


def adam_bytes(module: torch.nn.Module) -> int:
    """Bytes of Adam's state over a module's parameters: two moments each and a float32 step."""
    return sum(2 * p.numel() * p.element_size() + 4 for p in module.parameters())


def world_bytes(spec: ScenarioSpec, n_envs: int) -> int:
    """Bytes of a World's snapshot (sim.world.World.snapshot): float64 positions, int32 steps,
    int8 last actions, per environment."""
    n, m, o = spec.n_agents, spec.n_landmarks, spec.n_obstacles or 0
    return n_envs * (16 * (n + m + o) + 4 + n)


class TensorState:
    """A tensor that a trainer mutates in place between steps (a recurrent policy's hidden state);
    restored on the device it was made on (a checkpoint holds CPU tensors)."""

    def __init__(self, value: torch.Tensor) -> None:
        self.value = value

    def state_dict(self) -> dict[str, Any]:
        return {"value": self.value.clone()}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        self.value = d["value"].clone().to(self.value.device)


class TrainingLoop:
    """What every trainer's loop shares around its own collection and updates: the counters, the
    wall clock, the learning curve (and, with keep_best, the best point's weights), progress
    reports, and checkpoints of every stateful object at a fixed cadence of env steps, so that a
    resumed run replays the uninterrupted one exactly. A trainer loops `while not loop.done`,
    calls `loop.tick(...)` once per vector step and returns `loop.outcome(...)`.

    `objects` maps names to things with `state_dict`/`load_state_dict` (modules, optimisers, the
    replay buffer, RngState/WorldState/TensorState wrappers); torch's global generator is saved too,
    and on a CUDA `device` that device's generator (sampling there draws from it). Checkpoints,
    the best point's weights and the policy hold CPU tensors, so they load on any machine.
    """

    def __init__(
        self,
        name: str,
        spec: ScenarioSpec,
        budget: int,
        n_envs: int,
        objects: dict[str, Any],
        progress: ProgressFn | None,
        checkpoint: Checkpoint | None,
        *,
        weights: Callable[[], dict[str, Any]] | None = None,
        keep_best: bool = False,
        stop: StopRule | None = None,
        device: torch.device | None = None,
    ) -> None:
        self.name, self.budget, self.objects = name, budget, objects
        self.device = device or torch.device("cpu")
        self.rule = stop or StopRule()
        self.cap = self.rule.cap or budget
        # Set when the stop rule ends the run; `checks` are its confirmations (and the recall).
        self.stopped: dict[str, Any] | None = None
        self.checks: list[dict[str, Any]] = []
        self.progress, self.checkpoint = progress, checkpoint
        # keep_best: the policy's weights are those of the best learning-curve point (validation
        # seeds), not the last: DQN's greedy policy swings between points (docs/decisions.md).
        self.weights, self.keep_best = weights, keep_best and weights is not None
        self.best: dict[str, Any] | None = None
        self.spec = spec
        self.curve = Curve(spec, budget, n_envs)
        self.env_steps = self.updates = self.resumed_from = 0
        self.clock = Clock()
        blob = checkpoint.load() if checkpoint is not None else None
        if blob and is_pickle(blob):
            # A checkpoint of before (torch.save) is not unpickled. Resume is exact, so training
            # again from the start gives the run the same result; it costs only the time.
            log.warning("checkpoint is a pickle (cogrl-checkpoint/1); not read: training from 0")
            blob = None
        if blob:
            saved = read_checkpoint(blob)
            if saved.get("algorithm") != name:
                raise FileRefused(f"the checkpoint is not a {name} checkpoint")
            for key, obj in objects.items():
                obj.load_state_dict(saved["objects"][key])
            torch.set_rng_state(saved["torch_rng"])
            if self.device.type == "cuda" and "cuda_rng" in saved:
                torch.cuda.set_rng_state(saved["cuda_rng"], self.device)
            self.curve.load_state_dict(saved["curve"])
            self.env_steps, self.updates = saved["env_steps"], saved["updates"]
            self.best = saved.get("best")
            self.checks = list(saved.get("checks", []))
            self.clock = Clock(saved["wall_s"])
            self.resumed_from = self.env_steps
        self.every = checkpoint_interval(budget, n_envs)
        self.next_checkpoint = (self.env_steps // self.every + 1) * self.every

    @property
    def done(self) -> bool:
        return self.stopped is not None or self.env_steps >= self.cap

    def confirm(self, policy: Any, at: str) -> bool:
        """The stop rule's confirmation: the target on fresh validation episodes."""
        target = self.rule.success_rate
        assert target is not None
        episodes = self.rule.confirm_episodes
        result, _ = evaluate(policy, self.spec, episodes, confirmation_seeds(episodes))
        met = result.success_rate >= target
        self.checks.append({"at": at, "env_steps": self.env_steps, "met": met, **result.summary()})
        return met

    def recall(self, make_policy: Callable[[], Any]) -> None:
        """Before training a run that starts from a policy: when that policy already meets the
        target on the confirmation episodes, the run stops at 0 env steps (the case library's
        memory answering directly) and keeps the policy as it is."""
        if self.rule.success_rate is None or self.env_steps or self.resumed_from:
            return
        if self.confirm(make_policy(), "start"):
            self.stopped = {"reason": RECALLED, "env_steps": 0, "target": self.rule.success_rate}

    def tick(
        self, make_policy: Callable[[], Any], metrics: dict[str, float], can_checkpoint: bool = True
    ) -> None:
        """After a vector step: a curve point when due, a progress report (which may raise
        Cancelled), and a checkpoint when due and the trainer is at a resumable point."""
        point = (
            self.curve.add(make_policy(), self.env_steps, self.updates, self.clock())
            if self.curve.due(self.env_steps)
            else None
        )
        if (
            point is not None
            and self.keep_best
            and (self.best is None or curve_score(point) >= tuple(self.best["score"]))
        ):
            assert self.weights is not None
            self.best = {
                "score": list(curve_score(point)),
                "env_steps": self.env_steps,
                # A CPU copy (on the CPU, a clone as before): the policy file's tensors.
                "state_dict": {
                    k: v.detach().to("cpu", copy=True) for k, v in self.weights().items()
                },
            }
        target = self.rule.success_rate
        verdict = self.rule.judge(self.curve.points) if point and self.rule.judge else None
        if verdict is not None:
            self.stopped = {"reason": verdict, "env_steps": self.env_steps}
        elif point is not None and target is not None:
            if point["success_rate"] >= target and self.confirm(make_policy(), "curve"):
                self.stopped = {
                    "reason": TARGET_MET,
                    "env_steps": self.env_steps,
                    "target": target,
                }
            elif plateaued(
                self.curve.points,
                target,
                self.rule.patience,
                self.cap - self.env_steps,
                schedules_done=self.env_steps >= self.budget,
            ):
                self.stopped = {"reason": PLATEAU, "env_steps": self.env_steps}
        if self.progress is not None:
            self.progress(
                Progress(
                    self.env_steps,
                    self.cap,
                    self.updates,
                    metrics,
                    point,
                    make_policy,
                    wall_s=self.clock(),
                    stop=self.stopped,
                )
            )
        if (
            can_checkpoint
            and self.stopped is None
            and self.checkpoint is not None
            and self.next_checkpoint <= self.env_steps < self.cap
        ):
            blob = write_checkpoint(
                {
                    "algorithm": self.name,
                    "objects": {k: o.state_dict() for k, o in self.objects.items()},
                    "torch_rng": torch.get_rng_state(),
                    **(
                        {"cuda_rng": torch.cuda.get_rng_state(self.device)}
                        if self.device.type == "cuda"
                        else {}
                    ),
                    "curve": self.curve.state_dict(),
                    "best": self.best,
                    "checks": self.checks,
                    "env_steps": self.env_steps,
                    "updates": self.updates,
                    "wall_s": self.clock(),
                }
            )
            if len(blob) > CHECKPOINT_LIMIT:  # the trainers' bounds keep under it; never stored
                raise ValueError(
                    f"a checkpoint of {len(blob) / 2**20:.0f} MiB passes the limit of "
                    f"{CHECKPOINT_LIMIT / 2**20:.0f} MiB"
                )
            self.checkpoint.save(blob)
            while self.next_checkpoint <= self.env_steps:
                self.next_checkpoint += self.every

    def outcome(self, hp: Any, spec: ScenarioSpec, state_dict: dict[str, Any]) -> TrainOutcome:
        """The trained policy: the last weights, or with keep_best those of the best curve point
        when it beats the last one (the last point is the final weights, so a tie keeps them).
        A run stopped on its target (or recalled) keeps the weights that were confirmed."""
        kept = None
        stop = self.stopped or {"reason": BUDGET_SPENT, "env_steps": self.env_steps}
        confirmed = stop["reason"] in (TARGET_MET, RECALLED)
        if (
            self.keep_best
            and not confirmed
            and self.best is not None
            and self.best["env_steps"] != self.env_steps
        ):
            state_dict, kept = self.best["state_dict"], self.best["env_steps"]
        # The file holds CPU tensors whatever the device: write_policy copies them there.
        blob = policy_blob(self.name, hp.model_dump(), spec, state_dict)
        return TrainOutcome(
            blob,
            self.env_steps,
            self.updates,
            self.clock(),
            self.curve.points,
            self.resumed_from,
            kept_at=kept if kept is not None else (self.env_steps if self.keep_best else None),
            stop={**stop, "checks": self.checks},
        )


def credited(reward: np.ndarray, credit: str) -> np.ndarray:
    """The (B, n) reward each agent learns from: its own (`own`), or the team mean given to
    every agent (`team`)."""
    if credit == "own":
        return reward
    return np.broadcast_to(reward.mean(axis=1, keepdims=True), reward.shape).astype(np.float32)


def explore_step(
    world: Any,
    replay: Any,
    explore: np.random.Generator,
    chosen: np.ndarray,
    eps: float,
    credit: str,
) -> Obs:
    """One epsilon-greedy vector step of the replay learners: each agent takes a uniform action
    with probability eps, else its chosen one; the transition, with the reward of `credit`, goes
    into `replay`. Returns the next observation."""
    random = explore.integers(0, N_ACTIONS, size=chosen.shape)
    actions = np.where(explore.random(chosen.shape) < eps, random, chosen)
    before = world.state
    out = world.step(actions)
    replay.add(before, actions, credited(out.reward, credit), out.terminated, out.final_state)
    return out.obs


def anneal_lr(final: float, progress: float, *opts: torch.optim.Optimizer) -> None:
    """Linear learning-rate decay of every group from its first rate to `final` times it over the
    budget. The first rate is kept in the group as `initial_lr` (torch's schedulers' key), so it
    travels with the optimiser's checkpoint."""
    scale = 1.0 - (1.0 - final) * min(max(progress, 0.0), 1.0)
    for opt in opts:
        for group in opt.param_groups:
            group["lr"] = group.setdefault("initial_lr", group["lr"]) * scale


def optimise(
    opt: torch.optim.Optimizer, loss: torch.Tensor, params: Any, grad_clip: float, what: str
) -> float:
    """One guarded gradient step: NaN check, backward, norm clip, step."""
    check_finite(loss, what)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, grad_clip)
    opt.step()
    return float(loss.item())


def soft_update(net: torch.nn.Module, target: torch.nn.Module, tau: float) -> None:
    with torch.no_grad():
        for p, tp in zip(net.parameters(), target.parameters()):
            tp.lerp_(p, tau)
        for b, tb in zip(net.buffers(), target.buffers()):
            tb.copy_(b)


def load_warm_start(
    net: torch.nn.Module, warm_start: dict[str, Any] | None, algorithm: str
) -> None:
    """Load a trained policy's weights into a fresh network before training (a warm start:
    fine-tuning on a neighbouring task). The network must be the same shape: same algorithm, same architecture."""
    if warm_start is None:
        return
    if warm_start.get("algorithm") != algorithm:
        raise ValueError(f"a {warm_start.get('algorithm')} policy cannot start a {algorithm} run")
    try:
        net.load_state_dict(warm_start["state_dict"])
    except RuntimeError as exc:  # missing keys or other sizes: name the first mismatch
        detail = str(exc).strip().splitlines()
        raise ValueError(
            "the policy's network does not fit these hyperparameters: "
            + (detail[1].strip() if len(detail) > 1 else detail[0])
        ) from exc


def frozen_copy(net: ModuleT) -> ModuleT:
    import copy

    target = copy.deepcopy(net)
    for p in target.parameters():
        p.requires_grad_(False)
    return target
