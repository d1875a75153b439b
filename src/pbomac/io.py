"""Atomic file writes (a temporary file in the same folder, then a rename), output folders, and
JSON reads with one-line errors."""

from __future__ import annotations

import json
import os
import secrets
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any, Iterator

from pbomac.errors import RunDirError


def _new_temp_file(path: Path) -> Path:
    """Create an empty ``.NAME.XXXX.tmp`` beside ``path``, mode ``0o666 & ~umask`` like any new file
    (``tempfile.mkstemp`` would make it ``0o600``, and the rename keeps the mode)."""
    while True:
        tmp = path.parent / f".{path.name}.{secrets.token_hex(4)}.tmp"
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            return tmp
        except FileExistsError:
            continue


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path`` atomically. The file
    written there gets the user's umask (mode ``0o666 & ~umask``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        tmp_path = _new_temp_file(path)
    except OSError as exc:  # a read-only or full folder: name the file that could not be written
        raise OSError(exc.errno, f"{exc.strerror or exc} (writing {path})") from exc
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except OSError as exc:
        if exc.errno is None or exc.filename not in (None, str(tmp_path), tmp_path):
            raise
        # a write that failed (disk full, file too large, read-only) names the file it was for
        raise OSError(exc.errno, f"{exc.strerror or exc} (writing {path})") from exc
    finally:
        with suppress(OSError):
            if tmp_path.exists():
                tmp_path.unlink()


@contextmanager
def collection_lock(folder: str | os.PathLike, log=print) -> Iterator[None]:
    """Hold an exclusive lock on ``folder/.collect.lock`` while a dataset is collected into (or
    checked in) ``folder``: a second collection into the same folder, in this or another process,
    waits for the first (``log`` says so) and then finds its dataset, so two never write one folder
    at once. The operating system releases the lock of a process that dies (``flock``)."""
    import fcntl

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / COLLECT_LOCK, "a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log(f"waiting for another collection into {folder} to finish")
            fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented JSON, atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


_CREATED: list[Path] = []  # folders output_dir created in this process, deepest last
COLLECT_LOCK = ".collect.lock"  # collection_lock's file in a dataset folder


def output_dir(path: str | os.PathLike, flag: str = "--out") -> Path:
    """Create the output folder ``path`` (and its parents) before any work starts; a file in the
    way or a folder that cannot be created raises a one-line :class:`RunDirError` naming ``flag``.
    The folders it creates are remembered: :func:`remove_empty_output_dirs` takes back those a
    refused command left empty."""
    path = Path(path)
    in_the_way = next((p for p in (path, *path.parents) if p.exists() and not p.is_dir()), None)
    if in_the_way is not None:
        what = "is a file" if in_the_way == path else f"{in_the_way} is a file"
        raise RunDirError(f"{flag} {path}: {what}, not a folder; choose another {flag}")
    new = [p for p in reversed((path, *path.parents)) if not p.exists()]
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunDirError(f"{flag} {path}: cannot create the folder ({exc.strerror or exc})") from None
    _CREATED.extend(new)
    if not os.access(path, os.W_OK | os.X_OK):
        raise RunDirError(f"{flag} {path}: the folder is not writable")
    return path


def remove_empty_output_dirs() -> list[Path]:
    """Remove the folders :func:`output_dir` created in this process that are still empty, deepest
    first (a refused command leaves no empty ``--out`` behind); returns those removed."""
    removed = []
    while _CREATED:
        folder = _CREATED.pop()
        with suppress(OSError):
            if [p.name for p in folder.iterdir()] == [COLLECT_LOCK]:  # all a refused collect left
                (folder / COLLECT_LOCK).unlink()
        try:
            folder.rmdir()  # only an empty folder
            removed.append(folder)
        except OSError:
            pass
    return removed


def one_line(exc: BaseException) -> str:
    """``str(exc)`` on one line (a library's message may span several), for a one-line error."""
    return " ".join(str(exc).split())


class _DuplicateKey(ValueError):
    pass


def _no_duplicate_keys(pairs: list) -> dict:
    """``object_pairs_hook``: a JSON object, refusing a key that stands twice in it (``json`` would
    keep the last silently)."""
    seen: dict = {}
    for key, value in pairs:
        if key in seen:
            raise _DuplicateKey(key)
        seen[key] = value
    return seen


def read_json_object(path: str | os.PathLike, what: str, error: type[Exception]) -> dict:
    """The JSON object in ``path``; a missing or unreadable file, invalid JSON, a key given twice in
    one object, nesting too deep to read or a non-object raises ``error`` with a one-line message
    naming ``what`` the file should be."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(), object_pairs_hook=_no_duplicate_keys)
    except _DuplicateKey as exc:
        raise error(f"{path}: the key {exc.args[0]!r} is given twice in one object of the {what}") from None
    except RecursionError:
        raise error(f"{path}: nested too deeply to be a {what}") from None
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except UnicodeDecodeError:
        raise error(f"{path}: not a text file (a {what} is JSON)") from None
    except ValueError as exc:  # invalid JSON, or an integer too long to convert (over 4300 digits)
        raise error(f"{path}: invalid JSON ({exc})") from None
    except OSError as exc:
        raise error(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None
    if not isinstance(data, dict):
        raise error(f"{path}: a {what} holds one JSON object, not {type(data).__name__}")
    return data
