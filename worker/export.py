"""A trained policy as a file that runs without this project: ONNX, and TorchScript beside it.

Every exported model maps one step of observations to per-agent action scores, on the names of
learn/contract.py; each algorithm's exporter (learn/<name>/export.py) says which outputs it has,
whether it fixes the team size (one actor head per agent) and whether it carries a recurrent state.
The batch axis is dynamic everywhere; the agent axis too where the team size is free. The ONNX
metadata (`metadata_props`) and the TorchScript file's `cogrl.json` carry the same description:
the observation spec (channels, grid, vector layout, action meanings), the algorithm, its
hyperparameters, the spec it was trained on and that spec's hash.

The worker exports when it makes a policy (worker/runner.py); policies made before get their
files from the `cogrl.export_policy` task or `cogrl export --all` (`convert_policy`).
"""

from __future__ import annotations

import io
import json
import logging
import types
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from sqlalchemy.orm import Session
from torch import nn

from app.artifacts import service as artifact_store
from app.artifacts.service import ArtifactKind
from app.models import Artifact, PolicyRecord
from app.policies import inference
from app.scenarios import service as specs
from learn import registry
from learn.common import observation_mismatch
from learn.contract import (
    ACTIONS,
    ADJ,
    FORMAT,
    LOGITS,
    Q_VALUES,
    STATE_IN,
    STATE_OUT,
    VALUES,
    VEC,
)
from learn.contract import GRID as GRID_INPUT
from learn.files import FileRefused, read_policy
from learn.training import load_policy
from sim.observation import CHANNELS, COARSE, GRID, N_CHANNELS, N_VECTOR, VECTOR, fine_cell
from sim.spec import ScenarioSpec
from sim.state import N_ACTIONS

log = logging.getLogger("cogrl.worker")
OPSET = 17
# Artifact kinds and media types (the API serves them; app.policies.inference reads the ONNX one).
KINDS = {
    "onnx": (ArtifactKind.ONNX, "application/octet-stream", "onnx"),
    "torchscript": (ArtifactKind.TORCHSCRIPT, "application/octet-stream", "torchscript.pt"),
}
# How close the files must come to the network (numpy.allclose) before an export is stored.
VERIFY_RTOL, VERIFY_ATOL = 1e-5, 1e-5


class NotExportable(ValueError):
    """This policy cannot be exported; the message says why (the API answers it as a 422)."""


@dataclass
class ExportFiles:
    onnx: bytes
    torchscript: bytes
    metadata: dict[str, str]


def observation_spec(spec: ScenarioSpec) -> dict[str, Any]:
    fine = fine_cell(spec)
    return {
        "grid": {
            "shape": [N_CHANNELS, GRID, GRID],
            "channels": list(CHANNELS),
            "fine_cell_m": round(fine, 6),
            "coarse_cell_m": round(fine * COARSE, 6),
            "layout": "row 0 is the southmost row (+y up), column 0 the westmost; the agent sits on the centre cell",
        },
        "vec": {"shape": [N_VECTOR], "fields": list(VECTOR)},
        "adj": {
            "shape": ["n"],
            "meaning": "within the communication radius, the agent itself included",
        },
        "source": "sim.observation.observe (docs/observation.md); the PettingZoo adapter's grid, vec and adj",
    }


def _traceable(module: nn.Module) -> nn.Module:
    """The module with every block whose forward a trace would fix to the example's shapes given a
    forward that computes the same function symbolically. `_verify` checks the result on other
    shapes, so a block this does not know fails the export instead of the user's run."""
    for m in module.modules():
        gather = getattr(m, "gather", None)
        if callable(gather):
            m.forward = types.MethodType(_spatial_attention, m)
            gather(GRID, GRID)  # made (and cached) here, so the trace sees a constant
    return module


def _spatial_attention(self: Any, x: torch.Tensor) -> torch.Tensor:
    """nets.SpatialAttention's function on the G x G grid with its dense-convolution index as a
    constant (made before the trace). Traced as written, the index is built inside the trace, and
    the file would rebuild it at every call (meshgrid, nonzero, scatters: 80 % of a step's time)."""
    pooled = torch.cat([x.amax(dim=1, keepdim=True), x.mean(dim=1, keepdim=True)], dim=1)
    weights = torch.cat([self.conv.weight.flatten(), self.conv.weight.new_zeros(1)])
    dense = weights[self.gather(GRID, GRID)]  # (G*G, 2*G*G)
    return torch.sigmoid(self.bn((pooled.flatten(1) @ dense.t()).view(-1, 1, GRID, GRID)))


def _verify(
    module: nn.Module,
    traced: Any,
    onnx_bytes: bytes,
    inputs: list[str],
    fixed_n: int | None,
    state_dim: int | None,
) -> None:
    """Both files against the module on a batch (and team size) other than the example's."""
    import onnxruntime as ort

    gen = torch.Generator().manual_seed(0)
    b, n = 5, fixed_n or 4
    feed = [
        torch.rand(b, n, N_CHANNELS, GRID, GRID, generator=gen),
        torch.randn(b, n, N_VECTOR, generator=gen),
        (torch.rand(b, n, n, generator=gen) < 0.5) | torch.eye(n, dtype=torch.bool),
    ]
    if state_dim is not None:
        feed.append(torch.randn(b, n, state_dim, generator=gen))
    with torch.no_grad():
        want = [t.numpy() for t in _as_tuple(module(*feed))]
        scripted = [t.numpy() for t in _as_tuple(traced(*feed))]
    session = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    try:
        got = session.run(None, {k: t.numpy() for k, t in zip(inputs, feed)})
    except Exception as exc:
        raise RuntimeError(f"the ONNX file fails on batch {b} x {n} agents: {exc}") from exc
    for name, files in (("ONNX", got), ("TorchScript", scripted)):
        for g, w in zip(files, want):
            # Relative to the output's largest magnitude as well as absolute: a trained policy's
            # Q-values reach tens, where float32's spacing alone is 4e-6, and a summation order's
            # error scales with the sums, not with each element (6.1e-5 on a 2.7 beside 174).
            if g.shape != w.shape or not close(g, w):
                raise RuntimeError(
                    f"the {name} file does not reproduce the policy on batch {b} x {n} agents"
                )


def close(got: np.ndarray, want: np.ndarray) -> bool:
    """The exported file reproduces `want` to float32's precision at the output's scale."""
    scale = float(np.abs(want).max(initial=0.0))
    return bool(np.abs(got - want).max(initial=0.0) <= VERIFY_ATOL + VERIFY_RTOL * scale)


def _as_tuple(out: Any) -> tuple[torch.Tensor, ...]:
    return tuple(out) if isinstance(out, (tuple, list)) else (out,)


def describe(
    saved: dict[str, Any], outputs: list[str], fixed_n: int | None, state_dim: int | None
) -> dict[str, str]:
    """The metadata, every value a string (ONNX metadata_props are string pairs)."""
    spec = ScenarioSpec.from_dict(saved["trained_on"])
    inputs = {
        GRID_INPUT: f"(batch, agents, {N_CHANNELS}, {GRID}, {GRID}) float32",
        VEC: f"(batch, agents, {N_VECTOR}) float32",
        ADJ: "(batch, agents, agents) bool",
    }
    out_doc = {
        Q_VALUES: "(batch, agents, 5) Q-value of each action; greedy action = argmax",
        LOGITS: "(batch, agents, 5) action logits; greedy action = argmax",
        VALUES: "(batch, agents) the critic's value of the state",
    }
    if state_dim is not None:
        inputs[STATE_IN] = (
            f"(batch, agents, {state_dim}) float32 GRU state; zeros at an episode's start"
        )
        out_doc[STATE_OUT] = (
            f"(batch, agents, {state_dim}) the GRU state to pass as h at the next step"
        )
    meta = {
        "cogrl_format": FORMAT,
        "algorithm": saved["algorithm"],
        "hyperparameters": json.dumps(saved["hyperparameters"], sort_keys=True),
        "spec_hash": specs.spec_hash(spec),
        "trained_on": json.dumps(spec.to_dict(), sort_keys=True),
        "observation": json.dumps(observation_spec(spec)),
        "actions": json.dumps(list(ACTIONS)),
        "n_actions": str(N_ACTIONS),
        "inputs": json.dumps(inputs),
        "outputs": json.dumps({k: out_doc[k] for k in outputs}),
        "agents": "any" if fixed_n is None else str(fixed_n),
        "recurrent_state_dim": "" if state_dim is None else str(state_dim),
    }
    return meta


def export_policy(policy_blob: bytes) -> ExportFiles:
    """Both files of a policy (a few seconds on a CPU); NotExportable says why one cannot be."""
    try:
        saved = read_policy(policy_blob)
    except FileRefused as exc:  # a pickle of before (the reason names the converter) or no policy
        raise NotExportable(str(exc)) from exc
    reason = observation_mismatch(saved)
    if reason is not None:
        raise NotExportable(reason)
    graph = registry.get(saved["algorithm"]).exporter().graph(load_policy(policy_blob))
    module, fixed_n, state_dim = graph.module, graph.fixed_n, graph.state_dim
    inputs, outputs = list(graph.inputs), list(graph.outputs)
    module = _traceable(module.eval())
    n = fixed_n or 3
    example: list[torch.Tensor] = [
        torch.zeros(2, n, N_CHANNELS, GRID, GRID),
        torch.zeros(2, n, N_VECTOR),
        torch.ones(2, n, n, dtype=torch.bool),
    ]
    if state_dim is not None:
        example.append(torch.zeros(2, n, state_dim))
    axes = {"batch": 0} if fixed_n else {"batch": 0, "agents": 1}
    dynamic: dict[str, dict[int, str]] = {}
    for name in inputs + outputs:
        dynamic[name] = {i: a for a, i in axes.items()}
    if fixed_n is None:
        dynamic[ADJ][2] = "agents"
    meta = describe(saved, outputs, fixed_n, state_dim)
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the legacy exporter's deprecation and tracer warnings
        # torch's annotation names only paths; the legacy exporter (dynamo=False) writes to a file object.
        torch.onnx.export(
            module,
            tuple(example),
            buf,  # type: ignore[arg-type]
            input_names=inputs,
            output_names=outputs,
            dynamic_axes=dynamic,
            opset_version=OPSET,
            dynamo=False,
        )
        module.requires_grad_(False)  # the TorchScript file runs without autograd
        with torch.no_grad():
            traced = torch.jit.trace(module, tuple(example), check_trace=False)
    onnx_bytes = _with_metadata(buf.getvalue(), meta)
    _verify(module, traced, onnx_bytes, inputs, fixed_n, state_dim)
    ts = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter(
            "ignore"
        )  # torch.jit's deprecation in favour of torch.export (docs/decisions.md)
        torch.jit.save(traced, ts, _extra_files={"cogrl.json": json.dumps(meta)})
    return ExportFiles(onnx_bytes, ts.getvalue(), meta)


def _with_metadata(model_bytes: bytes, meta: dict[str, str]) -> bytes:
    import onnx

    model = onnx.load_from_string(model_bytes)
    del model.metadata_props[:]
    for k, v in meta.items():
        model.metadata_props.add(key=k, value=v)
    model.producer_name = "cogrl"
    model.doc_string = (
        "cogrl policy: (grid, vec, adj) -> per-agent action scores; see metadata_props"
    )
    onnx.checker.check_model(model)
    return model.SerializeToString()


def try_export(policy_blob: bytes) -> ExportFiles | str:
    """The files, or the reason there are none (never raises: a trained run keeps its result)."""
    try:
        return export_policy(policy_blob)
    except NotExportable as exc:
        return str(exc)
    except Exception as exc:
        log.exception("exporting the policy failed")
        return f"export failed: {type(exc).__name__}: {exc}"


def store_exports(
    session: Session, files: ExportFiles | str | None, job_id: str, run_id: str
) -> None:
    """Artifacts "onnx" and "torchscript" of the run, or "export_error" with the reason."""
    if files is None:
        return
    if isinstance(files, str):
        artifact_store.save_artifact(
            session,
            kind=ArtifactKind.EXPORT_ERROR,
            content=inference.export_error_content(files),
            filename=f"export-error-{run_id}.json",
            media_type="application/json",
            job_id=job_id,
            run_id=run_id,
        )
        return
    for fmt, content in (("onnx", files.onnx), ("torchscript", files.torchscript)):
        kind, media, ext = KINDS[fmt]
        artifact_store.save_artifact(
            session,
            kind=kind,
            content=content,
            filename=f"policy-{run_id}.{ext}",
            media_type=media,
            job_id=job_id,
            run_id=run_id,
        )


def has_exports(session: Session, policy: PolicyRecord) -> bool:
    """Files, or a failure this exporter recorded (an older exporter's failure is tried again)."""
    if artifact_store.newest_run_artifact(session, policy.run_id, ArtifactKind.ONNX) is not None:
        return True
    error = artifact_store.newest_run_artifact(session, policy.run_id, ArtifactKind.EXPORT_ERROR)
    return (
        error is not None
        and inference.export_error_reason(artifact_store.artifact_bytes(error)) is not None
    )


def convert_policy(session: Session, policy: PolicyRecord) -> str:
    """Export a policy made before exports existed (idempotent): 'exported', 'refused' or 'present'."""
    if has_exports(session, policy):
        return "present"
    art = session.get(Artifact, policy.artifact_id)
    files = (
        try_export(artifact_store.artifact_bytes(art))
        if art is not None
        else "the policy's weights are missing"
    )
    store_exports(session, files, policy.job_id, policy.run_id)
    return "refused" if isinstance(files, str) else "exported"
