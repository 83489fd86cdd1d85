"""Acting with a trained policy inside the API process: its ONNX file under onnxruntime, no torch.

`POST /v1/policies/{id}/act` takes a batch of observations in the PettingZoo adapter's layout (one
dict per environment, `agent_i -> {grid, vec, adj}`) or world states (positions, landmarks,
obstacles) from which `sim.observation.observe` builds them, and returns each agent's greedy action
and, when asked, the values the model computed. Loaded models are kept per process, least recently
used first out, within COGRL_INFERENCE_CACHE_BYTES of ONNX files.
"""

from __future__ import annotations

import dataclasses
import json
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, Field, StrictBool

from app.errors import InvalidField
from app.settings import get_settings
from app.validation import Strict
from learn.contract import ADJ, STATE_IN, STATE_OUT, VALUES, VEC
from learn.contract import GRID as GRID_INPUT
from sim.observation import GRID, N_CHANNELS, N_VECTOR, Obs, observe
from sim.spec import LIMITS, ScenarioSpec, SpecError
from sim.state import N_ACTIONS, State

Finite = Annotated[float, Field(allow_inf_nan=False)]
Row = Annotated[list[Finite], Field(min_length=GRID, max_length=GRID)]
Plane = Annotated[list[Row], Field(min_length=GRID, max_length=GRID)]
Point = Annotated[
    list[Annotated[float, Field(allow_inf_nan=False, ge=-1000, le=1000)]],
    Field(min_length=2, max_length=2),
]
MAX_AGENTS = int(LIMITS["n_agents"][1])

# The worker stores an export that failed as an ArtifactKind.EXPORT_ERROR artifact with the reason and the
# exporter's revision. A failure from this revision is final; one from an older revision is retried,
# since a fixed exporter may succeed (revision 2 made the check relative as well as absolute, and
# revision 1 had refused every trained policy whose Q-values were large: docs/decisions.md).
EXPORTER_REVISION = 2


def export_error_content(reason: str) -> bytes:
    """What the worker stores for an export that failed: the reason and this exporter's revision."""
    return json.dumps({"reason": reason, "exporter": EXPORTER_REVISION}).encode()


def export_error_reason(content: bytes) -> str | None:
    """The reason of a stored export failure, or None where an older exporter recorded it."""
    try:
        error = json.loads(content)
    except ValueError:
        return "unknown"
    if int(error.get("exporter", 1)) < EXPORTER_REVISION:
        return None
    return str(error.get("reason", "unknown"))


class AgentObsIn(Strict):
    """One agent's observation, as the PettingZoo adapter gives it (sim/pettingzoo_env.py)."""

    grid: Annotated[
        list[Plane],
        Field(
            min_length=N_CHANNELS,
            max_length=N_CHANNELS,
            description=f"({N_CHANNELS}, {GRID}, {GRID}) egocentric grid",
        ),
    ]
    vec: Annotated[
        list[Finite], Field(min_length=N_VECTOR, max_length=N_VECTOR, description="the vector part")
    ]
    adj: Annotated[
        list[StrictBool | Annotated[int, Field(ge=0, le=1)]],
        Field(
            min_length=1,
            max_length=MAX_AGENTS,
            description="this agent's row of the communication adjacency (0/1 or booleans), one entry per agent",
        ),
    ]


class WorldStateIn(Strict):
    """World states of B environments; the server observes them with the policy's trained-on
    scenario (ranges, radii, map), for the numbers of agents, landmarks and obstacles given."""

    positions: Annotated[
        list[Annotated[list[Point], Field(min_length=1, max_length=MAX_AGENTS)]],
        Field(
            min_length=1,
            description="(B, n, 2) agent centres in metres, the map centred on the origin",
        ),
    ]
    landmarks: Annotated[
        list[Annotated[list[Point], Field(min_length=1, max_length=int(LIMITS["n_landmarks"][1]))]],
        Field(min_length=1, description="(B, m, 2) landmark centres"),
    ]
    obstacles: (
        list[Annotated[list[Point], Field(max_length=int(LIMITS["n_obstacles"][1]))]] | None
    ) = Field(None, description="(B, L, 2) obstacle centres; none when omitted")
    t: list[Annotated[int, Field(ge=0, le=100_000)]] | None = Field(
        None, description="(B,) steps into the episode; 0 when omitted"
    )
    last_actions: list[list[Annotated[int, Field(ge=0, le=N_ACTIONS - 1)]]] | None = Field(
        None,
        description="(B, n) each agent's previous action (0 stay, 1 +x, 2 -x, 3 +y, 4 -y); 0 when omitted",
    )


class ActIn(Strict):
    observations: list[Annotated[dict[str, AgentObsIn], Field(min_length=1)]] | None = Field(
        None,
        min_length=1,
        description="one PettingZoo observation dict per environment: agent_0 .. agent_{n-1}",
    )
    state: WorldStateIn | None = Field(None, description="world states instead of observations")
    hidden: list[list[list[Finite]]] | None = Field(
        None,
        description="r_maddpg: (B, n, D) GRU state returned by the previous call; zeros (an episode's start) when omitted",
    )
    return_values: StrictBool = Field(
        False, description="also return the model's per-action values (Q-values or logits)"
    )


class ActOut(BaseModel):
    """Greedy actions; the optional parts appear only when they apply (the route excludes unset fields)."""

    policy_id: str
    algorithm: str
    batch: int
    agents: int
    actions: list[list[int]] = Field(description="(B, n) greedy action of each agent")
    values_kind: str | None = Field(
        None, description="with return_values: what `values` holds (q_values or logits)"
    )
    values: list[Any] | None = Field(
        None, description="with return_values: (B, n, actions) per-action values"
    )
    state_values: list[Any] | None = Field(
        None, description="with return_values, where the model has them: (B, n) state values"
    )
    hidden: list[Any] | None = Field(
        None, description="r_maddpg: (B, n, D) GRU state to pass back with the next step"
    )


@dataclass
class Model:
    session: Any  # onnxruntime.InferenceSession
    meta: dict[str, str]
    inputs: list[str]
    outputs: list[str]
    size: int

    @property
    def algorithm(self) -> str:
        return self.meta.get("algorithm", "")

    @property
    def fixed_n(self) -> int | None:
        agents = self.meta.get("agents", "any")
        return None if agents == "any" else int(agents)

    @property
    def state_dim(self) -> int | None:
        dim = self.meta.get("recurrent_state_dim", "")
        return int(dim) if dim else None


def _load(content: bytes) -> Model:
    import onnxruntime as ort

    settings = get_settings()
    options = ort.SessionOptions()
    options.intra_op_num_threads = settings.inference_threads
    options.inter_op_num_threads = 1
    options.log_severity_level = 3
    session = ort.InferenceSession(
        content, sess_options=options, providers=["CPUExecutionProvider"]
    )
    meta = dict(session.get_modelmeta().custom_metadata_map)
    return Model(
        session,
        meta,
        [i.name for i in session.get_inputs()],
        [o.name for o in session.get_outputs()],
        len(content),
    )


class ModelCache:
    """Loaded models by artifact id, least recently used out first past `max_bytes` of files."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self.models: OrderedDict[str, Model] = OrderedDict()
        self.lock = threading.Lock()
        self.loading: dict[str, threading.Lock] = {}

    @property
    def size(self) -> int:
        return sum(m.size for m in self.models.values())

    def get(self, key: str, content: Callable[[], bytes]) -> Model:
        with self.lock:
            if key in self.models:
                self.models.move_to_end(key)
                return self.models[key]
            gate = self.loading.setdefault(key, threading.Lock())
        with gate:  # one load per model, however many requests ask at once
            with self.lock:
                if key in self.models:
                    return self.models[key]
            model = _load(content())
            with self.lock:
                self.models[key] = model
                self.loading.pop(key, None)
                while len(self.models) > 1 and self.size > self.max_bytes:
                    self.models.popitem(last=False)
            return model


@lru_cache
def cache() -> ModelCache:
    return ModelCache(get_settings().inference_cache_bytes)


# --- inputs ----------------------------------------------------------------------------------


def _agents(n: int) -> list[str]:
    return [f"agent_{i}" for i in range(n)]


def from_observations(batch: list[dict[str, AgentObsIn]]) -> Obs:
    n = len(batch[0])  # at least one: ActIn refuses an environment without agents
    names = _agents(n)
    for b, env in enumerate(batch):
        if sorted(env, key=_agent_order) != names:
            raise InvalidField(
                ("observations", b),
                f"expected the agents {names[0]} .. {names[-1]} "
                f"(n = {n}, as in environment 0), got {sorted(env, key=_agent_order)[:6]}",
            )
        for name in names:
            if len(env[name].adj) != n:
                raise InvalidField(
                    ("observations", b, name, "adj"),
                    f"adj has {len(env[name].adj)} entries; it needs one per agent, n = {n}",
                )
    grid = np.array([[env[a].grid for a in names] for env in batch], dtype=np.float32)
    vec = np.array([[env[a].vec for a in names] for env in batch], dtype=np.float32)
    adj = np.array([[env[a].adj for a in names] for env in batch], dtype=bool)
    return Obs(grid, vec, adj)


def _agent_order(name: str) -> tuple[int, str]:
    head, _, tail = name.rpartition("_")
    # isascii: "agent_²" is a name like any other, not agent 2 (int() refuses "²").
    numbered = head == "agent" and tail.isascii() and tail.isdigit()
    return (int(tail), head) if numbered else (1 << 30, name)


def _stack(rows: list[list[Any]], loc: tuple[str, ...], what: str, dims: int) -> np.ndarray:
    lengths = {len(r) for r in rows}
    if len(lengths) > 1:
        raise InvalidField(
            loc, f"every environment must have the same number of {what}, got {sorted(lengths)}"
        )
    return np.array(rows, dtype=np.float64).reshape(len(rows), -1, dims) if dims else np.array(rows)


def from_state(state: WorldStateIn, trained_on: dict[str, Any]) -> tuple[ScenarioSpec, Obs]:
    loc = ("state",)
    b = len(state.positions)
    pos = _stack(state.positions, (*loc, "positions"), "agents", 2)
    marks = _stack(state.landmarks, (*loc, "landmarks"), "landmarks", 2)
    if marks.shape[0] != b:
        raise InvalidField(
            (*loc, "landmarks"), f"has {marks.shape[0]} environments, positions has {b}"
        )
    obst = np.zeros((b, 0, 2))
    if state.obstacles is not None:
        if len(state.obstacles) != b:
            raise InvalidField(
                (*loc, "obstacles"), f"has {len(state.obstacles)} environments, positions has {b}"
            )
        obst = (
            _stack(state.obstacles, (*loc, "obstacles"), "obstacles", 2)
            if any(state.obstacles)
            else np.zeros((b, 0, 2))
        )
    n, m = pos.shape[1], marks.shape[1]
    t = np.zeros(b, dtype=np.int64)
    if state.t is not None:
        if len(state.t) != b:
            raise InvalidField(
                (*loc, "t"), f"has {len(state.t)} entries, one per environment needed ({b})"
            )
        t = np.array(state.t, dtype=np.int64)
    last = np.zeros((b, n), dtype=np.int8)
    if state.last_actions is not None:
        last_arr = _stack(state.last_actions, (*loc, "last_actions"), "agents", 0)
        if last_arr.shape != (b, n):
            raise InvalidField(
                (*loc, "last_actions"), f"must be (B, n) = ({b}, {n}), got {tuple(last_arr.shape)}"
            )
        last = last_arr.astype(np.int8)
    try:
        spec = dataclasses.replace(
            ScenarioSpec.from_dict(trained_on), n_agents=n, n_landmarks=m, n_obstacles=obst.shape[1]
        )  # validated by ScenarioSpec itself
    except SpecError as exc:
        field = {
            "n_agents": "positions",
            "n_landmarks": "landmarks",
            "n_obstacles": "obstacles",
        }.get(exc.field, exc.field)
        raise InvalidField((*loc, field), exc.message) from exc
    except TypeError as exc:
        raise InvalidField(loc, str(exc)) from exc
    st = State(pos=pos, landmarks=marks, obstacles=obst, t=t, last_action=last)
    return spec, observe(spec, st)


# --- the call --------------------------------------------------------------------------------


def act(model: Model, body: ActIn, trained_on: dict[str, Any]) -> dict[str, Any]:
    # Checked here, after the policy was found, not in the model: an unknown policy is a 404
    # whatever the body, and JSON Schema cannot say "exactly one of".
    if (body.observations is None) == (body.state is None):
        raise InvalidField((), "give exactly one of observations and state")
    if body.observations is not None:
        obs = from_observations(body.observations)
        where: tuple[str, ...] = ("observations",)
    else:
        _, obs = from_state(body.state, trained_on)  # type: ignore[arg-type]
        where = ("state", "positions")
    b, n = obs.vec.shape[:2]
    settings = get_settings()
    if b * n > settings.max_act_agents:
        raise InvalidField(
            where,
            f"{b} environments x {n} agents = {b * n} agent-observations; at most "
            f"{settings.max_act_agents} per call (COGRL_MAX_ACT_AGENTS)",
        )
    if model.fixed_n is not None and n != model.fixed_n:
        raise InvalidField(
            where,
            f"this policy ({model.algorithm}) has one actor per agent and acts for exactly "
            f"n = {model.fixed_n} agents, got n = {n}",
        )
    feed: dict[str, np.ndarray] = {GRID_INPUT: obs.grid, VEC: obs.vec, ADJ: obs.adj}
    if model.state_dim is not None:
        feed[STATE_IN] = _hidden(body.hidden, b, n, model.state_dim)
    elif body.hidden is not None:
        raise InvalidField(("hidden",), f"this policy ({model.algorithm}) has no recurrent state")
    outs = dict(zip(model.outputs, model.session.run(None, {k: feed[k] for k in model.inputs})))
    scores = outs[model.outputs[0]]
    out: dict[str, Any] = {
        "algorithm": model.algorithm,
        "batch": b,
        "agents": n,
        "actions": scores.argmax(axis=-1).tolist(),
    }
    if body.return_values:
        out["values_kind"] = model.outputs[0]
        out["values"] = scores.tolist()
        if VALUES in outs:
            out["state_values"] = outs[VALUES].tolist()
    if STATE_OUT in outs:
        out["hidden"] = outs[STATE_OUT].tolist()
    return out


def _hidden(hidden: list[Any] | None, b: int, n: int, dim: int) -> np.ndarray:
    if hidden is None:
        return np.zeros((b, n, dim), dtype=np.float32)
    try:
        h = np.array(hidden, dtype=np.float32)
    except ValueError:
        h = np.zeros(0, dtype=np.float32)
    if h.shape != (b, n, dim):
        raise InvalidField(
            ("hidden",),
            f"must be (B, n, {dim}) = ({b}, {n}, {dim}), the `hidden` the previous "
            f"call returned, got {'a ragged array' if h.ndim == 1 and h.size == 0 else tuple(h.shape)}",
        )
    return h


Format = Literal["onnx", "torchscript"]
