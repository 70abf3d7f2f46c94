"""The host side every trainer shares (PPO, PBT, distillation): the run folder and the loop
around the jitted core.

`RunFolder`: resume from the newest valid checkpoint (corrupt newer steps set aside) or refuse a
folder that already holds one, drop CSV rows a killed run logged after its checkpoint and torn
rows, keep the CSVs of a run that saved no checkpoint as `<name>.bak`, write config.json with
the run's metadata (git commit, package versions), append whole CSV rows (fsynced) and, with
`tensorboard=True` (the `--tensorboard` flag; tensorboardX, the `tb` extra), the same rows as
TensorBoard scalars in `<out>/tb/`.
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
import errno
import importlib.metadata
import io
import json
import os
import platform
import signal
import subprocess
import tempfile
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


TB_DIR = "tb"
TB_MISSING = "--tensorboard needs tensorboardX: pip install 'jaxgrid-planner[tb]' (or pip install tensorboardX)"


def scalar_writer_class():
    """tensorboardX's SummaryWriter, imported only when asked for; ValueError (exit 2 in the CLIs) without it."""
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        raise ValueError(TB_MISSING) from None
    return SummaryWriter


class ScalarRows:
    """CSV rows as TensorBoard scalars: every numeric field but the step field, tagged `<csv name>/<field>`
    (`<csv name>/<series><value>/<field>` when rows of one step differ by a `series` field, e.g. PBT's agent)."""

    def __init__(self, writer, prefix: str, step_field: str, series_field: str | None = None):
        self.writer, self.prefix, self.step_field, self.series_field = writer, prefix, step_field, series_field

    def write(self, rows):
        for row in rows:
            step = int(float(row[self.step_field]))
            prefix = self.prefix
            if self.series_field is not None:
                prefix = f"{prefix}/{self.series_field}{row[self.series_field]}"
            for name, value in row.items():
                if name in (self.step_field, self.series_field):
                    continue
                try:
                    number = float(value)
                except (TypeError, ValueError):  # an empty or text cell has no scalar
                    continue
                self.writer.add_scalar(f"{prefix}/{name}", number, step)
        self.writer.flush()


class CsvLog:
    """An append-only CSV: the header when the file is new, then whole rows, each `write` one
    write call, flushed and fsynced (a crash leaves at most one torn last row, which `cut_csv`
    drops on resume). `enabled=False` (a process other than 0) writes nothing. `scalars`
    (a ScalarRows) also gets every row written."""

    def __init__(self, path: Path, fields, enabled: bool = True, scalars: ScalarRows | None = None):
        self.path, self.fields, self.enabled, self.scalars = path, tuple(fields), enabled, scalars
        self._file = open(path if enabled else os.devnull, "a", newline="")
        if enabled and path.stat().st_size == 0:
            self._append(lambda w: w.writeheader())

    def _append(self, fill):
        text = io.StringIO()
        fill(csv.DictWriter(text, self.fields))
        self._file.write(text.getvalue())
        self._file.flush()
        if self.enabled:
            os.fsync(self._file.fileno())

    def write(self, *rows: dict):
        self._append(lambda w: w.writerows(rows))
        if self.enabled and self.scalars is not None:
            self.scalars.write(rows)

    def close(self):
        self._file.close()


class RunFolder:
    """One run's output folder. `lead` is False on every process but 0 (those write no files).
    `tensorboard=True` checks now that tensorboardX is importable (ValueError if not) and writes
    every CSV's rows to `<out>/tb/` too."""

    def __init__(self, out: str | os.PathLike, tag: str, lead: bool = True, log=print, tensorboard: bool = False):
        self.out, self.tag, self.lead, self.log = Path(out), tag, lead, log
        self._csvs: list[CsvLog] = []
        self._writer_class = scalar_writer_class() if tensorboard else None
        self._writer = None
        self._purge_step: int | None = None  # set by cut_csv: TensorBoard hides the killed run's later events

    def check_writable(self):
        """Fail now, before any compiling, when the folder cannot be written: try a scratch file in
        it (or, while it does not exist, in its nearest existing parent, creating nothing)."""
        if not self.lead:
            return
        probe = self.out
        while not probe.exists() and probe != probe.parent:
            probe = probe.parent
        try:
            if not probe.is_dir():
                raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR))
            with tempfile.TemporaryFile(dir=probe):
                pass
        except OSError as e:
            raise ValueError(f"--out {self.out} is not writable: {e.strerror or e}"
                             + (f" ({probe})" if probe != self.out else "")) from None

    def resume_step(self) -> Path:
        """The newest valid checkpoint to resume from, or a CheckpointError naming the folder. Newer
        steps that fail their checksums are renamed `corrupt-<step>` with a one-line warning."""
        step_dir = ckpt.resume_step_dir(self.out)
        _, skipped = ckpt.newest_valid_step(self.out)
        if skipped:
            more = f" and {len(skipped) - 1} more corrupt step(s)" if len(skipped) > 1 else ""
            self.log(f"{self.tag} warning: {skipped[0][1]}{more}; resuming from step {step_dir.name}, "
                     f"the newest valid one (corrupt steps are renamed corrupt-<step>)")  # fmt: skip
            if self.lead:
                for bad, _ in skipped:
                    ckpt.set_aside(bad)
        return step_dir

    def start_fresh(self, csv_names=(), also_refuse=()):
        """Refuse a folder that holds checkpoints (or any of the subfolders `also_refuse`), then
        clear the CSVs `csv_names` a previous attempt may have left: one without rows is removed,
        one with rows (a run stopped before its first checkpoint) is renamed `<name>.bak`
        (`<name>.bak.1`, ... when taken) with a one-line note, never deleted."""
        if ckpt.latest_step_dir(self.out) is not None or any((self.out / d).exists() for d in also_refuse):
            raise ckpt.CheckpointError(
                f"{self.out} already holds checkpoints; pass --resume to continue it or choose another --out"
            )
        if self.lead:
            self.out.mkdir(parents=True, exist_ok=True)
            for name in csv_names:
                self._set_aside_csv(self.out / name)

    def _set_aside_csv(self, path: Path):
        if not path.exists():
            return
        with open(path, "rb") as f:
            has_rows = len(f.read().splitlines()) > 1
        if not has_rows:
            path.unlink()
            return
        target, n = path.with_name(path.name + ".bak"), 1
        while target.exists():
            target, n = path.with_name(f"{path.name}.bak.{n}"), n + 1
        path.rename(target)
        self.log(f"{self.tag} {path} holds rows of an earlier run that saved no checkpoint; kept as {target.name}")

    def cut_csv(self, name: str, column: str, last: float):
        """Drop the rows of `name` whose `column` exceeds `last` (what a killed run logged after its
        checkpoint) and any torn or garbled row, with a one-line warning for those."""
        self._purge_step = int(last) + 1
        if self.lead:
            torn = curves.truncate_rows(self.out / name, column, last)
            if torn:
                lines = ", ".join(map(str, torn[:3])) + (", ..." if len(torn) > 3 else "")
                self.log(f"{self.tag} warning: {self.out / name}: dropped {len(torn)} torn or garbled row(s) "
                         f"(line {lines})")  # fmt: skip

    def write_config(self, config: dict):
        """config.json: the run's configuration and `run_metadata()`."""
        if self.lead:
            self.out.mkdir(parents=True, exist_ok=True)
            (self.out / "config.json").write_text(json.dumps(dict(config, run=run_metadata()), indent=2))

    def csv(self, name: str, fields, step: str | None = None, series: str | None = None) -> CsvLog:
        """The CSV `name`; with tensorboard, its rows also become scalars at the step in column `step`
        (resumed runs: the column `cut_csv` cut at, so TensorBoard drops the same rows), split by `series`."""
        scalars = None
        if self._writer_class is not None and self.lead:
            if step is None:
                raise ValueError(f"{name}: a TensorBoard log needs the CSV's step column")
            if self._writer is None:
                # the suffix keeps a resumed run's file from replacing one opened in the same second
                self._writer = self._writer_class(str(self.out / TB_DIR), purge_step=self._purge_step,
                                                  filename_suffix=f".{time.time_ns()}")  # fmt: skip
            scalars = ScalarRows(self._writer, Path(name).stem, step, series)
        log = CsvLog(self.out / name, fields, self.lead, scalars)
        self._csvs.append(log)
        return log

    def close(self):
        for c in self._csvs:
            c.close()
        self._csvs.clear()
        if self._writer is not None:
            self._writer.close()
            self._writer = None


PLOT_SECONDS = 60.0  # the least time between two redraws of a run's curve PNG beside its periodic checkpoints


class HostLoop:
    """Stop conditions, log, checkpoint and plot timers, speed and ETA of one training loop.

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
        self.saved_at: int | None = None  # the step of the last periodic checkpoint
        self.last_plot: float | None = None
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
        the final save is the trainer's); resets the timer and records the step when it says yes."""
        now = time.perf_counter()
        if now - self.last_ckpt >= self.ckpt_s and self.done < self.total:
            self.last_ckpt, self.saved_at = now, self.done
            return True
        return False

    def plot_due(self) -> bool:
        """Whether to redraw the curve's PNG beside a periodic checkpoint: the first time, then at most every
        `PLOT_SECONDS` (a PNG takes about a second to draw, longer than a small run's update when checkpoints
        are frequent); the trainer draws it once more at the end regardless. Resets the timer when it says yes."""
        now = time.perf_counter()
        if self.last_plot is None or now - self.last_plot >= PLOT_SECONDS:
            self.last_plot = now
            return True
        return False

    def final_save_due(self, start: int) -> bool:
        """Whether the trainer's closing checkpoint has work to save: steps were done since `start` and the
        newest of them is not already the periodic checkpoint's (a signal or the time limit can stop the
        loop right after one; saving that step twice is an error)."""
        return self.done > start and self.done != self.saved_at

    @property
    def exit_code(self) -> int:
        """0, or 130 / 143 when a signal stopped the loop."""
        return EXIT_BY_SIGNAL.get(self.signal, 0) if self.signal is not None else 0
