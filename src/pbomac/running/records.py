"""Typed records of an experiment: :class:`TrialStatus`, :class:`Trial` (one expanded trial),
:class:`TrialRecord` (a trial with its folder and status, one entry of ``experiment.json``'s
``trials``) and :class:`UnchosenPair`; the strict loader :func:`load_record` they share with the
spec's records (:mod:`pbomac.running.spec`); and :class:`Summary` (with :class:`Returns`), the
read-only view of a run's ``summary.json`` that the aggregate and the selection metrics read.

Every record is a frozen dataclass whose ``to_json`` is the dict ``experiment.json`` has always
held (same keys, same order); :meth:`TrialRecord.from_json` reads one back through the strict
loader of the configs (:func:`pbomac.running.strict.from_dict`), refusing unknown keys, wrong types
and unknown statuses. Records also answer ``record["key"]``, ``record.get("key")``
and ``"key" in record`` on their JSON keys (:class:`JsonView`), for callers that still read the
dict form (``cli.cmd_experiment``); new code reads the attributes.
"""

from __future__ import annotations

import dataclasses
import enum
import os
from typing import Any

from pbomac.errors import ConfigError, PbomacError, RunDirError
from pbomac.running.strict import Number, coerce, from_dict


class TrialStatus(enum.StrEnum):
    """Where a trial stands; its value is what ``experiment.json`` writes."""

    PENDING = "pending"  # not run yet
    DONE = "done"  # ran in this call and finished
    SKIPPED = "skipped"  # finished before with the same config: not run again
    FAILED = "failed"  # raised, its worker died, or its finished folder holds another config
    INTERRUPTED = "interrupted"  # was pending when the experiment stopped


STATUSES = tuple(s.value for s in TrialStatus)


class JsonView:
    """Read access to a record by the keys of its ``to_json`` dict (a key left out of the JSON,
    such as an unset ``selected``, is not ``in`` the record)."""

    def to_json(self) -> dict:
        raise NotImplementedError

    def __contains__(self, key: object) -> bool:
        return key in self.to_json()

    def __getitem__(self, key: str) -> Any:
        return self.to_json()[key]

    def get(self, key: str, default: Any = None) -> Any:
        return self.to_json().get(key, default)


def load_record(
    cls,
    data: object,
    where: str,
    error: type[PbomacError] = ConfigError,
    what: str = "record",
):
    """Dataclass ``cls`` from the JSON object ``data`` through :func:`pbomac.running.strict.from_dict`
    (unknown keys, missing fields and wrong types refused, as for configs; optional fields, enums
    and nested records included). Errors are ``error``, one line, naming ``what`` and ``where``."""
    at = f" {where}" if where else ""
    if not isinstance(data, dict):
        raise error(f"{what}{at}: expected a JSON object, got {data!r}")
    try:
        return from_dict(cls, data)
    except ConfigError as exc:
        raise error(f"{what}{at}: {exc}") from None


@dataclasses.dataclass(frozen=True)
class Trial(JsonView):
    """One trial of an experiment as :func:`pbomac.running.expansion.expand_spec` builds it: its id,
    algorithm, benchmark, seed, vary point and validated config (a ``TrainConfig`` as JSON), and
    ``selected``, the point a select block chose for it (``None``: nothing chosen, left out of the
    JSON)."""

    id: str
    algo: str
    benchmark: str
    seed: int
    vary: dict
    config: dict
    selected: dict | None = None

    def trial_json(self) -> dict:
        out = {
            "id": self.id,
            "algo": self.algo,
            "benchmark": self.benchmark,
            "seed": self.seed,
            "vary": self.vary,
            "config": self.config,
        }
        if self.selected is not None:
            out["selected"] = self.selected
        return out

    def to_json(self) -> dict:
        return self.trial_json()


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrialRecord(Trial):
    """A trial with its folder (``dir``, relative to the experiment folder) and where it stands:
    ``status``, ``error`` (why it failed), ``seconds`` (its run time) and ``meta_test_return``
    (written for a trial ``done`` in this call only, as ``experiment.json`` always had it)."""

    dir: str
    status: TrialStatus = TrialStatus.PENDING
    error: str | None = None
    seconds: Number | None = None  # a number as written: the record reads back to the same JSON
    meta_test_return: Number | None = None

    @classmethod
    def of(cls, trial: Trial, dir: str, **fields) -> TrialRecord:
        """The record of ``trial`` in folder ``dir`` (pending unless ``fields`` say otherwise)."""
        return cls(**{f.name: getattr(trial, f.name) for f in dataclasses.fields(Trial)}, dir=dir, **fields)

    def to_json(self) -> dict:
        out = self.trial_json()
        out.update(dir=self.dir, status=self.status.value, error=self.error, seconds=self.seconds)
        if self.status is TrialStatus.DONE:
            out["meta_test_return"] = self.meta_test_return
        return out

    @classmethod
    def from_json(cls, data: object, where: str = "trial", error: type[PbomacError] = ConfigError) -> TrialRecord:
        """A record from its ``to_json`` dict (an entry of ``experiment.json``), strictly."""
        return load_record(cls, data, where, error, "experiment record")


@dataclasses.dataclass(frozen=True)
class UnchosenPair(JsonView):
    """A selected (algorithm, benchmark) whose setting is not chosen yet: it has no trials, and
    :func:`pbomac.running.execution.run_experiment` reports it as failed."""

    algo: str
    benchmark: str
    error: str = "no setting chosen: its validation trials did not all finish"

    @property
    def id(self) -> str:
        return f"{self.algo}/{self.benchmark}"

    @property
    def status(self) -> TrialStatus:
        return TrialStatus.FAILED

    def to_json(self) -> dict:
        return {
            "id": self.id,
            "status": self.status.value,
            "algo": self.algo,
            "benchmark": self.benchmark,
            "error": self.error,
        }


Record = TrialRecord | UnchosenPair


# --------------------------------------------------------------------------------------------
# what experiments read of a run's summary.json


@dataclasses.dataclass(frozen=True)
class Returns:
    """A returns block of ``summary.json`` (``meta_test``, ``meta_train``, ``behaviour``,
    ``random``) as experiments read it: the mean return and the tasks (``None`` when not given)."""

    return_mean: Number | None = None
    tasks: tuple | None = None
    per_task: dict | None = None  # task -> mean return (read of meta_test only)

    @property
    def worst_task(self) -> float | None:
        """The lowest per-task mean return (``None`` without per-task numbers)."""
        values = list((self.per_task or {}).values())
        numbers = [float(v) for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)]
        return min(numbers) if numbers and len(numbers) == len(values) else None


RETURN_BLOCKS = ("meta_test", "meta_train", "behaviour", "random")  # the returns blocks Summary reads


def _per_task_bounds(value, where: str) -> tuple:
    """The per-task certificates' values of ``summary.json``'s ``bound`` block (``None``: no
    bound; a row without a value is left out)."""
    if value is None:
        return ()
    rows = coerce(tuple[dict, ...], coerce(dict, value, where).get("per_task", []), f"{where}.per_task")
    return tuple(
        coerce(Number | None, r["value"], f"{where}.per_task[{i}].value") for i, r in enumerate(rows) if "value" in r
    )


@dataclasses.dataclass(frozen=True)
class Summary:
    """The fields of one run's ``summary.json`` that experiments read (the aggregate tables, the
    selection metrics), read-only: the file is written by :func:`pbomac.running.evaluation.summarize`
    and holds more, which this view leaves alone. :meth:`from_json` checks the types of what it
    reads and ignores the rest."""

    env: str | None = None
    seed: int | None = None
    steps: int | None = None
    meta_test: Returns = Returns()
    meta_train: Returns = Returns()
    behaviour: Returns = Returns()
    random: Returns = Returns()
    generalisation_gap: Number | None = None
    per_task_bounds: tuple = ()  # from bound.per_task[*].value

    @classmethod
    def from_json(cls, data: object, where: str = "summary.json", error: type[PbomacError] = RunDirError) -> Summary:
        if not isinstance(data, dict):
            raise error(f"run summary {where}: expected a JSON object, got {type(data).__name__}")
        # the part of the file this view reads: its fields (but the bounds), and of each returns
        # block the mean and the tasks (a block that is null is not given)
        read = {f.name for f in dataclasses.fields(cls)} - {"per_task_bounds"}
        picked = {k: v for k, v in data.items() if k in read and not (k in RETURN_BLOCKS and v is None)}
        for k in RETURN_BLOCKS:
            if isinstance(picked.get(k), dict):
                wanted = ("return_mean", "tasks", "per_task") if k == "meta_test" else ("return_mean", "tasks")
                picked[k] = {f: v for f, v in picked[k].items() if f in wanted}
        summary = load_record(cls, picked, where, error, "run summary")
        try:
            bounds = _per_task_bounds(data.get("bound"), "bound")
        except ConfigError as exc:
            raise error(f"run summary {where}: {exc}") from None
        return dataclasses.replace(summary, per_task_bounds=bounds) if bounds else summary

    @classmethod
    def read(cls, path: str | os.PathLike) -> Summary:
        """The ``summary.json`` at ``path`` (a missing, unreadable or damaged file is a one-line
        :class:`~pbomac.errors.RunDirError`)."""
        from pbomac.io import read_json_object

        return cls.from_json(read_json_object(path, "run summary", RunDirError), str(path))


__all__ = [
    "STATUSES",
    "JsonView",
    "Record",
    "Returns",
    "Summary",
    "Trial",
    "TrialRecord",
    "TrialStatus",
    "UnchosenPair",
    "load_record",
]
