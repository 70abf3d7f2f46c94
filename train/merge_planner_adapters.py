"""Merge planner LoRA adapters into one: the weighted sum of their updates ("a LoRA soup").

    python train/merge_planner_adapters.py --out merged.gguf A.gguf:0.45 B.gguf:0.55
    python train/merge_planner_adapters.py --out merged.gguf A.gguf:0.5 B.gguf:0.5 --rank 16   # SVD-truncated
    python train/merge_planner_adapters.py --out merged.gguf A.gguf:0.5 B.gguf:0.5 --dtype q8_0 # 8-bit, half of f16

Why: two fine-tunes of one base that each learned a different thing (planner/README.md, stages 18 and 20) can be
averaged in weight space; the merged adapter is one file llama.cpp loads like any other. Exact by default (rank =
the sum of the ranks, so the file is that much larger); `--rank` keeps the largest singular directions of each
summed update. The inputs must adapt the same linears of the same layers, of the same base (`--base`, default the
embedded model), and share their answer and scene formats, which the merged file keeps.
Exit codes: 0 written, 2 bad input (a missing or unreadable adapter, a bad weight or rank, adapters that differ).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __package__ in (None, ""):  # `python train/merge_planner_adapters.py`: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

EXIT_USAGE = 2


def parse_part(text: str) -> tuple[Path, float]:
    """`FILE:WEIGHT` -> (path, weight)."""
    path, sep, weight = text.rpartition(":")
    try:
        if not sep or not path:
            raise ValueError
        return Path(path), float(weight)
    except ValueError:
        raise ValueError(f"an adapter is FILE:WEIGHT (e.g. a.gguf:0.5), got {text!r}") from None


def merge_files(parts: list[tuple[Path, float]], out: Path, base: str | None = None, rank: int | None = None,
                dtype: str = "f16") -> Path:
    """Read the adapters, merge them with `planner.gguf_model.merge_loras`, write `out`; returns its path."""
    from planner import gguf_model as gm
    from planner.models import adapter_answer_format, adapter_scene_format, resolve_adapter, resolve_model

    if len(parts) < 2:
        raise ValueError(f"merging needs at least two adapters, got {len(parts)}")
    model = resolve_model(base)
    paths = [resolve_adapter(path, model) for path, _ in parts]  # a GGUF file, or "default": the committed one
    if None in paths:
        raise ValueError(f"every part must name an adapter file, got {[str(path) for path, _ in parts]}")
    formats = {(adapter_answer_format(path), adapter_scene_format(path)) for path in paths}
    if len(formats) > 1:
        raise ValueError(f"the adapters were trained on different prompt formats (answer, scene): {sorted(formats)}")
    hp = gm.read_hparams(gm.open_reader(model))
    loras = [gm.read_lora_adapter(path, hp) for path in paths]
    spec, params = gm.merge_loras(loras, [w for _, w in parts], rank=rank)
    answer_format, scene_format = formats.pop()
    return gm.write_lora_adapter(out, hp, spec, params, dtype=dtype, answer_format=answer_format, scene_format=scene_format)

def main(argv=None) -> int:
    from planner.gguf_model import ADAPTER_DTYPES

    p = argparse.ArgumentParser(prog="train/merge_planner_adapters.py", description=__doc__.split("\n\n")[0])
    p.add_argument("parts", nargs="+", metavar="FILE:WEIGHT", help="an adapter file (or 'default', the committed one) and its weight; two or more")
    p.add_argument("--out", required=True, help="the merged adapter to write (.gguf)")
    p.add_argument("--rank", type=int, default=None, help="truncate each merged update to this rank (default: exact)")
    p.add_argument("--dtype", default="f16", choices=ADAPTER_DTYPES,
                   help="how the merged file stores A and B (default f16; q8_0 needs a rank that is a multiple of 32)")
    p.add_argument("--base", default=None, help="the base GGUF model the adapters were trained on (default: the embedded model)")
    args = p.parse_args(argv)
    try:
        out = merge_files([parse_part(t) for t in args.parts], Path(args.out), base=args.base, rank=args.rank, dtype=args.dtype)
    except (ValueError, OSError) as e:  # ModelError and GGUFModelError are ValueErrors
        print(f"error: {str(e).splitlines()[0] if str(e) else type(e).__name__}", file=sys.stderr)
        return EXIT_USAGE
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
