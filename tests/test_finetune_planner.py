"""finetune_planner.py, planner_data.py: batches score the plan tokens, the prompt is the backend's, bad input refused.

The model-free parts run everywhere; the tokenizer tests skip without llama-cpp-python or the embedded model.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from train import finetune_planner as ft
from train import planner_data
from planner_llama_helpers import embedded_model_or_skip


def test_pad_batch_scores_only_the_answer_tokens_at_the_positions_that_predict_them():
    a = planner_data.Encoded(prompt=(5, 6, 7), answer=(8, 9, 2), steps=1)
    b = planner_data.Encoded(prompt=tuple(range(10, 50)), answer=tuple(range(60, 80)), steps=3)
    batch = planner_data.pad_batch([a, b], batch_size=3)
    assert batch["tokens"].shape == (3, 64) and batch["where"].shape == (3, 32)  # 60 -> 64, 20 -> 32
    for row, e in enumerate((a, b)):
        n = len(e.answer)
        seq = batch["tokens"][row]
        # the logits at where[i] predict target[i], which is the token right after it
        np.testing.assert_array_equal(seq[batch["where"][row, :n] + 1], e.answer)
        np.testing.assert_array_equal(batch["target"][row, :n], e.answer)
        assert batch["mask"][row, :n].all() and not batch["mask"][row, n:].any()
        assert (seq[len(e.prompt) + n :] == 0).all()
    assert not batch["mask"][2].any()  # the filler row of a short batch counts for nothing


def test_length_sorted_keeps_every_example_once_and_groups_similar_lengths():
    lengths = np.random.default_rng(0).integers(50, 250, 100)
    batches = planner_data.epoch_batches(100, 8, seed=3, epoch=0)
    sorted_batches = planner_data.length_sorted(batches, lengths, 8)
    assert sorted(np.concatenate(sorted_batches)) == list(range(100))
    spread = lambda bs: np.mean([np.ptp(lengths[b]) for b in bs])  # noqa: E731
    assert spread(sorted_batches) < spread(batches) / 3
    assert [b.tolist() for b in planner_data.epoch_batches(100, 8, 3, 0)] == [b.tolist() for b in batches]  # a function of the seed
    assert planner_data.epoch_batches(100, 8, 3, 1)[0].tolist() != batches[0].tolist()  # each epoch reshuffles


def test_config_refuses_bad_values():
    with pytest.raises(ValueError, match="targets"):
        ft.FinetuneConfig(lora_targets="q,proj")
    with pytest.raises(ValueError, match="benchmark"):
        ft.FinetuneConfig(seed=0)
    with pytest.raises(ValueError, match="one_step_share"):
        ft.FinetuneConfig(one_step_share=1.5)
    with pytest.raises(ValueError, match="main_p_locked"):
        ft.FinetuneConfig(main_p_locked=-0.1)
    with pytest.raises(ValueError, match="clutter_share"):
        ft.FinetuneConfig(clutter_share=2.0)
    with pytest.raises(ValueError, match="long_share"):
        ft.FinetuneConfig(long_share=1.5)
    with pytest.raises(ValueError, match="answer_format"):
        ft.FinetuneConfig(answer_format="essay")
    with pytest.raises(ValueError, match="scene_format"):
        ft.FinetuneConfig(scene_format="doors")
    for rooms in ("4,4", "1,4", "three", ""):
        with pytest.raises(ValueError, match="main_rooms"):
            ft.FinetuneConfig(main_rooms=rooms)
    assert ft.FinetuneConfig(main_rooms="4,3").main_room_counts == (4, 3)
    assert ft.FinetuneConfig(examples=20, batch_size=8, epochs=2).steps == 6


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--lora-targets", "q,nope"], "targets"),
        (["--seed", "0"], "benchmark"),
        (["--answer-format", "essay"], "answer_format"),
        (["--scene-format", "doors"], "scene_format"),
        (["--main-rooms", "5"], "main_rooms"),
        (["--steps", "0"], "--steps"),
        (["--base", "/nonexistent.gguf"], "does not exist"),
    ],
)
def test_cli_errors_are_one_line_and_exit_2(argv, message, tmp_path, capsys):
    assert ft.main(argv + ["--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_cli_resume_without_a_run_exits_2(tmp_path, capsys):
    assert ft.main(["--out", str(tmp_path / "none"), "--resume"]) == 2
    assert capsys.readouterr().err.startswith("error: ")


def test_training_prompt_is_the_backends_compact_prompt():
    path = embedded_model_or_skip()
    from planner import gguf_model as gm
    from planner.llama import chat_tokens
    from planner.paper import paper_scenes
    from planner.prompt import COMPACT_SYSTEM, compact_messages
    from planner.reach import format_answer
    from planner.scene_io import parse_scene

    tok = gm.tokenizer(path)
    scene = paper_scenes()[12]
    e = planner_data.encode(tok, scene.text, scene.expected)
    assert list(e.prompt) == chat_tokens(tok, compact_messages(scene.text))
    text = tok.detokenize(list(e.prompt), special=True).decode()
    assert text.startswith(f"<|im_start|>system\n{COMPACT_SYSTEM}<|im_end|>") and text.endswith("<|im_start|>assistant\n")
    assert "mission: go to goal" in text  # the scene as the model sees it: lower-cased
    assert e.answer[-1] == tok.token_eos() and e.steps == len(scene.expected)
    assert tok.detokenize(list(e.answer[:-1])).decode() == "\n".join(f"{i}. {s}" for i, s in enumerate(scene.expected, 1))
    reach = planner_data.encode(tok, scene.text, scene.expected, answer_format="reach")
    assert reach.prompt == e.prompt and reach.answer[-1] == tok.token_eos()
    assert tok.detokenize(list(reach.answer[:-1])).decode() == format_answer(parse_scene(scene.text), scene.expected, "reach")
    rooms = planner_data.encode(tok, scene.text, scene.expected, scene_format="doors_by_room")
    assert list(rooms.prompt) == chat_tokens(tok, compact_messages(scene.text, "doors_by_room")) != list(e.prompt)
    assert rooms.answer == e.answer


@pytest.mark.slow  # compiles the generator for two worlds (~45 s on 2 busy cores)
def test_labelled_scenes_have_the_shares_and_skip_excluded_texts(monkeypatch):
    from planner.scene_io import canonical_text, parse_scene
    from planner.symbolic import shortest_plan

    monkeypatch.setattr(planner_data, "GENERATOR_BATCH", 256)
    first = planner_data.labelled_scenes(20, seed=5, one_step_share=0.25, all_kinds_share=0.5, exclude=set())
    assert len(first) == 20 and len({canonical_text(t) for t, _ in first}) == 20
    assert sum(len(p) == 1 for _, p in first) == 4  # round(10 * 0.25) per world (Python rounds 2.5 to 2)
    assert all(shortest_plan(parse_scene(t)) == p for t, p in first[:5])
    exclude = {canonical_text(t) for t, _ in first[:10]}
    again = planner_data.labelled_scenes(20, seed=5, one_step_share=0.25, all_kinds_share=0.5, exclude=exclude)
    assert not {canonical_text(t) for t, _ in again} & {canonical_text(t) for t, _ in first[:10]}


@settings(max_examples=60, deadline=None)
@given(index=st.integers(0, 14), seed=st.integers(0, 2**32 - 1))
def test_clutter_adds_distractors_that_open_nothing_and_change_no_plan(index, seed):
    from jaxgrid.scene import scene_text
    from planner.paper import paper_scenes
    from planner.scene_io import parse_scene
    from planner.symbolic import shortest_plan

    scene = parse_scene(paper_scenes()[index].text)
    cluttered = planner_data.with_clutter(scene, np.random.default_rng(seed))
    added = []
    for room in scene.rooms:
        before, after = list(scene.objects.get(room, ())), list(cluttered.objects[room])
        kept = iter(after)
        assert all(item in kept for item in before)  # every object stays, in its order
        added += [item for item in after if item not in before]
    assert 1 <= len(added) <= planner_data.CLUTTER_MAX
    everything = [item for items in cluttered.objects.values() for item in items]
    assert len(set(everything)) == len(everything)  # (type, colour) stays unique
    door_colours = {d.colour for d in scene.doors} | {i.split()[0] for i in everything if i.endswith(" door")}
    assert not {i for i in added if not i.endswith(" ball") and i.split()[0] in door_colours}
    assert (cluttered.rooms, cluttered.doors, cluttered.agent_room, cluttered.mission) == (
        scene.rooms, scene.doors, scene.agent_room, scene.mission)  # fmt: skip
    assert shortest_plan(cluttered) == shortest_plan(scene)
    assert parse_scene(scene_text(cluttered)) == cluttered


@pytest.mark.slow  # compiles the generator for the main job's world (~15 s)
def test_main_rooms_draws_the_main_worlds_scenes_from_those_room_counts(monkeypatch):
    from planner.scene_io import parse_scene

    monkeypatch.setattr(planner_data, "GENERATOR_BATCH", 128)
    pairs = planner_data.labelled_scenes(12, seed=5, one_step_share=0.5, all_kinds_share=0.0, exclude=set(),
                                         main_share=1.0, main_rooms=(4,))  # fmt: skip
    scenes = [parse_scene(t) for t, _ in pairs]
    assert len(pairs) == 12 and {s.n_rooms for s in scenes} == {4}
    assert sum(len(p) == 1 for _, p in pairs) == 6
    assert any(not d.locked for s in scenes for d in s.doors)  # the main job's world: doors locked with p = 0.5
    locked = planner_data.labelled_scenes(12, seed=5, one_step_share=0.5, all_kinds_share=0.0, exclude=set(),
                                          main_share=1.0, main_rooms=(4,), main_p_locked=1.0)  # fmt: skip
    assert all(d.locked for t, _ in locked for d in parse_scene(t).doors)
    cluttered = planner_data.labelled_scenes(12, seed=5, one_step_share=0.5, all_kinds_share=0.0, exclude=set(),
                                             main_share=1.0, main_rooms=(4,), clutter_share=1.0)  # fmt: skip
    assert [p for _, p in cluttered] == [p for _, p in pairs]  # the same scenes drawn, the same plans
    n_objects = [sum(map(len, parse_scene(t).objects.values())) for t, _ in pairs + cluttered]
    assert all(0 < c - p <= planner_data.CLUTTER_MAX for p, c in zip(n_objects[:12], n_objects[12:]))
    long = planner_data.labelled_scenes(12, seed=5, one_step_share=0.5, all_kinds_share=0.0, exclude=set(),
                                        main_share=1.0, main_rooms=(4,), long_share=0.5)  # fmt: skip
    lengths = sorted(len(p) for _, p in long)
    assert lengths.count(1) == 6 and sum(n >= planner_data.LONG_PLAN for n in lengths) == 3  # half the 6 multi-step


def _paper_pairs(n, seed, *_args, **_kw):
    """Stand-in for labelled_scenes (tested above): n paper scenes and their plans, the held-out seed's from the end."""
    from planner.paper import paper_scenes

    scenes = paper_scenes()[::-1] if seed > 1000 else paper_scenes()
    return [(s.text, tuple(s.expected)) for s in scenes[:n]]


@pytest.mark.slow  # compiles the step and the eval of a 4-block model twice (~20 s)
def test_a_tiny_run_writes_its_folder_refuses_a_rerun_and_resumes(tmp_path, monkeypatch, capsys):
    source = embedded_model_or_skip()
    pytest.importorskip("gguf")
    from planner_llama_helpers import tiny_llama_gguf

    base = tiny_llama_gguf(tmp_path / "tiny.gguf", source)  # the embedded model's tokenizer, 4 random blocks
    monkeypatch.setattr(ft, "labelled_scenes", _paper_pairs)
    monkeypatch.setattr(ft, "excluded_texts", set)
    out = tmp_path / "run"
    flags = ["--base", str(base), "--out", str(out), "--examples", "8", "--heldout", "4", "--batch-size", "4",
             "--lora-layers", "2", "--lora-rank", "2", "--lora-targets", "q,down", "--eval-every", "1"]  # fmt: skip
    assert ft.main(flags + ["--steps", "1"]) == 0
    for name in ("config.json", "curve.csv", "eval.csv", "adapter.gguf", "ckpt/1"):
        assert (out / name).exists(), name
    assert ft.main(flags) == 2 and "already holds checkpoints" in capsys.readouterr().err
    assert ft.main(["--out", str(out), "--resume", "--steps", "2"]) == 0
    assert "resumed from" in capsys.readouterr().out
    rows = (out / "eval.csv").read_text().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2"]
    import gguf

    names = sorted(t.name for t in gguf.GGUFReader(str(out / "adapter.gguf")).tensors)
    assert names == sorted(f"blk.{i}.{n}.weight.lora_{p}" for i in (2, 3) for n in ("attn_q", "ffn_down") for p in "ab")
    # --init-adapter starts a run from that file: the checkpoint's LoRA up to f16 rounding; another shape is refused
    from planner import gguf_model as gm
    from train import checkpoint as ckpt

    hp, _ = gm.load_gguf(base)
    spec = ft.FinetuneConfig(lora_layers=2, lora_rank=2, lora_targets="q,down").lora_spec()
    saved = ckpt.load(out).params
    started = ft.start_adapter(str(out / "adapter.gguf"), hp, spec)
    for t in ("q", "down"):
        for part in "ab":
            np.testing.assert_allclose(started[t][part], np.asarray(saved[t][part]), rtol=1e-3, atol=1e-4)
    with pytest.raises(ValueError, match="rank 2"):
        ft.start_adapter(str(out / "adapter.gguf"), hp, ft.FinetuneConfig(lora_layers=2, lora_rank=4).lora_spec())
    # an adapter on fewer blocks starts a deeper run: its blocks on top, the added one below at B = 0, so the
    # adapted model's logits are the file's; more blocks in the file than in the run is refused
    deeper = ft.FinetuneConfig(lora_layers=3, lora_rank=2, lora_targets="q,down").lora_spec()
    grown = ft.start_adapter(str(out / "adapter.gguf"), hp, deeper)
    for t in ("q", "down"):
        np.testing.assert_array_equal(grown[t]["a"][1:], started[t]["a"])
        np.testing.assert_array_equal(grown[t]["b"][1:], started[t]["b"])
        assert not np.any(grown[t]["b"][0]) and np.any(grown[t]["a"][0])
    _, params = gm.load_gguf(base)
    tokens = np.arange(1, 9)[None]
    np.testing.assert_allclose(gm.forward(hp, params, tokens, gm.make_lora(hp, deeper, grown)),
                               gm.forward(hp, params, tokens, gm.make_lora(hp, spec, started)), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="at least as many"):
        ft.start_adapter(str(out / "adapter.gguf"), hp, ft.FinetuneConfig(lora_layers=1, lora_rank=2, lora_targets="q,down").lora_spec())
    assert ft.main(flags + ["--out", str(tmp_path / "x"), "--init-adapter", str(tmp_path / "missing.gguf")]) == 2
    assert "no such file" in capsys.readouterr().err
