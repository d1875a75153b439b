"""The run directory: its files, its lock, resume checks and the metrics log.

A run directory holds ``config.json`` (the resolved config), ``metrics.csv`` (losses, every
complexity term and evaluation returns over steps), ``checkpoint.npz`` (what ``evaluate``
reloads and a killed run resumes from), ``curve.png`` and ``summary.json``; while a process
trains into it, also ``.lock`` (that process's PID and host).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import socket
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from pbomac.errors import PbomacError, RunDirError, RunLocked
from pbomac.io import read_json_object, write_json, write_text
from pbomac.running.config import TrainConfig, config_from_json, flat_fields, to_dict

CONFIG_FILE, METRICS_FILE, CHECKPOINT_FILE = "config.json", "metrics.csv", "checkpoint.npz"
SUMMARY_FILE, CURVE_FILE, LOCK_FILE = "summary.json", "curve.png", ".lock"
TENSORBOARD_DIR = "tensorboard"  # the run directory's TensorBoard event files (--log tensorboard)


class TensorBoardSink:
    """Every value :class:`MetricsLog` writes, also as a TensorBoard scalar (tag = its
    ``metrics.csv`` column, step = the row's meta-step) in ``RUN/tensorboard/`` (tensorboardX, the
    ``tensorboard`` extra); each value once, also across a resume."""

    def __init__(self, folder: Path):
        try:
            from tensorboardX import SummaryWriter
        except ImportError:
            raise PbomacError("--log tensorboard needs tensorboardX: pip install 'pbomac[tensorboard]'") from None
        self.writer = SummaryWriter(logdir=str(folder), flush_secs=10)

    def emit(self, step: int, values: dict) -> None:
        for tag, value in values.items():
            if value is not None and math.isfinite(float(value)):
                self.writer.add_scalar(tag, float(value), global_step=int(step))
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


class MetricsLog:
    """Rows of metrics kept in memory and rewritten atomically to ``metrics.csv`` (and, with a
    ``sink``, each new value also sent there: :class:`TensorBoardSink`)."""

    def __init__(self, path: Path, rows: list[dict] | None = None):
        self.path = path
        self.rows = rows or []
        self.sink: TensorBoardSink | None = None
        self._sent = [set(r) for r in self.rows]  # the values of rows read back were sent before

    @classmethod
    def load(cls, path: Path, max_step: int) -> "MetricsLog":
        if not path.exists():
            return cls(path)
        with open(path, newline="") as fh:
            rows: list[dict[str, Any]] = [
                {k: (float(v) if v not in ("", None) else None) for k, v in row.items()} for row in csv.DictReader(fh)
            ]
        rows = [{**r, "step": int(r["step"])} for r in rows if r.get("step") is not None]
        return cls(path, [r for r in rows if r["step"] <= max_step])

    def append(self, row: dict) -> None:
        self.rows.append(row)

    def update_last(self, values: dict) -> None:
        self.rows[-1].update(values)

    def write(self) -> None:
        if self.sink is not None:
            self._sent += [set() for _ in range(len(self.rows) - len(self._sent))]
            for row, sent in zip(self.rows, self._sent, strict=True):
                new = {k: v for k, v in row.items() if k != "step" and k not in sent}
                if new:
                    self.sink.emit(row["step"], new)
                    sent.update(new)
        columns = ["step"]
        for row in self.rows:
            columns += [k for k in row if k not in columns]
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=columns)
        writer.writeheader()
        for row in self.rows:
            writer.writerow({k: ("" if row.get(k) is None else row[k]) for k in columns})
        write_text(self.path, buf.getvalue())


def check_run_files(run: Path) -> None:
    """One-line errors for a run directory's ``config.json``, ``summary.json`` and ``metrics.csv``
    when present but unreadable (training reads them on resume, evaluation reads the last two)."""
    for name in (CONFIG_FILE, SUMMARY_FILE):
        if (run / name).exists():
            read_json_object(run / name, "run file", RunDirError)
    metrics = run / METRICS_FILE
    if metrics.exists():
        try:
            with open(metrics, newline="") as fh:
                for row in csv.DictReader(fh):
                    for value in row.values():
                        if value not in ("", None):
                            float(value)
                    if row.get("step") not in ("", None):
                        int(float(row["step"]))
        except (ValueError, TypeError, OverflowError, csv.Error, UnicodeDecodeError) as exc:
            raise RunDirError(
                f"{metrics}: unreadable metrics ({type(exc).__name__}: {exc}); delete or "
                f"repair it (it only holds the training curve)"
            ) from None


def _resolved(cfg: TrainConfig) -> dict:
    from pbomac.data import resolve_data_ref

    d = to_dict(cfg)
    d["data"] = resolve_data_ref(cfg.data) if cfg.data else ""  # minari:NAME stays as it is
    return d


def config_differences(old: dict, new: dict) -> list[str]:
    """``"field: old -> new"`` for every (dotted) field but ``steps`` that differs."""
    a, b = flat_fields(old), flat_fields(new)
    missing = object()
    shown = lambda v: "(missing)" if v is missing else json.dumps(v)  # noqa: E731
    return [
        f"{k}: {shown(a.get(k, missing))} -> {shown(b.get(k, missing))}"
        for k in sorted(set(a) | set(b))
        if k != "steps" and a.get(k, missing) != b.get(k, missing)
    ]


def _check_resumable(out: Path, meta: dict, resolved: dict) -> int:
    """The checkpoint's step, if ``resolved`` may resume the run of checkpoint metadata ``meta``."""
    try:
        previous = to_dict(config_from_json(meta["config"]))  # a run of the earlier layout compares field by field
    except PbomacError:
        previous = meta["config"]
    diffs = config_differences(previous, resolved)
    if diffs:
        listed = "; ".join(diffs[:6]) + (f"; and {len(diffs) - 6} more" if len(diffs) > 6 else "")
        raise RunDirError(f"{out}: holds a run with a different config ({listed}); choose another --out or remove it")
    start = int(meta["step"])
    if resolved["steps"] < start:
        raise RunDirError(
            f"{out}: its checkpoint is at step {start}, beyond --steps {resolved['steps']}; "
            f"resume with --steps >= {start}, or choose another --out"
        )
    return start


def _live_owner(path: Path) -> str | None:
    """Who holds lock file ``path`` (``"PID 123"``), or ``None`` if its process is gone."""
    try:
        words = path.read_text().split()
        age = time.time() - path.stat().st_mtime
    except FileNotFoundError:
        return None
    if not words or not words[0].isdigit():
        return "an unknown process" if age < 10 else None  # being written, or garbage left behind
    pid, host = int(words[0]), words[1] if len(words) > 1 else socket.gethostname()
    if host != socket.gethostname():
        return f"PID {pid} on host {host}"  # cannot check another host: assume it runs
    if pid == os.getpid():
        return None  # left by an earlier process with this PID
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return None
    except PermissionError:
        pass  # alive, another user's
    return f"PID {pid}"


def lock_holder(out: Path) -> str | None:
    """Who is training into run directory ``out`` now (``"PID 123"``), or ``None``."""
    return _live_owner(out / LOCK_FILE)


@contextmanager
def run_lock(out: Path):
    """Hold ``out/.lock`` (created with ``O_EXCL``, holding this PID and host) while training into
    ``out``; a lock whose process is gone is taken over, a live one raises :class:`RunDirError`."""
    path = out / LOCK_FILE
    me = f"{os.getpid()} {socket.gethostname()}"
    for _ in range(3):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            owner = _live_owner(path)
            if owner:
                raise RunLocked(
                    f"{out}: {owner} is training into it (lock {path}); wait for it, or remove "
                    f"the lock if that process is gone"
                ) from None
            path.unlink(missing_ok=True)  # stale
            continue
        with os.fdopen(fd, "w") as fh:
            fh.write(me + "\n")
        break
    else:
        raise RunDirError(f"{out}: could not take the lock {path}")
    try:
        yield
    finally:
        try:
            if path.read_text().strip() == me:
                path.unlink()
        except OSError:  # gone, or a folder made read-only: the error that ended the run is the one to show
            pass  # a lock left behind names this (then dead) process, and the next run takes it over


def remove_stale_temp_files(out: Path) -> list[str]:
    """Delete the temporary files (``.NAME.XXXX.tmp``, :func:`pbomac.io.atomic_path`) an interrupted
    write left in ``out``; returns their names."""
    stale = [p for p in out.iterdir() if p.name.startswith(".") and p.name.endswith(".tmp") and p.is_file()]
    for p in stale:
        p.unlink(missing_ok=True)
    return [p.name for p in stale]


def finish_run(out: Path, summary: dict, metrics: MetricsLog) -> None:
    write_json(out / SUMMARY_FILE, summary)
    from pbomac.running.plot import plot_curve

    plot_curve(metrics.rows, summary, out / CURVE_FILE)
