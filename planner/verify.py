"""Check a plan against a scene: every step's preconditions, then the mission.

Used to score LLM plans, to back-prompt the model with the first failure, and to
attribute an episode's failure to the planner or the executor. The rules live in
`planner.abstract` (shared with the symbolic planner).
"""

from __future__ import annotations

from dataclasses import dataclass

from jaxgrid.scene import Scene

from planner.abstract import Reason, apply, initial_state, world_of
from planner.scene_io import parse_scene

__all__ = ["Reason", "VerifyResult", "verify", "explain"]


@dataclass(frozen=True)
class VerifyResult:
    """ok, or the first failing step (1-based; None for whole-plan failures) and the reason."""

    ok: bool
    failed_step: int | None = None
    reason: Reason | None = None
    step: str | None = None

    def message(self) -> str:
        """One line a person (or a model being back-prompted) can act on."""
        if self.ok:
            return "the plan is valid"
        return explain(self.reason, self.failed_step, self.step)


_EXPLAIN = {
    Reason.EMPTY_PLAN: "the plan has no steps",
    Reason.UNKNOWN_SUBTASK: "is not an available instruction",
    Reason.NO_SUCH_OBJECT: "names an object that is not in the scene",
    Reason.NOT_REVEALED: "names a key that is still inside its box: toggle the box first",
    Reason.OBJECT_GONE: "names an object that is no longer there (used up, opened or picked up)",
    Reason.OBJECT_CARRIED: "names the object the robot is holding",
    Reason.UNREACHABLE: "names an object in a room behind a locked door",
    Reason.HANDS_FULL: "picks something up while the robot already holds an object",
    Reason.LOCKED_WITHOUT_KEY: "toggles a locked door without holding the key of its colour",
    Reason.STEP_AFTER_GOAL: "comes after the robot has reached the goal",
    Reason.MISSION_NOT_ACHIEVED: "ends the plan, but the last step must be the mission",
}


def explain(reason: Reason, failed_step: int | None, step: str | None) -> str:
    text = _EXPLAIN[reason]
    if failed_step is None or step is None:
        return text
    return f"step {failed_step} ({step}) {text}"


def verify(plan, scene: Scene | str) -> VerifyResult:
    """Validity of `plan` (a sequence of subtask strings) in `scene` (structured, or its text).

    A valid plan executes every step with its preconditions met and ends with the
    scene's mission. Hidden box contents come from `scene.box_contents`, or follow the
    generator's rule when unknown (see `planner.abstract.possible_contents`).
    """
    if isinstance(scene, str):
        scene = parse_scene(scene)
    steps = tuple(plan)
    if not steps:
        return VerifyResult(False, None, Reason.EMPTY_PLAN)
    world = world_of(scene)
    state = initial_state(world)
    for number, step in enumerate(steps, 1):
        nxt = apply(world, state, step)
        if isinstance(nxt, Reason):
            return VerifyResult(False, number, nxt, step)
        state = nxt
    if steps[-1] != scene.mission:
        return VerifyResult(False, len(steps), Reason.MISSION_NOT_ACHIEVED, steps[-1])
    return VerifyResult(True)
