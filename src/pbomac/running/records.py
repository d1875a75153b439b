"""Typed records of an experiment: :class:`TrialStatus`, :class:`Trial` (one expanded trial),
:class:`TrialRecord` (a trial with its folder and status, one entry of ``experiment.json``'s
``trials``) and :class:`UnchosenPair`; the strict loader :func:`load_record` they share with the
spec's records (:mod:`pbomac.running.spec`).

Every record is a frozen dataclass whose ``to_json`` is the dict ``experiment.json`` has always
held (same keys, same order); :meth:`TrialRecord.from_json` reads one back, refusing unknown keys,
wrong types and unknown statuses. Records also answer ``record["key"]``, ``record.get("key")``
and ``"key" in record`` on their JSON keys (:class:`JsonView`), for callers that still read the
dict form (``cli.cmd_experiment``); new code reads the attributes.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Any, Callable

from pbomac.errors import ConfigError, PbomacError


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
    convert: dict[str, Callable[[Any, str], Any]] | None = None,
    error: type[PbomacError] = ConfigError,
    what: str = "record",
):
    """Dataclass ``cls`` from the JSON object ``data`` through :func:`pbomac.running.config.from_dict`
    (unknown keys and wrong types refused, as for configs). The fields whose types ``from_dict``
    does not read (unions, enums, nested records) are read by ``convert[name](value, where)``
    instead; they need defaults. Errors are ``error``, one line, naming ``what`` and ``where``."""
    from pbomac.running.config import from_dict

    convert = convert or {}
    at = f" {where}" if where else ""
    if not isinstance(data, dict):
        raise error(f"{what}{at}: expected a JSON object, got {data!r}")
    try:
        record = from_dict(cls, {k: v for k, v in data.items() if k not in convert})
        extra = {k: fn(data[k], f"{where}.{k}" if where else k) for k, fn in convert.items() if k in data}
        return dataclasses.replace(record, **extra) if extra else record
    except ConfigError as exc:
        raise error(f"{what}{at}: {exc}") from None
    except TypeError as exc:  # a required field missing: the dataclass's own message names it
        raise error(f"{what}{at}: {exc}") from None


def optional(tp: type) -> Callable[[Any, str], Any]:
    """A ``convert`` entry of :func:`load_record` for a field of type ``tp`` or ``null``."""

    def read(value, where: str):
        if value is None:
            return None
        if tp is float and isinstance(value, int) and not isinstance(value, bool):
            return value  # a number as written, so the record reads back to the same JSON
        if not isinstance(value, tp) or (tp is not bool and isinstance(value, bool)):
            raise ConfigError(f"field {where}: expected {tp.__name__} or null, got {value!r}")
        return value

    return read


def _status(value, where: str) -> TrialStatus:
    try:
        return TrialStatus(value)
    except ValueError:
        raise ConfigError(f"field {where}: unknown trial status {value!r}; known: {', '.join(STATUSES)}") from None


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
    seconds: float | None = None
    meta_test_return: float | None = None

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
        convert = {
            "selected": optional(dict),
            "status": _status,
            "error": optional(str),
            "seconds": optional(float),
            "meta_test_return": optional(float),
        }
        return load_record(cls, data, where, convert, error, "experiment record")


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
__all__ = ["STATUSES", "JsonView", "Record", "Trial", "TrialRecord", "TrialStatus", "UnchosenPair", "load_record"]
