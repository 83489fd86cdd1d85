"""Policy and checkpoint files: safetensors, with everything that is not a tensor as JSON in its
header. Reading one never unpickles, so a file runs none of its own code (docs/decisions.md,
"Files that run code").

A safetensors file is an 8-byte little-endian header length, a JSON header (each tensor's dtype,
shape and byte range, and a `__metadata__` map of strings) and the raw arrays. A policy file is
the network's `state_dict` under its own names, so `safetensors.torch.load_file` gives it as it
is, and its metadata says what the network is (docs/guide.md, "A downloaded policy"). A checkpoint is any
tree of dicts, lists, tuples, scalars, tensors and NumPy arrays: the arrays go in as numbered
tensors and the tree, with references to them, as JSON.

Policies from before (`cogrl-policy/1`) are pickles (torch.save). They are read once, by
`convert_pickled_policy` (`cogrl convert-policies`), with torch's weights-only unpickler, which
builds nothing but tensors and plain containers; everything else refuses them by name.
"""

from __future__ import annotations

import io
import json
import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np
import safetensors
import safetensors.torch
import torch

POLICY_FORMAT = "cogrl-policy/2"
PICKLED_POLICY_FORMAT = "cogrl-policy/1"  # torch.save; read only by convert_pickled_policy
CHECKPOINT_FORMAT = "cogrl-checkpoint/2"  # /1 was torch.save: never read (a run restarts)
# What a policy file's metadata holds besides the weights: strings as they are, the rest as JSON,
# and the state_dict's names in the network's order (safetensors sorts them, and its reader
# returns them in no fixed order).
POLICY_TEXT = ("format", "algorithm")
POLICY_JSON = ("observation", "hyperparameters", "trained_on")
ORDER = "state_dict_keys"
# safetensors' own cap on the header (its Rust reader refuses larger ones).
HEADER_LIMIT = 100_000_000
CONVERT_HINT = "convert it once with `cogrl convert-policies`"


class FileRefused(ValueError):
    """A file this project will not read; the message names it and says why."""


def _looks_safetensors(blob: bytes) -> bool:
    size = int.from_bytes(blob[:8], "little") if len(blob) >= 9 else 0
    return 2 <= size <= len(blob) - 8 and blob[8:9] == b"{"


def is_pickle(blob: bytes) -> bool:
    """torch.save's zip archive, or a bare pickle (protocol 2 and later start with 0x80). A
    safetensors header's length may start with 0x80 too: what parses as one is one. Either way
    nothing here unpickles; this only picks the reason a file is refused."""
    if _looks_safetensors(blob):
        return False
    return blob[:4] == b"PK\x03\x04" or blob[:1] == b"\x80"


def _metadata(blob: bytes, what: str) -> dict[str, str]:
    """The header's metadata, read before any tensor; refuses a pickle without unpickling it."""
    if is_pickle(blob):
        raise FileRefused(
            f"{what} is a pickle (torch.save, the format before {POLICY_FORMAT}); it is not read, "
            f"since unpickling can run code: {CONVERT_HINT}"
        )
    size = int.from_bytes(blob[:8], "little") if len(blob) >= 8 else 0
    if not 2 <= size <= min(HEADER_LIMIT, len(blob) - 8):
        raise FileRefused(f"{what} is not a safetensors file")
    try:
        header = json.loads(blob[8 : 8 + size])
    except ValueError as exc:
        raise FileRefused(f"{what} is not a safetensors file: {exc}") from exc
    meta = header.get("__metadata__") if isinstance(header, dict) else None
    if not isinstance(meta, dict) or not all(isinstance(v, str) for v in meta.values()):
        raise FileRefused(f"{what} has no cogrl metadata")
    return meta


def _tensors(blob: bytes, what: str) -> dict[str, torch.Tensor]:
    try:
        return safetensors.torch.load(blob)
    except (safetensors.SafetensorError, ValueError, TypeError) as exc:
        raise FileRefused(f"{what} is not a readable safetensors file: {exc}") from exc


def _own(t: torch.Tensor, seen: set[int]) -> torch.Tensor:
    """A dense CPU tensor that shares no memory with one already stored (safetensors refuses
    aliases, which a file could not restore anyway)."""
    t = t.detach().cpu().contiguous()
    if t.numel():
        ptr = t.untyped_storage().data_ptr()
        if ptr in seen:
            t = t.clone()
            ptr = t.untyped_storage().data_ptr()
        seen.add(ptr)
    return t


def write_policy(saved: Mapping[str, Any]) -> bytes:
    """A policy file from the dict that `read_policy` gives back (learn.common.policy_blob)."""
    unknown = set(saved) - {*POLICY_TEXT, *POLICY_JSON, "state_dict"}
    if unknown:
        raise ValueError(f"a policy file has no field {sorted(unknown)[0]!r}")
    meta = {k: str(saved[k]) for k in POLICY_TEXT if k in saved}
    # allow_nan=False: the hyperparameters and the spec are finite, and other readers of the file
    # (anything that parses JSON) need not know NaN.
    meta |= {k: json.dumps(saved[k], allow_nan=False) for k in POLICY_JSON if k in saved}
    meta[ORDER] = json.dumps(list(saved["state_dict"]))
    seen: set[int] = set()
    state = {}
    for name, value in saved["state_dict"].items():
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"state_dict entry {name!r} is a {type(value).__name__}, not a tensor")
        state[name] = _own(value, seen)
    return safetensors.torch.save(state, metadata=meta)


def read_policy(blob: bytes, what: str = "the policy file") -> dict[str, Any]:
    """The policy's fields (format, algorithm, observation when recorded, hyperparameters,
    trained_on) and its `state_dict`; FileRefused for a pickle or anything not a policy file."""
    meta = _metadata(blob, what)
    if meta.get("format") != POLICY_FORMAT:
        raise FileRefused(f"{what} is not a cogrl policy file ({POLICY_FORMAT})")
    saved: dict[str, Any] = {k: meta[k] for k in POLICY_TEXT if k in meta}
    try:
        saved |= {k: json.loads(meta[k]) for k in POLICY_JSON if k in meta}
    except ValueError as exc:
        raise FileRefused(f"{what}: its metadata is not JSON ({exc})") from exc
    if not isinstance(saved.get("hyperparameters"), dict) or not isinstance(
        saved.get("trained_on"), dict
    ):
        raise FileRefused(f"{what} lacks its hyperparameters or its scenario")
    tensors = _tensors(blob, what)
    try:
        order = json.loads(meta[ORDER]) if ORDER in meta else sorted(tensors)
    except ValueError as exc:
        raise FileRefused(f"{what}: its {ORDER} is not JSON ({exc})") from exc
    if not isinstance(order, list) or sorted(order) != sorted(tensors):
        raise FileRefused(f"{what}: its {ORDER} does not name its tensors")
    saved["state_dict"] = {name: tensors[name] for name in order}
    return saved


def _encode(obj: Any, tensors: dict[str, torch.Tensor], seen: set[int]) -> Any:
    """The JSON tree of a checkpoint. Every JSON object is a tagged node (`tensor`, `ndarray`,
    `tuple`, `dict`), so a dict of the trainer's never reads as one; dict keys may be ints
    (an optimiser's state is keyed by parameter index)."""
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else {"float": repr(obj)}
    if isinstance(obj, (torch.Tensor, np.ndarray)):
        name = str(len(tensors))
        if isinstance(obj, np.ndarray):
            tensors[name] = _own(torch.from_numpy(np.ascontiguousarray(obj)), seen)
            return {"ndarray": name}
        tensors[name] = _own(obj, seen)
        return {"tensor": name}
    if isinstance(obj, list):
        return [_encode(v, tensors, seen) for v in obj]
    if isinstance(obj, tuple):
        return {"tuple": [_encode(v, tensors, seen) for v in obj]}
    if isinstance(obj, dict):
        return {
            "dict": [[_encode(k, tensors, seen), _encode(v, tensors, seen)] for k, v in obj.items()]
        }
    raise TypeError(f"a checkpoint cannot hold a {type(obj).__name__}")


def _decode(node: Any, tensors: dict[str, torch.Tensor], what: str) -> Any:
    if node is None or isinstance(node, (bool, int, float, str)):
        return node
    if isinstance(node, list):
        return [_decode(v, tensors, what) for v in node]
    if not isinstance(node, dict) or len(node) != 1:
        raise FileRefused(f"{what}: a malformed node in its tree")
    ((tag, value),) = node.items()
    if tag in ("tensor", "ndarray"):
        if not isinstance(value, str) or value not in tensors:
            raise FileRefused(f"{what}: its tree names a tensor it lacks ({value!r})")
        return tensors[value] if tag == "tensor" else tensors[value].numpy()
    if tag == "float" and value in ("nan", "inf", "-inf"):
        return float(value)
    if tag == "tuple" and isinstance(value, list):
        return tuple(_decode(v, tensors, what) for v in value)
    if tag == "dict" and isinstance(value, list):
        out = {}
        for pair in value:
            if not isinstance(pair, list) or len(pair) != 2:
                raise FileRefused(f"{what}: a malformed dict entry in its tree")
            key = _decode(pair[0], tensors, what)
            if not isinstance(key, (str, int)):
                raise FileRefused(f"{what}: a dict key that is a {type(key).__name__}")
            out[key] = _decode(pair[1], tensors, what)
        return out
    raise FileRefused(f"{what}: an unknown node {tag!r} in its tree")


def write_checkpoint(tree: dict[str, Any]) -> bytes:
    """A checkpoint file of a trainer's state (learn.common.TrainingLoop)."""
    tensors: dict[str, torch.Tensor] = {}
    encoded = _encode(tree, tensors, set())
    meta = {"format": CHECKPOINT_FORMAT, "tree": json.dumps(encoded, separators=(",", ":"))}
    return safetensors.torch.save(tensors, metadata=meta)


def read_checkpoint(blob: bytes, what: str = "the checkpoint") -> dict[str, Any]:
    meta = _metadata(blob, what)
    if meta.get("format") != CHECKPOINT_FORMAT or "tree" not in meta:
        raise FileRefused(f"{what} is not a cogrl checkpoint ({CHECKPOINT_FORMAT})")
    try:
        encoded = json.loads(meta["tree"])
    except ValueError as exc:
        raise FileRefused(f"{what}: its tree is not JSON ({exc})") from exc
    tree = _decode(encoded, _tensors(blob, what), what)
    if not isinstance(tree, dict):
        raise FileRefused(f"{what}: its tree is not a dict")
    return tree


def _why(exc: Exception) -> str:
    """The weights-only unpickler's own reason ("Unsupported global: GLOBAL exec was not an
    allowed global by default"), not the advice around it to load the file unsafely."""
    found = re.search(r"WeightsUnpickler error: ([^.\n]*)", str(exc))
    lines = str(exc).strip().splitlines()
    return found.group(1) if found else (lines[0] if lines else type(exc).__name__)


def convert_pickled_policy(blob: bytes, what: str) -> bytes:
    """A policy file of today from one of `cogrl-policy/1` (torch.save). torch's weights-only
    unpickler builds tensors, dicts, lists, tuples and scalars and refuses any other global, so a
    pickle that would run code fails here without running it; no global is allowed beyond those
    (the old files hold nothing else). FileRefused names `what` and the reason."""
    if not is_pickle(blob):
        raise FileRefused(f"{what} is not a pickled policy file")
    try:
        saved = torch.load(io.BytesIO(blob), map_location="cpu", weights_only=True)
    except Exception as exc:  # UnpicklingError for a refused global; others for a broken file
        raise FileRefused(
            f"{what} cannot be read safely, so it is not converted: {_why(exc)}"
        ) from exc
    if not isinstance(saved, dict) or saved.get("format") != PICKLED_POLICY_FORMAT:
        raise FileRefused(f"{what} is not a cogrl policy file ({PICKLED_POLICY_FORMAT})")
    state = saved.get("state_dict")
    if not isinstance(state, Mapping) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()
    ):
        raise FileRefused(f"{what}: its state_dict is not a map of names to tensors")
    try:
        return write_policy({**saved, "format": POLICY_FORMAT, "state_dict": dict(state)})
    except (ValueError, TypeError) as exc:  # an unknown field, or metadata that is not JSON
        raise FileRefused(f"{what} is not converted: {exc}") from exc
