"""The NumPy simulator: a batched world for formation control and group containment.

It imports nothing from app/ or worker/.
"""

from sim.evaluation import EvaluationResult, Policy, evaluate
from sim.kernels import set_threads
from sim.observation import Obs, observe
from sim.spec import PRESETS, ScenarioSpec, SpecError, preset
from sim.state import N_ACTIONS, State
from sim.world import Step, World

__all__ = [
    "EvaluationResult",
    "N_ACTIONS",
    "Obs",
    "PRESETS",
    "Policy",
    "ScenarioSpec",
    "SpecError",
    "State",
    "Step",
    "World",
    "evaluate",
    "observe",
    "preset",
    "set_threads",
]
