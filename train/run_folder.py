"""The host side every trainer shares (PPO, PBT, distillation): the run folder and the loop
around the jitted core.

`RunFolder`: resume from the newest checkpoint or refuse a folder that already holds one,
drop CSV rows a killed run logged after its checkpoint, write config.json with the run's
metadata (git commit, package versions), append whole CSV rows.
`HostLoop`: the stop conditions (done, time limit, SIGINT / SIGTERM), when to log and
checkpoint, and the progress line's speed and ETA (the first call, which compiles, is not
timed). A trainer's loop body stays its own; the bookkeeping around it is this module.

Exit codes of the training CLIs: 0 done (or stopped by --time-limit, resumable), 1 training
diverged, 2 bad input, 130 stopped by SIGINT (Ctrl-C), 143 stopped by SIGTERM; a stopped run
has saved a checkpoint and --resume continues it.
"""

from __future__ import annotations

import csv
import datetime
import importlib.metadata
import json
import os
import platform
import signal
import subprocess
import time
from pathlib import Path

from train import checkpoint as ckpt
from train import curves

EXIT_DIVERGED, EXIT_USAGE = 1, 2
EXIT_BY_SIGNAL = {signal.SIGINT: 130, signal.SIGTERM: 143}
PACKAGES = ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "numpy")


class TrainingDiverged(RuntimeError):
    """A non-finite loss: the run stops and its last checkpoint is kept."""


def run_metadata() -> dict:
    """Where and with what a run was made: git commit (when in a git checkout), package versions, host, time."""
    root = Path(__file__).resolve().parent.parent
    try:
        proc = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        commit = proc.stdout.strip() if proc.returncode == 0 else None
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                                    capture_output=True, text=True, timeout=10).stdout.strip()) if commit else None
    except (OSError, subprocess.SubprocessError):
        commit = dirty = None
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return dict(git_commit=commit, git_dirty=dirty, python=platform.python_version(), packages=versions,
                host=platform.node(), started=datetime.datetime.now().isoformat(timespec="seconds"))


class CsvLog:
    """An append-only CSV: the header when the file is new, then whole rows, flushed one by one.
    `enabled=False` (a process other than 0) writes nothing."""

    def __init__(self, path: Path, fields, enabled: bool = True):
        self.path, self.fields = path, tuple(fields)
        self._file = open(path if enabled else os.devnull, "a", newline="")
        self._writer = csv.DictWriter(self._file, self.fields)
        if enabled and path.stat().st_size == 0:
            self._writer.writeheader()

    def write(self, *rows: dict):
        self._writer.writerows(rows)
        self._file.flush()

    def close(self):
        self._file.close()


class RunFolder:
    """One run's output folder. `lead` is False on every process but 0 (those write no files)."""

    def __init__(self, out: str | os.PathLike, tag: str, lead: bool = True, log=print):
        self.out, self.tag, self.lead, self.log = Path(out), tag, lead, log
        self._csvs: list[CsvLog] = []

    def resume_step(self) -> Path:
        """The newest checkpoint to resume from, or a CheckpointError naming the folder."""
        return ckpt.resume_step_dir(self.out)

    def start_fresh(self, csv_names=(), also_refuse=()):
        """Refuse a folder that holds checkpoints (or any of the subfolders `also_refuse`), then
        remove the CSVs `csv_names` a previous attempt may have left."""
        if ckpt.latest_step_dir(self.out) is not None or any((self.out / d).exists() for d in also_refuse):
            raise ckpt.CheckpointError(
                f"{self.out} already holds checkpoints; pass --resume to continue it or choose another --out"
            )
        if self.lead:
            self.out.mkdir(parents=True, exist_ok=True)
            for name in csv_names:
                (self.out / name).unlink(missing_ok=True)

    def cut_csv(self, name: str, column: str, last: float):
        """Drop the rows of `name` whose `column` exceeds `last`: what a killed run logged after its checkpoint."""
        if self.lead:
            curves.truncate_rows(self.out / name, column, last)

    def write_config(self, config: dict):
        """config.json: the run's configuration and `run_metadata()`."""
        if self.lead:
            self.out.mkdir(parents=True, exist_ok=True)
            (self.out / "config.json").write_text(json.dumps(dict(config, run=run_metadata()), indent=2))

    def csv(self, name: str, fields) -> CsvLog:
        log = CsvLog(self.out / name, fields, self.lead)
        self._csvs.append(log)
        return log

    def close(self):
        for c in self._csvs:
            c.close()
        self._csvs.clear()


class HostLoop:
    """Stop conditions, log and checkpoint timers, speed and ETA of one training loop.

    Use as a context manager: inside it SIGINT and SIGTERM only ask the loop to stop after the
    current step (a second SIGINT interrupts at once); the previous handlers are put back on exit.
    `items` is what the speed counts (env steps, samples)."""

    def __init__(self, tag: str, total: int, done: int = 0, time_limit_s: float | None = None,
                 ckpt_minutes: float = 5.0, log_seconds: float = 10.0, log=print):  # fmt: skip
        self.tag, self.total, self.done, self.first = tag, total, done, done
        self.time_limit_s, self.ckpt_s, self.log_s, self.log = time_limit_s, 60 * ckpt_minutes, log_seconds, log
        self.t_start = self.last_log = self.last_ckpt = time.perf_counter()
        self.timed_items, self.timed_s = 0, 0.0
        self.signal: int | None = None
        self.stop_reason: str | None = None
        self._previous: dict = {}

    def __enter__(self):
        for sig in EXIT_BY_SIGNAL:
            try:
                self._previous[sig] = signal.signal(sig, self._on_signal)
            except ValueError:  # signals can only be handled in the main thread
                pass
        return self

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()
        return False

    def _on_signal(self, signum, frame):
        if signum == signal.SIGINT and self.signal == signal.SIGINT:
            raise KeyboardInterrupt  # a second Ctrl-C: stop now, without the checkpoint
        self.signal = signum

    @property
    def elapsed_s(self) -> float:
        return time.perf_counter() - self.t_start

    def running(self) -> bool:
        """False once the work is done, the time limit has passed or a signal asked to stop
        (then `stop_reason` says which, and the loop logs it)."""
        if self.done >= self.total:
            return False
        if self.signal is not None:
            self.stop_reason = signal.Signals(self.signal).name
        elif self.time_limit_s is not None and self.elapsed_s >= self.time_limit_s:
            self.stop_reason = "time limit"
        if self.stop_reason is not None:
            self.log(f"{self.tag} {self.stop_reason}: stopping after {self.done - self.first} steps of this call")
            return False
        return True

    def advance(self, steps: int, items: int, seconds: float):
        """`steps` loop steps (updates, epochs) of `items` items took `seconds`."""
        if self.done > self.first:  # the first call includes compilation
            self.timed_items, self.timed_s = self.timed_items + items, self.timed_s + seconds
        self.done += steps

    @property
    def rate(self) -> float | None:
        """Items per second after the first (compiling) call, or None before there is one."""
        return self.timed_items / self.timed_s if self.timed_s > 0 else None

    def eta(self, items_per_step: int) -> str:
        """The time left at the measured rate, e.g. 'ETA 1h02m', or '' before a rate exists."""
        if self.rate is None:
            return ""
        left = (self.total - self.done) * items_per_step / self.rate
        h, m = divmod(int(left // 60), 60)
        return f"ETA {h}h{m:02d}m" if h else f"ETA {m}m{int(left % 60):02d}s"

    def log_due(self) -> bool:
        """Whether to print a progress line now: every `log_seconds`, after the first call and at the end."""
        now = time.perf_counter()
        if now - self.last_log >= self.log_s or self.done >= self.total or self.timed_s == 0:
            self.last_log = now
            return True
        return False

    def checkpoint_due(self) -> bool:
        """Whether `ckpt_minutes` have passed since the last periodic checkpoint (never at the end:
        the final save is the trainer's); resets the timer when it says yes."""
        now = time.perf_counter()
        if now - self.last_ckpt >= self.ckpt_s and self.done < self.total:
            self.last_ckpt = now
            return True
        return False

    @property
    def exit_code(self) -> int:
        """0, or 130 / 143 when a signal stopped the loop."""
        return EXIT_BY_SIGNAL.get(self.signal, 0) if self.signal is not None else 0
