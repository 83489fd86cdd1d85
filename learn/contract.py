"""The exported policy's contract, in one place: the names of a model's inputs and outputs, the
actions, and the format tag. Each algorithm's exporter (learn/<name>/export.py) builds its graph
on these names, the worker writes the files with them (worker/export.py), and the API feeds and
reads the files by them (the policies domain). Torch-free, so the API reads it without torch.

    grid (B, n, C, G, G) float32, vec (B, n, V) float32, adj (B, n, n) bool[, h (B, n, D) float32]
        -> q_values or logits (B, n, 5)[, values (B, n)][, h_out (B, n, D)]
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

FORMAT = "cogrl-onnx/1"
ACTIONS = ("stay", "+x", "-x", "+y", "-y")  # sim/state.py ACTION_VECTORS, one speed step

GRID, VEC, ADJ = "grid", "vec", "adj"
OBSERVATION = (GRID, VEC, ADJ)
STATE_IN, STATE_OUT = "h", "h_out"  # a recurrent policy's state, fed back at the next step
Q_VALUES, LOGITS, VALUES = "q_values", "logits", "values"


@dataclass(frozen=True)
class Graph:
    """What an exporter hands the worker: the torch module to trace (typed Any: this module is
    torch-free), its input and output names in order, the team size it fixes (None: any), and
    its recurrent state's width (None: none)."""

    module: Any
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    fixed_n: int | None = None
    state_dim: int | None = None
