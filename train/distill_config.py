"""Distillation's configuration (`DistillConfig`, learner defaults SPEC Part B 5.3) and the
committed teachers it defaults to. Each field's `help` metadata is its command-line help
(train/cli.py)."""

from __future__ import annotations

import dataclasses

import jaxgrid
from jaxgrid.missions import KIND_NAMES
from train.cli import config_field

# The CLI names of the teachers and the committed checkpoints they default to (SPEC Part B
# 5.1: the fine-tuned pickup and toggle experts were the paper's teachers; ours are all four
# fine-tuned from `all`, see checkpoints/README.md).
DEFAULT_TEACHERS = {
    "goto_goal": "checkpoints/goto_goal_ft",
    "goto_object": "checkpoints/goto_object_ft",
    "pickup": "checkpoints/pickup_ft",
    "toggle": "checkpoints/toggle_ft",
}
NUM_KINDS = len(KIND_NAMES)


def parse_kind_weights(items: list[str] | None, option: str = "--kind-weights") -> tuple[float, ...]:
    """["goto_goal=2", ...] -> one number per kind in `KIND_NAMES` order (1 where not given);
    `option` names the flag in errors."""
    weights = dict.fromkeys(KIND_NAMES, 1.0)
    for item in items or []:
        name, sep, value = item.partition("=")
        if name not in weights or not sep:
            raise ValueError(f"{option} expects KIND=X with KIND one of {', '.join(KIND_NAMES)}, got {item!r}")
        try:
            weights[name] = float(value)
        except ValueError:
            raise ValueError(f"{option} {item!r}: {value!r} is not a number") from None
    return tuple(weights.values())


@dataclasses.dataclass(frozen=True)
class DistillConfig:
    """One distillation run. Learner defaults: SPEC Part B 5.3; the rest are ours."""

    episodes: int = config_field(2000, "teacher episodes per subtask kind")
    num_envs: int = config_field(256, "envs per subtask kind run side by side (episodes are collected in chunks of this)")
    epochs: int = config_field(500, "learner epochs on the teacher data")
    batch_size: int = config_field(256, "minibatch size")
    lr: float = config_field(3e-3, "Adam learning rate of the first epoch")
    lr_decay: float = config_field(0.99, "learning-rate factor per epoch (PyTorch's ExponentialLR)")
    adam_eps: float = config_field(1e-8, "Adam epsilon")
    heldout: float = config_field(0.05, "fraction of episodes held out (keep-best is by held-out KL)")
    successful_only: bool = config_field(False, "keep only the teachers' successful episodes (the original's filter)")
    dagger_rounds: int = config_field(0, "DAgger rounds after the teacher-data training", aliases=("--rounds",))
    dagger_episodes: int | None = config_field(None, "learner episodes per kind and round (none: --episodes)")
    dagger_epochs: int | None = config_field(None, "epochs per DAgger round (none: --epochs)")
    eval_batch: int = config_field(4096, "samples per held-out evaluation batch")
    room_counts: tuple[int, ...] | None = config_field(
        None, "room counts, e.g. 1 or 2,3,4 (none: the subtask worlds' 2,3,4)", aliases=("--rooms",)
    )
    kind_weights: tuple[float, ...] = config_field(
        (1.0,) * NUM_KINDS, "KL weight of each subtask kind, e.g. goto_goal=2 (1 where not given)",
        items=lambda items: parse_kind_weights(items, "--kind-weights"), metavar="KIND=W",
    )  # fmt: skip
    # more distinct episodes of a kind, where a KL weight only repeats the same ones
    kind_episode_factors: tuple[float, ...] = config_field(
        (1.0,) * NUM_KINDS, "collect F times --episodes (and --dagger-episodes) episodes of KIND, e.g. goto_goal=3",
        items=lambda items: parse_kind_weights(items, "--kind-episode-factors"), metavar="KIND=F",
    )  # fmt: skip
    teacher_temperature: float = config_field(
        1.0, "train on the teachers' distributions at this temperature (< 1 sharpens them towards the greedy action)"
    )
    seed: int = config_field(42, "data, split and init seed")

    def __post_init__(self):
        for name in ("episodes", "num_envs", "epochs", "batch_size", "eval_batch"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("dagger_episodes", "dagger_epochs"):
            if getattr(self, name) is not None and getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.dagger_rounds < 0:
            raise ValueError(f"dagger_rounds must be >= 0, got {self.dagger_rounds}")
        if not 0.0 <= self.heldout < 1.0:
            raise ValueError(f"heldout must be in [0, 1), got {self.heldout}")
        if not 0.0 < self.lr_decay <= 1.0:
            raise ValueError(f"lr_decay must be in (0, 1], got {self.lr_decay}")
        if not self.teacher_temperature > 0:
            raise ValueError(f"teacher_temperature must be positive, got {self.teacher_temperature}")
        for name in ("kind_weights", "kind_episode_factors"):
            values = getattr(self, name)
            if len(values) != NUM_KINDS or not all(v > 0 for v in values):
                raise ValueError(f"{name} must be {NUM_KINDS} positive numbers ({', '.join(KIND_NAMES)}), got {values}")
        self.world()  # validates room_counts

    def world(self) -> jaxgrid.EnvParams:
        """The "all" world (a uniform subtask kind per episode, training semantics: `done`
        ends the episode), in which every episode is drawn and stepped."""
        overrides = {} if self.room_counts is None else {"room_counts": tuple(self.room_counts)}
        return jaxgrid.params_for_task("all", **overrides)

    def kind_episodes(self, episodes: int) -> tuple[int, ...]:
        """Episodes per kind (`KIND_NAMES` order) for a base count of `episodes` per kind."""
        return tuple(max(1, round(episodes * f)) for f in self.kind_episode_factors)

    def replace(self, **changes) -> DistillConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
