"""Ollama backend: the paper's exact setup (qwen3:30b behind Ollama's chat API), as an option.

It cannot run on a machine without an Ollama server; it is tested against a fake
server on localhost. Ollama takes no GBNF grammar but does take structured outputs (`format`,
a JSON schema): in `grammar` mode, and in `verified` mode with grammar steps, the scene's
`PlanLanguage` becomes a schema (`plan_schema`) and the JSON answer is turned back into a
numbered plan; `think` is then off, since a think block cannot sit inside the schema.
Transport errors become a failed (or, in verified mode, fallback) `PlanResult`, never an exception.
"""

from __future__ import annotations

import json
import urllib.error
import urllib.request
from dataclasses import dataclass, field

from planner.base import BackendError, PlanResult
from planner.decoding import DecodeConfig, Generation, decode
from planner.grammar import PlanLanguage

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


def longest_plan(language: PlanLanguage) -> int:
    """Lines in the language's longest plan (its nodes form a DAG; the mission is the last line)."""
    depth: dict[int, int] = {}
    for index in reversed(range(len(language.nodes))):  # every edge points to a later node
        node = language.nodes[index]
        depth[index] = max([1] * node.ends + [1 + depth[nxt] for _, nxt in node.steps if nxt > index] or [0])
    return depth[0]


def plan_schema(language: PlanLanguage) -> dict:
    """A JSON schema for the language's plans: `steps`, any of its non-final lines (at most the longest
    plan's count), then `mission`, the scene's mission. Exact for the "present" and "useful" languages; for
    "valid" it lets any order of the allowed steps through (JSON Schema holds no automaton), which the
    verifier then judges."""
    steps = sorted({step for node in language.nodes for step, _ in node.steps})
    array = {"type": "array", "maxItems": longest_plan(language) - 1}
    if steps:
        array["items"] = {"type": "string", "enum": steps}
    return {
        "type": "object",
        "properties": {"steps": array, "mission": {"type": "string", "enum": [language.mission]}},
        "required": ["steps", "mission"],
    }


def schema_answer_text(content: str) -> str:
    """The numbered plan a schema-constrained answer holds; the answer itself when it is not one (the plan
    parser then reports it)."""
    try:
        answer = json.loads(content)
        lines = [*answer["steps"], answer["mission"]]
    except (ValueError, TypeError, KeyError):
        return content
    if not all(isinstance(line, str) for line in lines):
        return content
    return "\n".join(f"{i}. {line}" for i, line in enumerate(lines, 1))


@dataclass(frozen=True)
class OllamaPlanner:
    """`Planner` over an Ollama server's /api/chat (non-streamed).

    think: Ollama's `think` flag; None leaves it to the server (the paper's setup) except when a schema is
    sent, where it is False."""

    model: str = "qwen3:30b"
    host: str = "http://127.0.0.1:11434"
    decode: DecodeConfig = field(default_factory=lambda: DecodeConfig(mode="verified", grammar_steps="none"))
    options: dict = field(default_factory=lambda: dict(PAPER_OPTIONS))
    timeout_s: float = 600.0
    think: bool | None = None

    @property
    def name(self) -> str:
        return f"ollama:{self.model}:{self.decode.mode}"

    def request_body(self, messages: list[dict], language: PlanLanguage | None) -> dict:
        body = {"model": self.model, "messages": messages, "stream": False, "options": self.options}
        if language is not None:
            body["format"] = plan_schema(language)
        think = self.think if self.think is not None else (False if language is not None else None)
        if think is not None:
            body["think"] = think
        return body

    def generate(self, messages: list[dict], language: PlanLanguage | None = None) -> Generation:
        body = json.dumps(self.request_body(messages, language))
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
        if language is not None:
            text = schema_answer_text(text)
        if message.get("thinking"):  # newer servers split the think block out: keep the raw text whole
            text = f"<think>{message['thinking']}</think>{text}"
        return Generation(text=text, tokens=int(reply.get("eval_count", 0)))

    def plan(self, scene_text: str) -> PlanResult:
        return decode(self.generate, scene_text, self.decode)
