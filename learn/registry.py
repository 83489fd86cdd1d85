"""The algorithm and hyperparameter base (A, Lambda) of the paper's memory module.

Each algorithm registers one object (learn.algorithm.Algorithm, built in its package's
`__init__`): the pydantic model of its hyperparameters (type, bounds, default and a docstring per
field), its capabilities, and its trainer and exporter. This module imports no torch, so the API
reads it without torch. The search space that cognitive control and Optuna explore is derived
from the same fields, so the limits live once.
"""

from __future__ import annotations

from typing import Any

from pydantic import ValidationError

from learn import crl_cbam, maddpg, r_maddpg, transfer
from learn.algorithm import Algorithm, Capabilities, search_space
from learn.params import Hyperparameters

__all__ = [
    "ALGORITHMS",
    "Algorithm",
    "Capabilities",
    "Hyperparameters",
    "get",
    "parse",
    "search_space",
]

ALGORITHMS: dict[str, Algorithm] = {}


def register(algorithm: Algorithm) -> Algorithm:
    ALGORITHMS[algorithm.name] = algorithm
    return algorithm


# One line per algorithm: a new one is its folder in learn/ and its line here.
register(crl_cbam.ALGORITHM)
register(maddpg.ALGORITHM)
register(r_maddpg.ALGORITHM)
register(transfer.ALGORITHM)


def get(name: str) -> Algorithm:
    if name not in ALGORITHMS:
        raise KeyError(name)
    return ALGORITHMS[name]


class InvalidRun(ValueError):
    """A run that fails the same way however often it is tried: hyperparameters that do not
    parse, a starting policy that does not fit. Workers fail it at once instead of retrying."""


def parse(name: str, hyperparameters: dict[str, Any] | None) -> Hyperparameters:
    """Validate a user's (possibly partial) hyperparameters; pydantic names the field at fault."""
    return get(name).params(**(hyperparameters or {}))


def parse_for_run(name: str, hyperparameters: dict[str, Any] | None) -> Hyperparameters:
    """`parse` for a run about to train: a field at fault is an InvalidRun."""
    try:
        return parse(name, hyperparameters)
    except ValidationError as exc:
        raise InvalidRun(f"the hyperparameters of {name} do not parse: {exc}") from exc
