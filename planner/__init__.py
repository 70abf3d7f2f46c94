"""Scene text -> plan: a symbolic planner, a plan verifier and LLM backends (SPEC A4).

The input of every planner is the scene text of SPEC Part B 2 (as the original LLM
stage received it); plans are tuples of subtask strings from `jaxgrid.missions.MISSIONS`.
"""

from planner.base import Planner, PlanResult, PlanError, ScriptedPlanner, parse_plan
from planner.decoding import DecodeConfig
from planner.scene_io import canonical_text, parse_scene
from planner.symbolic import SymbolicPlanner, shortest_plan
from planner.verify import Reason, VerifyResult, verify

__all__ = [
    "DecodeConfig",
    "Planner",
    "PlanResult",
    "PlanError",
    "ScriptedPlanner",
    "parse_plan",
    "parse_scene",
    "canonical_text",
    "SymbolicPlanner",
    "shortest_plan",
    "Reason",
    "VerifyResult",
    "verify",
]
