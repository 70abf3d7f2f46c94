"""`python -m planner`: plans, JSON records, and one-line errors with non-zero exits (never a traceback)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from planner.__main__ import main
from planner.paper import DATA_DIR, paper_scenes
from planner_llama_helpers import embedded_model_or_skip

REPO = Path(__file__).resolve().parents[1]
MULTI_6 = DATA_DIR / "multi_6.txt"


def test_symbolic_mode_prints_one_subtask_a_line(capsys):
    assert main(["--scene-file", str(MULTI_6), "--mode", "symbolic"]) == 0
    assert capsys.readouterr().out.splitlines() == list(next(p for p in paper_scenes() if p.id == "multi_6").expected)


def test_json_record(capsys):
    assert main(["--scene-file", str(DATA_DIR / "multi_2.txt"), "--mode", "symbolic", "--json"]) == 0
    record = json.loads(capsys.readouterr().out)
    assert record["steps"] == ["pick up yellow key", "toggle yellow door", "go to goal"]
    assert record["path"] == "symbolic" and record["latency_s"] >= 0 and record["mode"] == "symbolic"
    assert record["raw_text"].startswith("1. pick up yellow key")


def test_stdin_and_unsolvable_scene(capsys, monkeypatch):
    import io

    text = "The scene contains:\nTwo rooms. Left and right.\nThere is a locked red door between the rooms\nLeft room contains:\n- robot\nRight room contains:\n- goal\nMission: go to goal"
    monkeypatch.setattr(sys, "stdin", io.StringIO(text))
    assert main(["--scene-file", "-", "--mode", "symbolic"]) == 1
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.startswith("planner: no valid plan")


@pytest.mark.parametrize(
    "args, phrase",
    [
        (["--scene-file", "/no/such/scene.txt", "--mode", "symbolic"], "cannot read scene file"),
        (["--scene-file", str(MULTI_6), "--model", "/no/such/model.gguf"], "does not exist"),
        (["--scene-file", str(MULTI_6), "--model", str(MULTI_6)], "not a GGUF file"),
        (["--scene-file", str(MULTI_6), "--threads", "0"], "--threads"),
    ],
)
def test_errors_are_one_line_with_exit_2(capsys, args, phrase):
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("planner: error:") and phrase in err


def test_malformed_scene_in_a_subprocess_has_no_traceback(tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text("The scene contains:\nTwo rooms. Left and right.\n- robot\nMission: go to goal")
    proc = subprocess.run(
        [sys.executable, "-m", "planner", "--scene-file", str(bad)], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == ["planner: error: scene line 3: '- robot': an object line before any room section"]


@pytest.mark.slow  # a fresh process loads the embedded model
def test_embedded_model_end_to_end(tmp_path):
    embedded_model_or_skip()
    proc = subprocess.run(
        [sys.executable, "-m", "planner", "--scene-file", str(DATA_DIR / "multi_4.txt"), "--json", "--cache-dir", str(tmp_path)],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""  # llama.cpp's own chatter is kept out of the CLI
    record = json.loads(proc.stdout)
    assert record["steps"] == ["toggle red box", "pick up red key", "toggle red door", "go to goal"]
    assert record["path"] in ("llm_first_try", "repaired", "fallback") and record["tokens_generated"] > 0
