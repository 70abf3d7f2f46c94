"""Ollama backend: the paper's exact setup (qwen3:30b behind Ollama's chat API), as an option.

It cannot run on a machine without an Ollama server; it is tested against a fake
server on localhost. Ollama has no GBNF grammar, so `grammar` mode is unavailable and
`verified` mode verifies and back-prompts without one. Transport errors become a
failed (or, in verified mode, fallback) `PlanResult`, never an exception.
"""

from __future__ import annotations

import json
import urllib.error
import urllib.request
from dataclasses import dataclass, field

from planner.base import BackendError, PlanResult
from planner.decoding import DecodeConfig, Generation, decode

# The original's options (SPEC Part B 6.1, manual.yaml).
PAPER_OPTIONS = {
    "seed": 42,
    "num_ctx": 40960,
    "repeat_last_n": -1,
    "repeat_penalty": 2.0,
    "temperature": 0.0,
    "top_k": 20,
    "top_p": 0.95,
    "min_p": 0.0,
}


@dataclass(frozen=True)
class OllamaPlanner:
    """`Planner` over an Ollama server's /api/chat (non-streamed)."""

    model: str = "qwen3:30b"
    host: str = "http://127.0.0.1:11434"
    decode: DecodeConfig = field(default_factory=lambda: DecodeConfig(mode="verified", grammar_steps="none"))
    options: dict = field(default_factory=lambda: dict(PAPER_OPTIONS))
    timeout_s: float = 600.0

    def __post_init__(self):
        if self.decode.mode == "grammar" or (self.decode.mode == "verified" and self.decode.grammar_steps != "none"):
            raise ValueError("Ollama has no GBNF grammars: use mode 'free', or 'verified' with grammar_steps='none'")

    @property
    def name(self) -> str:
        return f"ollama:{self.model}:{self.decode.mode}"

    def generate(self, messages: list[dict], language=None) -> Generation:
        body = json.dumps({"model": self.model, "messages": messages, "stream": False, "options": self.options})
        request = urllib.request.Request(
            self.host.rstrip("/") + "/api/chat", data=body.encode(), headers={"Content-Type": "application/json"}
        )
        try:
            with urllib.request.urlopen(request, timeout=self.timeout_s) as response:
                reply = json.loads(response.read().decode("utf-8"))
        except urllib.error.HTTPError as err:
            raise BackendError(f"ollama at {self.host} answered HTTP {err.code}: {err.read()[:200]!r}") from None
        except (urllib.error.URLError, OSError) as err:
            raise BackendError(f"ollama at {self.host} is unreachable: {getattr(err, 'reason', err)}") from None
        except ValueError:
            raise BackendError(f"ollama at {self.host} sent a reply that is not JSON") from None
        message = reply.get("message") or {}
        text = message.get("content", "")
        if message.get("thinking"):  # newer servers split the think block out: keep the raw text whole
            text = f"<think>{message['thinking']}</think>{text}"
        return Generation(text=text, tokens=int(reply.get("eval_count", 0)))

    def plan(self, scene_text: str) -> PlanResult:
        return decode(self.generate, scene_text, self.decode)
