"""The strict loader of typed JSON: :func:`from_dict` builds a (nested) dataclass from a JSON object,
refusing unknown keys, missing required fields and wrong types with a one-line
:class:`~pbomac.errors.ConfigError` that names the field's path (``benchmarks[2].config``).

The field types it reads: ``bool``, ``int`` (an integral float such as ``3.0`` too), ``float`` (an
integer becomes a float: a config's ``8`` is written back ``8.0``), :data:`Number` (a number kept
as written), ``str``, ``dict``, ``tuple`` / ``list`` (bare: any elements; ``tuple[X, ...]``,
``list[X]``, ``tuple[X, Y]``: each element read as its type), nested dataclasses, ``enum.Enum``
subclasses (by value) and unions, ``X | None`` among them (the first member that takes the value).

Jax-free, so the experiment records (:mod:`pbomac.running.records`, :mod:`pbomac.running.spec`)
load without the learners; the run configs (:mod:`pbomac.running.config`) load through it too.
"""

from __future__ import annotations

import dataclasses
import enum
import re
import types
import typing

from pbomac.errors import ConfigError

_AS_WRITTEN = "a JSON number kept as written"
# A number field of a record that is written back: an integer stays an int (a JSON ``3`` is
# written ``3``, not ``3.0``), so a record reads back to the same JSON, byte for byte. Config fields
# are ``float`` instead: their values are normalised (``8`` becomes ``8.0`` in config.json).
Number: typing.TypeAlias = typing.Annotated[float, _AS_WRITTEN]


class _Refused(TypeError):
    """A value refused with a message that names it (an enum's unknown value): shown as it is."""


def shown_key(key: str) -> str:
    """``key`` as an error message shows it: as it is if it looks like a field path
    (``benchmarks[2].id``), else quoted (a key with a line break or other odd characters keeps
    the message on one line)."""
    return key if re.fullmatch(r"[\w.+\[\]-]+", key) else repr(key)


def from_dict(cls, data: dict, where: str = ""):
    """Build dataclass ``cls`` from ``data``, rejecting unknown keys, missing required fields and
    wrong types (``where``: the path of ``data`` in an enclosing object, ``"benchmarks[2]."``)."""
    hints = typing.get_type_hints(cls, include_extras=True)
    fields = dataclasses.fields(cls)
    names = {f.name for f in fields}
    unknown = sorted(set(data) - names)
    if unknown:
        shown = ", ".join(shown_key(where + u) for u in unknown)
        raise ConfigError(f"unknown config field(s) {shown}; known: {', '.join(sorted(names))}")
    missing = [
        f.name
        for f in fields
        if f.init
        and f.name not in data
        and f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        raise ConfigError(f"missing config field(s) {', '.join(where + m for m in missing)}")
    kwargs = {k: coerce(hints[k], v, where + k) for k, v in data.items()}
    return cls(**kwargs)


def coerce(tp, value, path: str):
    """``value`` read as type ``tp`` (the types are this module's docstring); a wrong one is a
    one-line :class:`~pbomac.errors.ConfigError` naming the field ``path`` and the value."""
    try:
        return _convert(tp, value, path)
    except TypeError as exc:
        text = str(exc) if isinstance(exc, _Refused) else f"{exc}, got {value!r}"
        raise ConfigError(f"config field {path}: {text}") from None


def _convert(tp, value, path: str):
    """``value`` as ``tp``: a ``TypeError`` when ``value`` itself has the wrong type (a union tries
    its next member), a ``ConfigError`` from inside it (an element, a nested record's field)."""
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        base, *meta = typing.get_args(tp)
        if base is float and _AS_WRITTEN in meta:  # Number
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise TypeError("expected a number")
            return value
        return _convert(base, value, path)
    if origin is typing.Union or origin is types.UnionType:
        return _union(typing.get_args(tp), value, path)
    if tp is type(None):
        if value is not None:
            raise TypeError("expected null")
        return None
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise TypeError("expected an object")
        return from_dict(tp, value, f"{path}.")
    if origin is None and isinstance(tp, type) and issubclass(tp, enum.Enum):
        return _member(tp, value)
    if tp is bool:
        if not isinstance(value, bool):
            raise TypeError("expected true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise TypeError("expected an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TypeError("expected a number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise TypeError("expected a string")
        return value
    if tp is dict or origin is dict:
        if not isinstance(value, dict):
            raise TypeError("expected an object")
        return dict(value)
    if tp in (tuple, list) or origin in (tuple, list):
        return _sequence(tp, origin or tp, value, path)
    raise ConfigError(f"config field {path}: unsupported type {tp}")


def _sequence(tp, kind: type, value, path: str):
    """A JSON list as ``tp``: a tuple or list (``kind``), each element read as its type, its path
    ``path[i]``."""
    if not isinstance(value, (list, tuple)):
        raise TypeError("expected a list")
    args = typing.get_args(tp)
    if not args:  # a bare tuple or list: its elements as they are
        items = list(value)
    elif kind is list or (len(args) == 2 and args[1] is Ellipsis):
        items = [coerce(args[0], v, f"{path}[{i}]") for i, v in enumerate(value)]
    else:  # a fixed-length tuple
        if len(value) != len(args):
            raise TypeError(f"expected a list of {len(args)}")
        items = [coerce(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True))]
    return tuple(items) if kind is tuple else items


def _member(tp: type[enum.Enum], value) -> enum.Enum:
    """The member of enum ``tp`` whose value is ``value`` (of the same type: ``true`` is not ``1``)."""
    if isinstance(value, tp):
        return value
    for member in tp:
        if type(member.value) is type(value) and member.value == value:
            return member
    what = re.sub(r"(?<=[a-z0-9])(?=[A-Z])", " ", tp.__name__).lower()  # TrialStatus -> trial status
    raise _Refused(f"unknown {what} {value!r}; known: {', '.join(str(m.value) for m in tp)}")


def _union(members: tuple, value, path: str):
    """``value`` as the first of ``members`` that takes it. Refused by all: ``expected float or
    null`` (a list is ``a list``); an enum's own message when it is the one member besides null."""
    refusals = []
    for member in members:
        try:
            return _convert(member, value, path)
        except TypeError as exc:
            refusals.append((member, exc))
    others = [exc for member, exc in refusals if member is not type(None)]
    if value is not None and len(others) == 1 and isinstance(others[0], _Refused):
        raise others[0]
    raise TypeError(f"expected {' or '.join(_name(m) for m in members)}")


def _name(tp) -> str:
    """A union member as its refusal names it: ``null``, ``a list``, else the type's name."""
    if tp is type(None):
        return "null"
    if typing.get_origin(tp) is typing.Annotated:
        return _name(typing.get_args(tp)[0])
    if tp in (tuple, list) or typing.get_origin(tp) in (tuple, list):
        return "a list"
    return getattr(tp, "__name__", str(tp))


__all__ = ["Number", "coerce", "from_dict", "shown_key"]
