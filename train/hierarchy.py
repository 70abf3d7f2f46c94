"""The hierarchical loop (SPEC Part B 6.3, done properly): a planner's subtasks fed to an executor.

At episode start the scene text goes to the planner once. The plan's subtasks become the
executor's mission one by one (`jaxgrid.set_mission`); the executor's `done` (which costs a
step, as in the original) switches to the next subtask. When the plan runs out before the
goal, the planner is asked again with the *current* scene, at most `max_replans` times. The
episode ends on the goal or when the step budget (121 for the whole plan) is spent. The
executor's frame stack carries over between subtasks unless `reset_stack`.

Split between device and host:
- `segment` (jitted, one `lax.while_loop` over steps of all envs at once) plays every env
  until each has finished (goal, timeout) or run out of plan. The per-env plan is a padded
  (E, plan_width) array of mission ids with its length and the current subtask index.
- `run_hierarchical` (host) asks the planner for every env that ran out of plan, writes the
  new plans into the batch and calls `segment` again; since every env stops at its next
  plan end, there are at most `max_replans + 1` segments. Planning time and execution time
  are measured apart (compilation apart from both).

The planner is any object with `plan(scene_text) -> result` where `result.steps` is a tuple
of subtask strings or None (`planner.Planner`); the plan checker (`planner.verify.verify`) is
passed in, so this module depends on `jaxgrid` only. With `planner=None` the executor plays
the episode's own mission as a one-step plan without replanning: the end-to-end baseline,
equivalent to `train/evaluate.py` in training semantics (a `done` ends the episode unpaid).

Every episode comes back as an `EpisodeLog` (plans, subtask outcomes, reward, the action and
mission of every step for replay) and `attribute` names the first cause of each failure; both,
with `replay`, are `train/episode_log.py`.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import jaxgrid
from jaxgrid import wrappers as W
from jaxgrid.missions import KIND_NAMES, MISSION_KIND, MISSION_TO_ID, MISSIONS
from jaxgrid.scene import scene_from_state, scene_text
from train.episode_log import EpisodeLog, PlanRecord, SubtaskOutcome, attribute
from train.executors import Executor, stateful

# re-exported: the loop's callers read its results with these (train.episode_log is their home)
from train.episode_log import ATTRIBUTIONS, EXECUTOR, INVALID_PLAN, TIMEOUT_FAIL, replay  # noqa: F401

# Per-env status in the jitted loop.
RUNNING, GOAL, TIMEOUT, PLAN_OUT, NO_PLAN = range(5)
END_NAMES = {GOAL: "goal", TIMEOUT: "timeout", NO_PLAN: "plan_exhausted"}
PLAN_WIDTH = 16  # longest plan the executor is given (longer ones are cut; the verifier sees the whole plan)




@dataclass(frozen=True)
class LoopConfig:
    """max_replans: planner calls after the first one per episode. reset_stack: zero the
    executor's frame stack at every new subtask (the original carries it over)."""

    max_replans: int = 2
    reset_stack: bool = False
    plan_width: int = PLAN_WIDTH

    def __post_init__(self):
        if self.max_replans < 0:
            raise ValueError(f"max_replans must be >= 0, got {self.max_replans}")
        if self.plan_width < 1:
            raise ValueError(f"plan_width must be >= 1, got {self.plan_width}")


# --- the device loop ---------------------------------------------------------------------


@struct.dataclass
class Rollout:
    """E envs under the hierarchical loop (leading axis E everywhere).

    plan (E, P) int32 mission ids, plan_len (E,), k (E,) the current subtask index into plan,
    status (E,) one of RUNNING/GOAL/TIMEOUT/PLAN_OUT/NO_PLAN, reward (E,) float32,
    done_step (E, P) int32 the step count after subtask j's `done` (-1: none yet),
    done_success (E, P) bool whether that `done` completed subtask j, actions and missions
    (E, T) int32: the action taken at each step and the mission in effect (-1 = no step).
    """

    env: jaxgrid.EnvState
    obs: W.StackedObservation
    plan: jax.Array
    plan_len: jax.Array
    k: jax.Array
    status: jax.Array
    reward: jax.Array
    done_step: jax.Array
    done_success: jax.Array
    actions: jax.Array
    missions: jax.Array
    policy_carry: object = ()  # a stateful executor's memory (train/executors.py `stateful`), carried across subtasks


def select_rows(mask, new, old):
    """Per-env select over two pytrees with leading axis E."""
    return jax.tree.map(lambda a, b: jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b), new, old)


def init_rollout(states: jaxgrid.EnvState, obs: jaxgrid.Observation, max_steps: int, plan_width: int = PLAN_WIDTH,
                 policy_carry=(), frames: int = W.N_FRAMES) -> Rollout:  # fmt: skip
    """The batch before its first plan: every env waits for one (status PLAN_OUT); `frames`: the executor's stack."""
    n = states.step_count.shape[0]
    return Rollout(
        env=states,
        obs=jax.vmap(lambda o: W.stack_first(o, frames))(obs),
        plan=jnp.zeros((n, plan_width), jnp.int32),
        plan_len=jnp.zeros(n, jnp.int32),
        k=jnp.zeros(n, jnp.int32),
        status=jnp.full(n, PLAN_OUT, jnp.int32),
        reward=jnp.zeros(n, jnp.float32),
        done_step=jnp.full((n, plan_width), -1, jnp.int32),
        done_success=jnp.zeros((n, plan_width), bool),
        actions=jnp.full((n, max_steps), -1, jnp.int32),
        missions=jnp.full((n, max_steps), -1, jnp.int32),
        policy_carry=policy_carry,
    )


@functools.lru_cache(maxsize=None)
def _assign_fn(env_params: jaxgrid.EnvParams, reset_stack: bool):
    set_mission = jax.vmap(jaxgrid.set_mission, in_axes=(0, 0, None))

    @jax.jit
    def assign(ro: Rollout, mask, plan, plan_len, status):
        """Give the envs in `mask` a new plan (subtask 0 becomes their mission) and status."""
        env, obs = set_mission(ro.env, plan[:, 0], env_params)
        stacked = ro.obs.replace(mission=obs.mission, mission_id=obs.mission_id)
        if reset_stack:
            stacked = jax.vmap(lambda o: W.stack_first(o, ro.obs.frames))(obs)
        fresh = mask & (plan_len > 0)
        new = ro.replace(
            env=select_rows(fresh, env, ro.env),
            obs=select_rows(fresh, stacked, ro.obs),
            plan=jnp.where(mask[:, None], plan, ro.plan),
            plan_len=jnp.where(mask, plan_len, ro.plan_len),
            k=jnp.where(mask, 0, ro.k),
            status=jnp.where(mask, status, ro.status),
            done_step=jnp.where(mask[:, None], -1, ro.done_step),
            done_success=jnp.where(mask[:, None], False, ro.done_success),
        )
        return new

    return assign


@functools.lru_cache(maxsize=None)
def _segment_fn(policy, env_params: jaxgrid.EnvParams, reset_stack: bool):
    step = jax.vmap(jaxgrid.step, in_axes=(None, 0, 0, None))
    set_mission = jax.vmap(jaxgrid.set_mission, in_axes=(0, 0, None))
    push = jax.vmap(W.stack_push)
    act = stateful(policy)[1]

    def segment(policy_params, ro: Rollout, key):
        n = ro.k.shape[0]
        rows = jnp.arange(n)
        t_max = ro.actions.shape[1]

        def body(carry):
            ro, key = carry
            key, k_act = jax.random.split(key)
            active = ro.status == RUNNING
            action, carry = act(policy_params, ro.env, ro.obs, k_act, ro.policy_carry)
            action = action.astype(jnp.int32)
            t = jnp.where(active, ro.env.step_count, t_max)  # out of range: the write is dropped
            actions = ro.actions.at[rows, t].set(action, mode="drop")
            missions = ro.missions.at[rows, t].set(ro.env.mission_id, mode="drop")

            env, obs, r, _, truncated, info = step(None, ro.env, action, env_params)
            goal = info["reached_goal"]
            ended = goal | truncated
            done = active & info["done_action"]
            slot = jnp.where(done, ro.k, ro.plan.shape[1])
            done_step = ro.done_step.at[rows, slot].set(env.step_count, mode="drop")
            done_success = ro.done_success.at[rows, slot].set(info["subtask_success"], mode="drop")

            switch = done & ~ended
            k = ro.k + switch.astype(jnp.int32)
            has_next = switch & (k < ro.plan_len)
            next_mission = jnp.take_along_axis(ro.plan, jnp.clip(k, 0, ro.plan.shape[1] - 1)[:, None], axis=1)[:, 0]
            env2, obs2 = set_mission(env, next_mission, env_params)
            env, obs = select_rows(has_next, env2, env), select_rows(has_next, obs2, obs)
            stacked = push(ro.obs, obs, has_next & reset_stack)

            status = jnp.select([goal, truncated, switch & ~has_next], [GOAL, TIMEOUT, PLAN_OUT], RUNNING)
            new = ro.replace(
                env=select_rows(active, env, ro.env),
                obs=select_rows(active, stacked, ro.obs),
                k=jnp.where(active, k, ro.k),
                status=jnp.where(active, status, ro.status),
                reward=ro.reward + jnp.where(active, r, 0.0),
                done_step=done_step,
                done_success=done_success,
                actions=actions,
                missions=missions,
                policy_carry=select_rows(active, carry, ro.policy_carry),
            )
            return new, key

        ro, _ = jax.lax.while_loop(lambda c: jnp.any(c[0].status == RUNNING), body, (ro, key))
        return ro

    return jax.jit(segment)


_COMPILED: dict = {}


def _compiled(segment, policy_params, ro: Rollout, key):
    """The segment compiled ahead of time for these argument shapes (so compilation is timed apart),
    memoised: executors that share a policy function (two checkpoints of one network) compile once."""
    spec = jax.tree.map(lambda a: (a.shape, str(a.dtype)), (policy_params, ro, key))
    cache_key = (segment, jax.tree.structure(spec), tuple(jax.tree.leaves(spec)))
    if cache_key not in _COMPILED:
        _COMPILED[cache_key] = segment.lower(policy_params, ro, key).compile()
    return _COMPILED[cache_key]



def _kind(mission: int) -> str:
    return KIND_NAMES[int(MISSION_KIND[mission])]


def _plan_outcomes(ro, i: int, plan_index: int) -> list[SubtaskOutcome]:
    """Outcomes of env i's current plan, read from a fetched Rollout."""
    out = []
    k, status = int(ro.k[i]), int(ro.status[i])
    for j in range(int(ro.plan_len[i])):
        mission = int(ro.plan[i, j])
        if j < k or (j == k and ro.done_step[i, j] >= 0):
            outcome = "done" if ro.done_success[i, j] else "failed"
            out.append(SubtaskOutcome(plan_index, j, MISSIONS[mission], _kind(mission), outcome, int(ro.done_step[i, j])))
            if j == k and status in (GOAL, TIMEOUT):  # the budget ran out on this done step
                out.append(SubtaskOutcome(plan_index, j, MISSIONS[mission], _kind(mission), END_NAMES[status],
                                          int(ro.env.step_count[i])))  # fmt: skip
        elif j == k and status in (GOAL, TIMEOUT):
            out.append(SubtaskOutcome(plan_index, j, MISSIONS[mission], _kind(mission), END_NAMES[status],
                                      int(ro.env.step_count[i])))  # fmt: skip
    return out


def executable_prefix(steps) -> list[int]:
    """Mission ids of the plan's steps up to the first one the executor does not know."""
    ids = []
    for step in steps:
        if step not in MISSION_TO_ID:
            break
        ids.append(MISSION_TO_ID[step])
    return ids


def _one(tree, i: int):
    return jax.tree.map(lambda a: a[i], tree)


def plan_one(planner, verify, state, mission: str, round_: int, memo: dict | None) -> PlanRecord:
    """Ask `planner` about one env's current state (host); check the plan with `verify`."""
    truth = dataclasses.replace(scene_from_state(state), mission=mission)
    text = scene_text(truth)
    start = time.perf_counter()
    result = memo.get(text) if memo is not None else None
    hit = result is not None
    if result is None:
        try:
            result = planner.plan(text)
        except Exception as err:  # a planner that breaks is a failed plan for this episode, never a crashed run
            return PlanRecord(round=round_, scene_text=text, steps=None, path="failed", latency_s=0.0,
                              wall_s=time.perf_counter() - start, cached=False, valid=False, valid_true=False,
                              reason="planner error", error=f"{type(err).__name__}: {err}")  # fmt: skip
        if memo is not None:
            memo[text] = result
    wall = 0.0 if hit else time.perf_counter() - start
    steps = tuple(result.steps) if result.steps is not None else None
    valid = valid_true = False
    reason = getattr(result, "error", None) or ("no plan" if steps is None else None)
    if steps is not None:
        valid = bool(verify(steps, text).ok)
        true_check = verify(steps, truth)
        valid_true = bool(true_check.ok)
        reason = None if valid_true else true_check.message()
    return PlanRecord(
        round=round_, scene_text=text, steps=steps, path=result.path, latency_s=float(result.latency_s), wall_s=wall,
        cached=bool(getattr(result, "cached", False)) or hit, valid=valid, valid_true=valid_true, reason=reason,
        error=getattr(result, "error", None),
    )  # fmt: skip


@dataclass
class RunTiming:
    """Where a `run_hierarchical` call spent its time, planning and execution apart."""

    plan_wall_s: float = 0.0  # host time in planner calls (this run)
    plan_latency_s: float = 0.0  # sum of the plans' own latencies (cached plans included)
    exec_s: float = 0.0  # jitted segments, compilation excluded
    compile_s: float = 0.0
    segments: int = 0
    planner_calls: int = 0


def _next_steps(planner, verify, host, i: int, log: EpisodeLog, mission: str, rounds, max_replans: int,
                memo: dict | None, timing: RunTiming) -> tuple[str, ...] | None:
    """Env i's next plan (host): the planner asked about its current state until a plan comes back
    or `rounds[i]` passes `max_replans` (then None); the episode's own `mission` as a one-step plan
    when `planner` is None. Counts the rounds in `rounds`, logs the calls in `log` and `timing`."""
    steps = None
    while steps is None and rounds[i] <= max_replans:
        rounds[i] += 1
        if planner is None:
            return (mission,)
        record = plan_one(planner, verify, _one(host.env, i), mission, int(rounds[i] - 1), memo)
        timing.planner_calls += 1
        timing.plan_wall_s += record.wall_s
        timing.plan_latency_s += record.latency_s
        log.plans.append(record)
        steps = record.steps or None
    return steps


def _finish_logs(host: Rollout, logs: list[EpisodeLog]) -> None:
    """Fill in each log from the fetched final Rollout: last outcomes, reward, steps, end, the per-step
    actions and missions, and the failure attribution."""
    for i, log in enumerate(logs):
        st = int(host.status[i])
        if st in (GOAL, TIMEOUT):
            log.subtasks += _plan_outcomes(host, i, max(len(log.plans) - 1, 0))
        log.reward = float(host.reward[i])
        log.steps = int(host.env.step_count[i])
        log.end = END_NAMES[st]
        taken = np.asarray(host.actions[i])
        log.actions = taken[taken >= 0].tolist()
        log.missions = np.asarray(host.missions[i])[taken >= 0].tolist()
        log.attribution, log.failed_subtask, log.failed_kind = attribute(log)


def run_hierarchical(
    executor: Executor,
    planner,
    verify,
    env_params: jaxgrid.EnvParams,
    layouts,
    key: jax.Array,
    config: LoopConfig = LoopConfig(),
    memo: dict | None = None,
) -> tuple[list[EpisodeLog], RunTiming]:
    """Play every layout's episode under the hierarchical loop; return the logs and timings.

    env_params: the layouts' world; its `hierarchical` flag is switched on here, so `done`
    hands control back instead of ending the episode. layouts: (states, first obs) with a
    leading axis E. planner: `plan(text) -> result` (None: the end-to-end baseline, see the
    module doc). verify: `planner.verify.verify`. memo: scene text -> planner result, shared
    between runs on the same episodes (each first plan is then made once per planner).
    """
    states, obs = layouts
    n = int(states.step_count.shape[0])
    params = env_params.replace(hierarchical=True)
    end_to_end = planner is None
    max_replans = 0 if end_to_end else config.max_replans
    missions = np.asarray(jax.device_get(states.mission_id))
    ro = init_rollout(states, obs, params.max_steps, config.plan_width, stateful(executor.policy)[0](states),
                      executor.frames)  # fmt: skip
    assign = _assign_fn(params, config.reset_stack)
    segment = _segment_fn(executor.policy, params, config.reset_stack)
    compiled = None
    logs = [EpisodeLog(episode=i, reward=0.0, steps=0, end="") for i in range(n)]
    rounds = np.zeros(n, np.int64)
    timing = RunTiming()
    while True:
        host = jax.device_get(ro)
        waiting = np.nonzero(host.status == PLAN_OUT)[0]
        plan = np.zeros((n, config.plan_width), np.int32)
        plan_len = np.zeros(n, np.int32)
        status = np.asarray(host.status).copy()
        for i in waiting:
            if logs[i].plans or end_to_end and rounds[i]:
                logs[i].subtasks += _plan_outcomes(host, i, len(logs[i].plans) - 1 if logs[i].plans else 0)
            mission = MISSIONS[missions[i]]
            steps = _next_steps(planner, verify, host, i, logs[i], mission, rounds, max_replans, memo, timing)
            if steps is None:
                status[i] = NO_PLAN
                continue
            ids = executable_prefix(steps)[: config.plan_width]
            plan[i, : len(ids)] = ids
            plan_len[i] = len(ids)
            status[i] = RUNNING
        if len(waiting):
            mask = np.zeros(n, bool)
            mask[waiting] = True
            ro = assign(ro, jnp.asarray(mask), jnp.asarray(plan), jnp.asarray(plan_len), jnp.asarray(status))
        if not np.any(status == RUNNING):
            break
        key, k_seg = jax.random.split(key)
        if compiled is None:
            start = time.perf_counter()
            compiled = _compiled(segment, executor.params, ro, k_seg)
            timing.compile_s += time.perf_counter() - start
        start = time.perf_counter()
        ro = jax.block_until_ready(compiled(executor.params, ro, k_seg))
        timing.exec_s += time.perf_counter() - start
        timing.segments += 1
    _finish_logs(jax.device_get(ro), logs)
    return logs, timing
