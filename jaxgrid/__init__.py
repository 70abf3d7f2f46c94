"""jaxgrid: the paper's multi-room MiniGrid world in pure JAX."""

from jaxgrid.checked import checked
from jaxgrid.constants import ACTION_NAMES, COLOURS, NUM_ACTIONS, OBJECT_NAMES
from jaxgrid.env import reset, set_mission, step
from jaxgrid.generator import generate
from jaxgrid.missions import MISSION_TOKENS, MISSIONS, NUM_MISSIONS, detokenize, mission_id, tokenize
from jaxgrid.observation import observe
from jaxgrid.params import TASKS, EnvParams, params_for_task
from jaxgrid.registry import make, registered_environments
from jaxgrid.scene import Door, Scene, describe, scene_from_state, scene_text
from jaxgrid.state import EnvState, Observation

__all__ = [
    "ACTION_NAMES", "COLOURS", "NUM_ACTIONS", "OBJECT_NAMES", "MISSIONS", "MISSION_TOKENS", "NUM_MISSIONS", "TASKS",
    "Door", "EnvParams", "EnvState", "Observation", "Scene",
    "checked", "describe", "detokenize", "generate", "make", "mission_id", "observe", "params_for_task", "registered_environments",
    "reset", "scene_from_state", "scene_text", "set_mission", "step", "tokenize",
]
