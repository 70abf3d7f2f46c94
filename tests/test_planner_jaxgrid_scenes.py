"""On scenes from jaxgrid's own generator: the text round-trips, and every scene has a valid symbolic plan.

The planner reads only the text, so it must agree with the hidden truth: the plan made
under the generator's box rule must be valid against the real box contents.
"""

import pytest

jax = pytest.importorskip("jax")
jaxgrid = pytest.importorskip("jaxgrid")

from jaxgrid.scene import scene_from_state, scene_text  # noqa: E402
from planner.scene_io import parse_scene  # noqa: E402
from planner.symbolic import shortest_plan  # noqa: E402
from planner.verify import verify  # noqa: E402


def generated_scenes(params, n, seed):
    from jaxgrid_layouts import generated, take  # the generator tests' compile for the same params

    states = generated(params, seed, n)
    return [scene_from_state(take(states, i)) for i in range(n)]


@pytest.mark.parametrize(
    "task, overrides",
    [("complex", {}), ("all", {"room_counts": (1, 2, 3, 4), "all_doors_open": False})],
)
def test_generated_scenes_round_trip_and_are_solvable(task, overrides):
    params = jaxgrid.params_for_task(task, **overrides)
    scenes = generated_scenes(params, 120, seed=7)
    lengths = []
    for truth in scenes:
        text = scene_text(truth)
        parsed = parse_scene(text.lower())
        assert scene_text(parsed) == text
        assert (parsed.rooms, parsed.doors, parsed.objects, parsed.agent_room, parsed.mission) == (
            truth.rooms, truth.doors, truth.objects, truth.agent_room, truth.mission,
        )
        plan = shortest_plan(parsed)
        assert plan is not None, text
        assert verify(plan, truth).ok, (text, plan, verify(plan, truth))
        assert plan == shortest_plan(truth)
        lengths.append(len(plan))
    if task == "complex":
        assert max(lengths) >= 3  # locked doors and boxed keys do occur
