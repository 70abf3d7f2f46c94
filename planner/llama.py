"""llama-cpp-python backend: any GGUF model on the CPU, with grammar, a warm prompt and a plan cache.

Why each choice:
- The chat prompt is rendered here from the model's own template (GGUF metadata),
  because `create_chat_completion` cannot pass `enable_thinking=False` to Qwen3.
- Every plan starts from the same KV state: the system prompt and examples are
  evaluated once and every generation rewinds to exactly that prefix. Greedy decoding
  then repeats exactly, and a plan only pays for the scene and the answer tokens.
- Every grammar is checked twice before llama.cpp samples with it (our template
  checker, then llama.cpp's own parser through `llama_sampler_init_grammar`, which
  returns NULL instead of crashing): an invalid grammar would segfault the process.
- One thread and OMP_WAIT_POLICY=PASSIVE by default: on a small shared machine
  busy-waiting OpenMP threads collapse throughput.
- Two constrained decoders over the same `PlanLanguage`: llama.cpp's GBNF sampler
  ("gbnf", the default), or "choices", which walks the language's token trie and runs
  the model only where the allowed continuations differ (several times faster; a plan
  the language forces costs no model time at all).
- A LoRA adapter (`adapter`; by default the committed one with the embedded model) is
  loaded by llama.cpp with the model, and switches the prompt to the compact one it was
  trained on (`planner.prompt.compact_messages`): no examples, a few dozen tokens of prompt.
  The adapter file's hash and the compact prompt's version enter the plan-cache key.
"""

from __future__ import annotations

import contextlib
import gc
import importlib.util
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from jaxgrid.scene import scene_text

from planner.base import BackendError, PlanResult
from planner.cache import PlanCache, plan_key
from planner.decoding import DecodeConfig, Generation, decode, grammar_for
from planner.grammar import GrammarError, PlanLanguage, to_gbnf
from planner.models import ModelError, adapter_answer_format, adapter_scene_format, file_sha256, resolve_adapter, resolve_model
from planner.prompt import (COMPACT_PROMPT_VERSION, EXAMPLE_SCENES, PROMPT_VERSION, SCENE_FORMATS, compact_messages,
                            plan_messages)
from planner.reach import REACH_PREFIX, format_reach
from planner.scene_io import canonical_text, parse_scene

CHATML = (
    "{% for message in messages %}{{ '<|im_start|>' + message['role'] + '\n' + message['content'] + '<|im_end|>' + '\n' }}"
    "{% endfor %}{% if add_generation_prompt %}{{ '<|im_start|>assistant\n' }}{% endif %}"
)


def llama_available() -> bool:
    """Whether llama-cpp-python can be imported (without importing it)."""
    return importlib.util.find_spec("llama_cpp") is not None


@dataclass(frozen=True)
class LlamaConfig:
    """How the model is loaded and sampled (all but `model`, `n_threads` and `n_batch` are part of the cache key;
    the model enters the key by its file hash)."""

    model: str | None = None  # a GGUF path, or None / "smollm2" for the embedded default
    n_threads: int = 1
    n_ctx: int = 4096
    n_batch: int = 512
    seed: int = 0
    temperature: float = 0.0  # greedy: plans are reproducible
    max_tokens: int = 200
    thinking: bool = False  # Qwen3: let the model think (free mode only; a grammar forbids it)
    decoder: str = "gbnf"  # constrained decoding by llama.cpp's GBNF sampler, or "choices" (see _generate_choices)
    decode: DecodeConfig = field(default_factory=DecodeConfig)
    adapter: str | None = None  # a GGUF LoRA adapter path, "none", or None / "default": the committed one (embedded model only)

    def __post_init__(self):
        if self.decoder not in ("gbnf", "choices"):
            raise ValueError(f"decoder must be 'gbnf' or 'choices', got {self.decoder!r}")
        if self.n_threads < 1:
            raise ValueError(f"n_threads must be at least 1, got {self.n_threads}")

    def cache_params(self) -> dict:
        params = asdict(self)
        for name in ("model", "adapter", "n_threads", "n_batch"):
            params.pop(name)
        return params


def render_chat(template: str, messages: list[dict], add_generation_prompt: bool, thinking: bool, bos: str, eos: str) -> str:
    """A chat rendered with a Jinja chat template (sandboxed), as Hugging Face renders it."""
    from jinja2.exceptions import TemplateError
    from jinja2.sandbox import ImmutableSandboxedEnvironment

    def raise_exception(message):
        raise TemplateError(message)

    env = ImmutableSandboxedEnvironment(trim_blocks=True, lstrip_blocks=True)
    env.globals["raise_exception"] = raise_exception
    return env.from_string(template).render(
        messages=messages,
        add_generation_prompt=add_generation_prompt,
        enable_thinking=thinking,
        bos_token=bos,
        eos_token=eos,
    )


def chat_tokens(llm, messages: list[dict], thinking: bool = False) -> list[int]:
    """The token ids of a chat ending in the assistant's turn, rendered with the model's own template and
    tokenized by llama.cpp (`llm`: a `Llama`, `vocab_only` is enough). The planner's prompts and the
    fine-tuning data (train/finetune_planner.py) both go through here, so their tokens are the same."""
    template = llm.metadata.get("tokenizer.chat_template") or CHATML

    def text(token: int) -> str:
        return "" if token < 0 else llm.detokenize([token], special=True).decode("utf-8", errors="ignore")

    rendered = render_chat(template, messages, True, thinking, text(llm.token_bos()), text(llm.token_eos()))
    return llm.tokenize(rendered.encode("utf-8"), add_bos=True, special=True)


@contextlib.contextmanager
def quiet_native_stderr(enabled: bool):
    """Silence what llama.cpp's C code writes to fd 2 (it ignores verbose=False for some lines)."""
    if not enabled:
        yield
        return
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


class LlamaCppPlanner:
    """`Planner` over a GGUF model (and LoRA adapter); loads them at construction (errors are ModelError)."""

    adapter_path = None  # the loaded adapter, or None for the base model
    _adapter_sha: str | None = None

    def __init__(self, config: LlamaConfig = LlamaConfig(), cache: PlanCache | None = None, verbose: bool = False):
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
        self.config = config
        self.cache = cache
        self.model_path = resolve_model(config.model)
        self.adapter_path = resolve_adapter(config.adapter, self.model_path)
        # what the adapter's model writes before its plan (planner/reach.py); the base model writes the plan alone
        self.answer_format = adapter_answer_format(self.adapter_path) if self.adapter_path is not None else "plan"
        self.scene_format = adapter_scene_format(self.adapter_path) if self.adapter_path is not None else "text"
        if self.scene_format not in SCENE_FORMATS:
            raise ModelError(f"adapter {self.adapter_path}: unknown scene format {self.scene_format!r} "
                             f"(this planner writes {', '.join(SCENE_FORMATS)})")
        self.name = f"llama.cpp:{self.model_label}:{config.decode.mode}"
        if not llama_available():
            raise ModelError("llama-cpp-python is not installed: pip install 'jaxgrid-planner[planner]'")
        import llama_cpp

        self._llama_cpp = llama_cpp
        start = time.perf_counter()
        self.llm = self._load(llama_cpp, config, verbose)
        self.load_s = time.perf_counter() - start
        self.template = self.llm.metadata.get("tokenizer.chat_template") or CHATML
        self._bos = self._token_text(self.llm.token_bos())
        self._eos = self._token_text(self.llm.token_eos())
        self._prefix: list[int] | None = None
        self._model_sha: str | None = None
        self.warm_s = 0.0

    def _load(self, llama_cpp, config: LlamaConfig, verbose: bool):
        error = None
        hook = sys.unraisablehook
        # A failed load leaves a half-built object whose __del__ raises: keep that noise out of the CLI.
        sys.unraisablehook = lambda *_: None
        try:
            with quiet_native_stderr(not verbose):
                try:
                    return llama_cpp.Llama(
                        model_path=str(self.model_path),
                        n_ctx=config.n_ctx,
                        n_batch=config.n_batch,
                        n_threads=config.n_threads,
                        n_threads_batch=config.n_threads,
                        seed=config.seed,
                        lora_path=str(self.adapter_path) if self.adapter_path is not None else None,
                        verbose=verbose,
                    )
                except (ValueError, RuntimeError) as err:
                    error = str(err)
                gc.collect()
        finally:
            sys.unraisablehook = hook
        adapter = f" with the adapter {str(self.adapter_path)!r}" if self.adapter_path is not None else ""
        raise ModelError(f"llama.cpp cannot load {str(self.model_path)!r}{adapter}: {error}")

    @property
    def model_label(self) -> str:
        """The model file's name, with the adapter's: what the planner's name and the benchmark rows show."""
        return self.model_path.name + (f"+{self.adapter_path.name}" if self.adapter_path is not None else "")

    def prompt(self, text: str) -> list[dict]:
        """The first chat of a plan: the compact prompt with an adapter (what it was trained on), else the few-shot one."""
        return compact_messages(text, self.scene_format) if self.adapter_path is not None else plan_messages(text)

    # -- prompt --------------------------------------------------------------------------
    def _token_text(self, token: int) -> str:
        if token < 0:
            return ""
        return self.llm.detokenize([token], special=True).decode("utf-8", errors="ignore")

    def render(self, messages: list[dict]) -> str:
        thinking = self.config.thinking and self.config.decode.mode == "free"
        return render_chat(self.template, messages, True, thinking, self._bos, self._eos)

    def tokens(self, messages: list[dict]) -> list[int]:
        return chat_tokens(self.llm, messages, self.config.thinking and self.config.decode.mode == "free")

    def warm_up(self) -> None:
        """Evaluate the shared prompt prefix once (the common start of any two plan prompts)."""
        if self._prefix is not None:
            return
        start = time.perf_counter()
        a, b = (self.tokens(self.prompt(scene_text(s))) for s in EXAMPLE_SCENES[:2])
        n = 0
        while n < min(len(a), len(b)) - 1 and a[n] == b[n]:
            n += 1
        self._prefix = a[:n]
        self.llm.reset()
        self.llm.eval(self._prefix)
        self.warm_s = time.perf_counter() - start

    def forget_warm_state(self) -> None:
        """Drop the warm prefix (the next plan pays for the system prompt again): to measure cold latency."""
        self._prefix = None
        self.llm.reset()

    def _rewind(self) -> None:
        """Back to the warm prefix: later KV entries are dropped, the prefix's are reused bit for bit."""
        self.warm_up()
        n = len(self._prefix)
        if self.llm.n_tokens >= n and list(self.llm.input_ids[:n]) == self._prefix:
            self.llm.n_tokens = n
        else:  # something else used the context: evaluate the prefix again
            self.llm.reset()
            self.llm.eval(self._prefix)

    # -- generation ------------------------------------------------------------------------
    def check_grammar(self, grammar: str) -> None:
        """Raise GrammarError unless llama.cpp's own parser accepts `grammar` (never crashes)."""
        sampler = self._llama_cpp.llama_sampler_init_grammar(self.llm._model.vocab, grammar.encode("utf-8"), b"root")
        if not sampler:
            raise GrammarError("llama.cpp rejected the grammar")
        self._llama_cpp.llama_sampler_free(sampler)

    def generate(self, messages: list[dict], language: PlanLanguage | None) -> Generation:
        """One answer: unconstrained, or constrained to `language` by the configured decoder."""
        tokens = self.tokens(messages)
        if len(tokens) + self.config.max_tokens > self.config.n_ctx:
            raise BackendError(f"the prompt ({len(tokens)} tokens) does not fit n_ctx={self.config.n_ctx}")
        if language is not None and self.config.decoder == "choices":
            return self._generate_choices(tokens, language)
        llama_grammar = None
        if language is not None:
            grammar = to_gbnf(language, reach=self.answer_format == "reach")
            self.check_grammar(grammar)
            llama_grammar = self._llama_cpp.LlamaGrammar.from_string(grammar, verbose=False)
        self._rewind()
        out = self.llm.create_completion(
            prompt=tokens,
            max_tokens=self.config.max_tokens,
            temperature=self.config.temperature,
            top_k=1 if self.config.temperature == 0 else 40,
            top_p=1.0,
            min_p=0.0,
            repeat_penalty=1.0,
            seed=self.config.seed,
            grammar=llama_grammar,
        )
        return Generation(text=out["choices"][0]["text"], tokens=int(out["usage"]["completion_tokens"]))

    def _generate_choices(self, tokens: list[int], language: PlanLanguage) -> Generation:
        """Greedy decoding over the language's token trie: the model is only run where it has a choice.

        At each line the allowed continuations ("n. <step>\\n", or "n. <mission>" and
        end-of-text) are tokenized; tokens all candidates share are appended unread,
        and where they differ the model's logits pick the best next token among them.
        Pending tokens are evaluated in one batch just before the next choice, and never
        if no choice follows, so a plan the language forces costs no model time. This is
        greedy constrained decoding restricted to each string's own tokenization (a GBNF
        sampler may also take other spellings of the same text). An adapter that writes a
        reach line (planner/reach.py) chooses it the same way first, one room at a time.
        """
        if self.config.temperature != 0:
            raise ValueError("the choices decoder is greedy: use temperature 0 or decoder='gbnf'")
        self._rewind()
        eos = self.llm.token_eos()
        pending = list(tokens[len(self._prefix) :])
        answer, lines, decisions = [], [], 0

        def choose(options: dict):
            """The value of the option (token tuple -> value) the model's logits pick, its tokens appended."""
            nonlocal pending, decisions
            alive, pos = list(options), 0
            while len(alive) > 1:
                heads = {option[pos] for option in alive if pos < len(option)}
                if len(heads) > 1:
                    self.llm.eval(pending)
                    pending = []
                    logits = self._last_logits()
                    head = max(sorted(heads), key=lambda token: logits[token])
                    decisions += 1
                else:
                    head = heads.pop()
                pending.append(head)
                alive = [option for option in alive if pos < len(option) and option[pos] == head]
                pos += 1
            chosen = alive[0]
            pending.extend(chosen[pos:])
            answer.extend(token for token in chosen if token != eos)
            return options[chosen]

        if self.answer_format == "reach":
            listed = [choose({tuple(self._encode(f"{REACH_PREFIX}{room}")): room for room in language.rooms})]
            while (room := choose({tuple(self._encode(f", {room}")): room for room in language.rooms if room not in listed}
                                  | {tuple(self._encode("\n")): None})) is not None:  # fmt: skip
                listed.append(room)
            lines.append(format_reach(listed))
        index = 0
        while True:
            step, nxt = choose(self.line_options(language, index))
            lines.append(f"{language.nodes[index].number}. {step}")
            if nxt is None:
                return Generation(text="\n".join(lines), tokens=len(answer), decisions=decisions)
            index = nxt

    def line_options(self, language: PlanLanguage, index: int) -> dict:
        """The plan lines node `index` of `language` allows, as token strings -> (step, next node or None):
        "n. <step>\\n", or the mission's "n. <mission>" and end-of-text where the plan may end there."""
        node, eos = language.nodes[index], self.llm.token_eos()
        options = {}
        if node.ends:
            options[tuple(self._encode(f"{node.number}. {language.mission}")) + (eos,)] = (language.mission, None)
        for step, nxt in node.steps:
            options.setdefault(tuple(self._encode(f"{node.number}. {step}\n")), (step, nxt))
        return options

    def _encode(self, text: str) -> list[int]:
        return self.llm.tokenize(text.encode("utf-8"), add_bos=False, special=False)

    def _last_logits(self):
        pointer = self._llama_cpp.llama_get_logits_ith(self.llm._ctx.ctx, -1)
        return np.ctypeslib.as_array(pointer, shape=(self.llm.n_vocab(),))

    # -- planning --------------------------------------------------------------------------
    def cache_key(self, text: str) -> str:
        if self._model_sha is None:
            self._model_sha = file_sha256(self.model_path)
        model_sha, prompt_version = self._model_sha, PROMPT_VERSION
        if self.adapter_path is not None:
            if self._adapter_sha is None:
                self._adapter_sha = file_sha256(self.adapter_path)
            model_sha, prompt_version = f"{model_sha}+lora:{self._adapter_sha}", COMPACT_PROMPT_VERSION
        return plan_key(
            canonical_text(text),
            parse_scene(text).mission,
            model_sha,
            prompt_version,
            grammar_for(text, self.config.decode),
            self.config.cache_params(),
        )

    def plan(self, text: str) -> PlanResult:
        """A plan for the scene text (any case). Raises SceneParseError for malformed text only."""
        key = self.cache_key(text) if self.cache is not None else None
        if key is not None:
            hit = self.cache.get(key)
            if hit is not None:
                return hit
        result = decode(self.generate, text, self.config.decode, prompt=self.prompt)
        if key is not None:
            self.cache.put(key, result)
        return result

    def with_decode(self, decode_config: DecodeConfig) -> "LlamaCppPlanner":
        """The same loaded model under other decoding settings (shares the model and its warm prefix)."""
        self.warm_up()
        other = object.__new__(LlamaCppPlanner)
        other.__dict__.update(self.__dict__)
        other.config = replace(self.config, decode=decode_config)
        other.name = f"llama.cpp:{self.model_label}:{decode_config.mode}"
        return other
