"""`--model hf:OWNER/REPO/FILE.gguf`, offline: a local fake of huggingface-hub's download function stands in
for the hub (this machine reaches none), so the tests check what is asked of it and what comes back."""

import subprocess
import sys
import types
from pathlib import Path

import pytest

from planner.models import ModelError, resolve_model

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def fake_hub(tmp_path, monkeypatch):
    """A `huggingface_hub` module whose hf_hub_download serves files from tmp_path/<repo>/<file> and records
    its calls; a name not there raises like the real one does offline."""
    calls = []

    class LocalEntryNotFoundError(Exception):
        pass

    def hf_hub_download(repo_id, filename, **kwargs):
        calls.append((repo_id, filename, kwargs))
        path = tmp_path / "hub" / repo_id / filename
        if not path.is_file():
            raise LocalEntryNotFoundError(f"{repo_id}/{filename} is not in the cache and the hub is unreachable\nmore")
        return str(path)

    module = types.ModuleType("huggingface_hub")
    module.hf_hub_download = hf_hub_download
    monkeypatch.setitem(sys.modules, "huggingface_hub", module)
    module.calls, module.root = calls, tmp_path / "hub"
    return module


def put(hub, repo, filename, data=b"GGUF\x03\x00 fake weights"):
    path = hub.root / repo / filename
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def test_a_hub_file_resolves_to_its_local_copy(fake_hub):
    path = put(fake_hub, "Qwen/Qwen3-0.6B-GGUF", "Qwen3-0.6B-Q8_0.gguf")
    assert resolve_model("hf:Qwen/Qwen3-0.6B-GGUF/Qwen3-0.6B-Q8_0.gguf") == path.resolve()
    assert fake_hub.calls == [("Qwen/Qwen3-0.6B-GGUF", "Qwen3-0.6B-Q8_0.gguf", {})]
    nested = put(fake_hub, "someone/models", "q4/model.gguf")  # a file in a folder of the repo
    assert resolve_model("hf:someone/models/q4/model.gguf") == nested.resolve()
    assert fake_hub.calls[-1][:2] == ("someone/models", "q4/model.gguf")


@pytest.mark.parametrize("spec", ["hf:Qwen/Qwen3-0.6B-GGUF", "hf:Qwen3-0.6B-Q8_0.gguf", "hf://Qwen/x/y.gguf",
                                  "hf:Qwen/Qwen3-0.6B-GGUF/README.md"])  # fmt: skip
def test_malformed_hub_names_are_one_line_errors_before_any_download(fake_hub, spec):
    with pytest.raises(ModelError, match="expected hf:OWNER/REPO/FILE.gguf") as err:
        resolve_model(spec)
    assert "\n" not in str(err.value) and fake_hub.calls == []


def test_a_failed_download_names_the_file_and_the_hubs_reason(fake_hub):
    with pytest.raises(ModelError) as err:
        resolve_model("hf:Qwen/Qwen3-4B-GGUF/Qwen3-4B-Q4_K_M.gguf")
    message = str(err.value)
    assert "Qwen/Qwen3-4B-GGUF/Qwen3-4B-Q4_K_M.gguf" in message and "LocalEntryNotFoundError" in message
    assert "unreachable" in message and "\n" not in message


def test_a_downloaded_file_that_is_not_gguf_is_refused(fake_hub):
    put(fake_hub, "someone/models", "model.gguf", data=b"<html>not found</html>")
    with pytest.raises(ModelError, match="not a GGUF file"):
        resolve_model("hf:someone/models/model.gguf")


def test_without_huggingface_hub_the_error_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "huggingface_hub", None)  # makes the import raise ImportError
    with pytest.raises(ModelError, match=r"pip install 'jaxgrid-planner\[hub\]'"):
        resolve_model("hf:Qwen/Qwen3-0.6B-GGUF/Qwen3-0.6B-Q8_0.gguf")


@pytest.mark.slow
def test_the_planner_cli_reports_a_hub_error_in_one_line_with_exit_code_2():
    """Whatever is installed here, a hub name that cannot be fetched is a usage error, not a traceback."""
    scene = (ROOT / "planner" / "data" / "paper" / "multi_2.txt").read_text()
    proc = subprocess.run([sys.executable, "-m", "planner", "--scene-file", "-", "--mode", "grammar", "--model",
                           "hf:nobody/none/none.gguf"], input=scene, capture_output=True, text=True, cwd=ROOT,
                          env={"PATH": "/usr/bin:/bin", "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(ROOT)}, timeout=120)  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and "hf:nobody/none/none.gguf" in proc.stderr and "Traceback" not in proc.stderr
