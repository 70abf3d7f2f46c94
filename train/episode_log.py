"""What the hierarchical loop records of an episode, why a failed one failed, and its replay.

An `EpisodeLog` holds an episode's planner calls (`PlanRecord`), what became of every subtask
handed to the executor (`SubtaskOutcome`), its reward and the action and mission of every step.
`attribute` names the first cause of a failure (one of `ATTRIBUTIONS`); `replay` re-plays a
logged episode step by step from its first state (the world is deterministic). The loop that
fills these records is `train/hierarchy.py`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import jax

import jaxgrid
from jaxgrid.constants import DONE

# Failure attribution categories, in the order a failed episode is checked.
INVALID_PLAN, WRONG_PLAN, EXECUTOR, TIMEOUT_FAIL, UNATTRIBUTED = (
    "invalid_plan", "valid_but_wrong_plan", "executor_failure", "timeout", "unattributed",
)  # fmt: skip
ATTRIBUTIONS = (INVALID_PLAN, WRONG_PLAN, EXECUTOR, TIMEOUT_FAIL, UNATTRIBUTED)


@dataclass
class PlanRecord:
    """One planner call: the scene it saw, what came back, and the checks.

    valid: the plan passes the verifier on the scene *text* the planner read; valid_true: it
    passes on the true scene (hidden box contents and the held object known); reason: why it
    does not (the verifier's message), or the planner's error when there is no plan.
    latency_s: the planner's own time for the plan (recorded when it was made, also for a
    cached plan); wall_s: the time this call took in this run (~0 for a cache or memo hit).
    """

    round: int
    scene_text: str
    steps: tuple[str, ...] | None
    path: str
    latency_s: float
    wall_s: float
    cached: bool
    valid: bool
    valid_true: bool
    reason: str | None = None
    error: str | None = None


@dataclass
class SubtaskOutcome:
    """What became of one subtask handed to the executor.

    outcome: "done" (its `done` completed it), "failed" (`done` without completing it),
    "goal" (the episode reached the goal during it), "timeout" (the budget ran out during it).
    step: the step count when it ended.
    """

    plan: int
    index: int
    subtask: str
    kind: str
    outcome: str
    step: int


@dataclass
class EpisodeLog:
    """One episode under the loop: its plans and subtask outcomes in order, reward, step count and
    end ("goal", "timeout", "plan_exhausted"), the action and mission of every step (for `replay`)
    and, when it failed, `attribute`'s verdict."""

    episode: int
    reward: float
    steps: int
    end: str
    plans: list[PlanRecord] = field(default_factory=list)
    subtasks: list[SubtaskOutcome] = field(default_factory=list)
    actions: list[int] = field(default_factory=list)
    missions: list[int] = field(default_factory=list)
    attribution: str | None = None
    failed_subtask: int | None = None  # 1-based position in the episode's sequence of subtasks
    failed_kind: str | None = None

    @property
    def success(self) -> bool:
        return self.reward > 0

    def record(self) -> dict:
        """JSON-ready summary (without the per-step arrays)."""
        out = dataclasses.asdict(self)
        out.pop("actions")
        out.pop("missions")
        for plan in out["plans"]:
            plan["steps"] = list(plan["steps"]) if plan["steps"] is not None else None
        out["success"] = self.success
        return out


def attribute(log: EpisodeLog) -> tuple[str | None, int | None, str | None]:
    """(category, subtask number, subtask kind) of the first fault of a failed episode; Nones on success.

    Walked in episode order. A plan that does not reach the goal on the true scene is the
    planner's fault: a valid-but-wrong plan when it passes the verifier on the text the planner
    read (the text cannot show box contents or the held object), an invalid plan otherwise (no
    plan at all counts as one). For a plan that is valid on the true scene, the first of its
    subtasks that ended with an unsuccessful `done` is an executor failure, and the subtask the
    budget ran out on is a timeout. Planner-free episodes have no plans: only the executor counts.
    """
    if log.success:
        return None, None, None
    number = 0
    plan_indices = range(len(log.plans)) if log.plans else [None]
    for p in plan_indices:
        if p is not None:
            plan = log.plans[p]
            if plan.steps is None or not plan.valid_true:
                return (WRONG_PLAN if plan.valid else INVALID_PLAN), None, None
        for outcome in log.subtasks:
            if outcome.plan != (p if p is not None else 0):
                continue
            number += 1
            if outcome.outcome == "failed":
                return EXECUTOR, number, outcome.kind
            if outcome.outcome == "timeout":
                return TIMEOUT_FAIL, number, outcome.kind
    return UNATTRIBUTED, None, None


def replay(state: jaxgrid.EnvState, log: EpisodeLog, env_params: jaxgrid.EnvParams):
    """Yield (state, action, reward) after every step of a logged episode, from its first state
    (one env); the first item is (state, None, None). The world is deterministic, so the logged
    actions and missions reproduce the episode exactly."""
    params = env_params.replace(hierarchical=True)
    step = jax.jit(jaxgrid.step, static_argnums=3)
    set_mission = jax.jit(jaxgrid.set_mission, static_argnums=2)
    yield state, None, None
    previous = DONE  # the loop hands over a subtask before the first step and after every `done`
    for action, mission in zip(log.actions, log.missions):
        if previous == DONE:
            state, _ = set_mission(state, mission, params)
        state, _, reward, _, _, _ = step(None, state, action, params)
        previous = action
        yield state, action, float(reward)
