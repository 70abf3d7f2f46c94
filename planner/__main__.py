"""Command line: plan one scene.

    python -m planner --scene-file FILE|- [--model PATH|NAME] [--adapter PATH|none] [--mode free|grammar|verified|symbolic] [--json]

Prints the plan (one subtask a line) or, with --json, one JSON record. Exit status:
0 a plan, 1 no valid plan, 2 unusable input (malformed scene, unreadable scene file or
closed stdin, unusable model, bad option). Errors are one line on stderr, never a
traceback, and quote at most a short piece of the input. A plan cache directory that
cannot be written is a warning: the plan is made without the cache.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict

from planner.base import BackendError, PlanResult
from planner.decoding import GRAMMAR_STEPS, MODES, DecodeConfig
from planner.grammar import GrammarError
from planner.models import ModelError
from planner.scene_io import SceneParseError, clip, parse_scene
from planner.symbolic import SymbolicPlanner


class UsageError(Exception):
    pass


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m planner", description="Plan a scene described in the SPEC Part B 2 text format.")
    parser.add_argument("--scene-file", required=True, help="scene text file, or - for stdin")
    parser.add_argument("--model", default=None, help="GGUF file path, hf:OWNER/REPO/FILE.gguf (the hub extra), or 'smollm2' for the embedded model (default)")
    parser.add_argument("--adapter", default=None, metavar="PATH|none",
                        help="GGUF LoRA adapter for the llama.cpp model; default: the committed planner adapter with the embedded model, "
                             "none with any other; 'none' runs the base model (with the few-shot prompt)")
    parser.add_argument("--mode", default="verified", choices=MODES + ("symbolic",))
    parser.add_argument("--grammar-steps", default="present", choices=GRAMMAR_STEPS,
                        help="what a grammar allows before the mission: present (default: it only spells, any step naming "
                             "an object in the scene), useful, valid (the world's rules), none")
    parser.add_argument("--repairs", type=int, default=2, help="back-prompts after an invalid plan (verified mode)")
    parser.add_argument("--no-fallback", action="store_true", help="fail instead of using the symbolic plan (verified mode)")
    parser.add_argument("--decoder", default="gbnf", choices=("gbnf", "choices"),
                        help="constrained decoding: llama.cpp's GBNF sampler, or the token-trie decoder (faster)")
    parser.add_argument("--threads", type=int, default=1, help="llama.cpp threads (default 1)")
    parser.add_argument("--thinking", action="store_true", help="let a Qwen3 model think (free mode)")
    parser.add_argument("--max-tokens", type=int, default=None, help="answer token limit (default 200, 2048 with --thinking)")
    parser.add_argument("--ollama", metavar="HOST", default=None, help="use an Ollama server instead of llama.cpp")
    parser.add_argument("--cache-dir", default=None, help="plan cache directory (default ~/.cache/jaxgrid-planner/plans)")
    parser.add_argument("--no-cache", action="store_true", help="do not read or write the plan cache")
    parser.add_argument("--json", action="store_true", help="print one JSON record instead of the plan")
    return parser


ERROR_CHARS = 400  # the most of an error message printed


def read_scene(path: str) -> str:
    if path == "-" and (sys.stdin is None or sys.stdin.closed):
        raise UsageError("--scene-file -: stdin is closed; pipe the scene text in or pass a file")
    try:
        text = sys.stdin.read() if path == "-" else open(path, encoding="utf-8").read()
    except OSError as err:
        raise UsageError(f"cannot read scene file {path!r}: {err.strerror}") from None
    except UnicodeDecodeError:
        raise UsageError(f"scene file {path!r} is not UTF-8 text") from None
    parse_scene(text)  # fail early, before a model is loaded
    return text


def make_planner(args):
    if args.mode == "symbolic":
        return SymbolicPlanner()
    if args.threads < 1:
        raise UsageError("--threads must be at least 1")
    steps = args.grammar_steps
    if args.ollama and args.adapter is not None:
        raise UsageError("--adapter is for the llama.cpp backend; Ollama models carry their own adapters")
    if args.ollama:
        from planner.ollama import OllamaPlanner

        try:  # grammar steps become a JSON schema there (Ollama's structured outputs)
            decode = DecodeConfig(mode=args.mode, grammar_steps=steps, repairs=args.repairs, fallback=not args.no_fallback)
            return OllamaPlanner(model=args.model or "qwen3:30b", host=args.ollama, decode=decode,
                                 think=True if args.thinking else None)  # fmt: skip
        except ValueError as err:
            raise UsageError(str(err)) from None
    from planner.cache import PlanCache
    from planner.llama import LlamaConfig, LlamaCppPlanner

    try:
        decode = DecodeConfig(mode=args.mode, grammar_steps=steps, repairs=args.repairs, fallback=not args.no_fallback)
    except ValueError as err:
        raise UsageError(str(err)) from None
    max_tokens = args.max_tokens or (2048 if args.thinking else 200)
    config = LlamaConfig(model=args.model, adapter=args.adapter, n_threads=args.threads, thinking=args.thinking, decoder=args.decoder,
                         max_tokens=max_tokens, decode=decode)
    cache = None if args.no_cache else PlanCache(args.cache_dir)
    if cache is not None and (why := cache.unwritable()) is not None:
        print(f"planner: warning: plan cache off: {why}", file=sys.stderr)
        cache = None
    return LlamaCppPlanner(config, cache=cache)


def record(result: PlanResult, planner, mode: str) -> dict:
    out = asdict(result)
    out.pop("extra", None)
    out["steps"] = list(result.steps) if result.steps is not None else None
    out["failures"] = list(result.failures)
    out["mode"] = mode
    out["planner"] = planner.name
    return out


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        text = read_scene(args.scene_file)
        planner = make_planner(args)
        result = planner.plan(text)
    except (UsageError, SceneParseError, ModelError, GrammarError, BackendError) as err:
        print(f"planner: error: {clip(str(err), ERROR_CHARS)}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(record(result, planner, args.mode)))
    elif result.ok:
        print("\n".join(result.steps))
    if not result.ok:
        print(f"planner: no valid plan: {clip(str(result.error), ERROR_CHARS)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
