"""The Ollama backend against a tiny fake server on localhost (the real one cannot run here)."""

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from planner.decoding import DecodeConfig, language_for
from planner.grammar import plan_language
from planner.ollama import PAPER_OPTIONS, OllamaPlanner, longest_plan
from planner.scene_io import parse_scene
from planner.paper import paper_scenes

PAPER = {p.id: p for p in paper_scenes()}


@pytest.fixture
def server():
    """A fake /api/chat that answers from `server.answers` and records each request body."""
    requests, answers = [], []

    class Handler(BaseHTTPRequestHandler):
        def do_POST(self):
            body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
            requests.append((self.path, body))
            status, reply = answers.pop(0)
            data = json.dumps(reply).encode() if isinstance(reply, dict) else reply
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def log_message(self, *args):
            pass

    httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    httpd.requests, httpd.answers = requests, answers
    httpd.url = f"http://127.0.0.1:{httpd.server_address[1]}"
    yield httpd
    httpd.shutdown()
    httpd.server_close()


def reply(content, thinking=None, eval_count=7):
    message = {"role": "assistant", "content": content}
    if thinking:
        message["thinking"] = thinking
    return 200, {"model": "qwen3:30b", "message": message, "done": True, "eval_count": eval_count}


def test_free_mode_sends_the_paper_options_and_parses_a_think_block(server):
    server.answers.append(reply("<think>\nthe key is boxed\n</think>\n\n1. toggle red box\n2. pick up red key\n3. toggle red door\n4. go to goal"))
    planner = OllamaPlanner(host=server.url, decode=DecodeConfig(mode="free"))
    result = planner.plan(PAPER["multi_4"].text)
    assert result.steps == PAPER["multi_4"].expected and result.path == "llm_first_try" and result.tokens_generated == 7
    path, body = server.requests[0]
    assert path == "/api/chat" and body["model"] == "qwen3:30b" and body["stream"] is False
    assert body["options"] == PAPER_OPTIONS
    assert [m["role"] for m in body["messages"]][0] == "system" and body["messages"][-1]["content"] == PAPER["multi_4"].text.lower()


def test_split_thinking_field_is_handled(server):
    server.answers.append(reply("1. go to goal", thinking="1. pick up red key (no)"))
    result = OllamaPlanner(host=server.url, decode=DecodeConfig(mode="free")).plan(PAPER["multi_0"].text)
    assert result.steps == ("go to goal",)


def test_verified_mode_back_prompts_over_http(server):
    server.answers += [reply("1. toggle yellow door\n2. go to goal"), reply("1. pick up yellow key\n2. toggle yellow door\n3. go to goal")]
    result = OllamaPlanner(host=server.url).plan(PAPER["multi_2"].text)
    assert result.path == "repaired" and result.steps == PAPER["multi_2"].expected
    second = server.requests[1][1]["messages"]
    assert second[-2]["role"] == "assistant" and "locked door without holding the key" in second[-1]["content"]


def test_http_errors_and_unreachable_servers_are_results(server):
    server.answers.append((500, b"boom"))
    result = OllamaPlanner(host=server.url, decode=DecodeConfig(mode="free")).plan(PAPER["multi_0"].text)
    assert result.path == "failed" and "HTTP 500" in result.error
    server.answers.append((200, b"not json"))
    result = OllamaPlanner(host=server.url, decode=DecodeConfig(mode="free")).plan(PAPER["multi_0"].text)
    assert result.path == "failed" and "not JSON" in result.error
    closed = f"http://127.0.0.1:{_free_port()}"
    result = OllamaPlanner(host=closed, timeout_s=5).plan(PAPER["multi_2"].text)
    assert result.path == "fallback" and result.ok and "unreachable" in result.error


def schema_reply(steps, mission="go to goal"):
    return reply(json.dumps({"steps": list(steps), "mission": mission}))


@pytest.mark.parametrize("grammar_steps", ["present", "useful"])
def test_grammar_mode_sends_the_scene_language_as_a_json_schema(server, grammar_steps):
    """The schema holds exactly the language's plans for these step sets: every plan of the language fits it,
    and each array item is a step the language allows."""
    text = PAPER["multi_2"].text
    server.answers.append(schema_reply(PAPER["multi_2"].expected[:-1]))
    planner = OllamaPlanner(host=server.url, decode=DecodeConfig(mode="grammar", grammar_steps=grammar_steps, max_steps=5))
    result = planner.plan(text)
    assert result.steps == PAPER["multi_2"].expected and result.path == "llm_first_try"
    body = server.requests[0][1]
    assert body["think"] is False and body["options"] == PAPER_OPTIONS
    schema = body["format"]
    language = language_for(text, planner.decode)
    allowed = {step for node in language.nodes for step, _ in node.steps}
    assert set(schema["properties"]["steps"]["items"]["enum"]) == allowed
    assert schema["properties"]["steps"]["maxItems"] == 4 and schema["properties"]["mission"]["enum"] == ["go to goal"]
    assert schema["required"] == ["steps", "mission"]
    for plan in language.plans():
        assert set(plan[:-1]) <= allowed and len(plan) - 1 <= schema["properties"]["steps"]["maxItems"]


def test_verified_mode_with_a_schema_repairs_a_wrong_json_plan(server):
    server.answers += [schema_reply(["toggle yellow door"]), schema_reply(PAPER["multi_2"].expected[:-1])]
    planner = OllamaPlanner(host=server.url, decode=DecodeConfig(mode="verified", grammar_steps="valid"))
    result = planner.plan(PAPER["multi_2"].text)
    assert result.path == "repaired" and result.steps == PAPER["multi_2"].expected
    assert all("format" in body and body["think"] is False for _, body in server.requests)
    assert server.requests[1][1]["messages"][-2]["content"] == "1. toggle yellow door\n2. go to goal"


def test_an_answer_outside_the_schema_is_a_parse_failure_not_a_crash(server):
    server.answers.append(reply('{"steps": ["go to goal"'))  # cut off mid-answer
    result = OllamaPlanner(host=server.url, decode=DecodeConfig(mode="grammar", grammar_steps="present")).plan(PAPER["multi_0"].text)
    assert result.steps is None and result.failures == ("parse_error",)


def test_think_is_left_to_the_server_without_a_schema_unless_asked(server):
    server.answers += [reply("1. go to goal"), reply("1. go to goal")]
    OllamaPlanner(host=server.url, decode=DecodeConfig(mode="free")).plan(PAPER["multi_0"].text)
    OllamaPlanner(host=server.url, decode=DecodeConfig(mode="free"), think=True).plan(PAPER["multi_0"].text)
    assert "think" not in server.requests[0][1] and "format" not in server.requests[0][1]
    assert server.requests[1][1]["think"] is True


def test_longest_plan_of_a_language():
    language = plan_language(parse_scene(PAPER["multi_2"].text), max_steps=6, steps="present")
    assert longest_plan(language) == max(len(p) for p in language.plans()) == 6


def _free_port():
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]
