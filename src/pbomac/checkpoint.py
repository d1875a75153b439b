"""Checkpoints: the leaves of a state pytree + JSON metadata in one ``.npz``, written atomically.

Loading rebuilds the pytree on a template of the same structure (made from the saved config),
so a checkpoint is weights + config + format version and nothing else. Since version 2 every leaf
is stored with its path in the state (``.actor.post.mean``, ``.critic_opt[0].mu[1]['w']``, ...) and
loaded by that name: a field renamed, added or moved is named in the error, and two fields of one
shape that swap places in the code still load into the right ones. Version-1 checkpoints (leaves
by position only) still load by position.

Version 3 made :class:`~pbomac.algos.td3bc.TD3State` the state of every learner: PBOMAC's leaves
moved from ``.actor_prior`` / ``.actor_post`` to ``.actor.prior`` / ``.actor.post`` (in the Adam
states from ``.mu[1]`` / ``.mu[0]`` to ``.mu.prior`` / ``.mu.post``), FOCAL's encoder into the
critic's slot (``.critic.encoder``, ``.critic_opt.encoder``; its critics to ``.critic.critic``).
Older checkpoints of these learners load through the renames of their ``checkpoint_v2_layout``
(registered with :func:`older_layout`; version 1: the positions in that layout). A missing,
truncated or corrupt checkpoint raises a one-line :class:`~pbomac.errors.RunDirError` naming the file.
"""

from __future__ import annotations

import json
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from pbomac.errors import RunDirError
from pbomac.io import atomic_path, one_line

CHECKPOINT_VERSION = 3
READABLE_VERSIONS = (1, 2, 3)  # 1: leaves by position only; 1, 2: PBOMAC's and FOCAL's older layouts
_ZIP_MAGIC = b"PK\x03\x04"
# zipfile raises NotImplementedError for an unknown compression method or flag, RuntimeError for a
# member marked encrypted; json RecursionError for metadata nested too deeply
_UNREADABLE = (
    *(zipfile.BadZipFile, zlib.error, OSError, ValueError, KeyError, EOFError),
    *(NotImplementedError, RuntimeError, RecursionError),
)
# state -> the same leaves laid out as before version 3, or None where the state is not that learner's
_OLDER_LAYOUTS: list[Callable] = []
_REMEDY = "delete it and run the training (or collection) that wrote it again, or restore it from a copy"


def save_checkpoint(path: str | Path, state, metadata: dict) -> None:
    """Write ``state`` (any pytree of arrays) and ``metadata`` (JSON-ready) to ``path``."""
    named, _ = jax.tree_util.tree_flatten_with_path(state)
    arrays = {f"leaf{i:05d}": np.asarray(leaf) for i, (_, leaf) in enumerate(named)}
    paths = [jax.tree_util.keystr(p) for p, _ in named]
    meta = {"checkpoint_version": CHECKPOINT_VERSION, "n_leaves": len(named), "leaf_paths": paths, **metadata}
    arrays["metadata"] = np.array(json.dumps(meta))
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)  # type: ignore[arg-type]  # numpy's stub types **kwds with allow_pickle: bool


def _read(path: Path, leaves: bool) -> tuple[dict, list[np.ndarray]]:
    """The metadata and (with ``leaves``) every saved array, each checked against its CRC."""
    if not path.is_file():
        raise RunDirError(f"{path}: no checkpoint")
    try:
        with open(path, "rb") as fh:
            if fh.read(4) != _ZIP_MAGIC:
                raise RunDirError(f"{path}: not a checkpoint (not a zip archive); {_REMEDY}")
        with np.load(path, allow_pickle=False) as npz:
            meta = json.loads(str(npz["metadata"]))
            if not isinstance(meta, dict) or not isinstance(meta.get("n_leaves"), int):
                raise ValueError("metadata is not a checkpoint's")
            paths = meta.get("leaf_paths")
            if paths is not None and (
                not isinstance(paths, list)
                or len(paths) != meta["n_leaves"]
                or not all(isinstance(p, str) for p in paths)
                or len(set(paths)) != len(paths)
            ):
                raise ValueError("its leaf paths are not one distinct name per array")
            arrays = [npz[f"leaf{i:05d}"] for i in range(meta["n_leaves"])] if leaves else []
    except _UNREADABLE as exc:
        raise RunDirError(f"{path}: corrupt or truncated checkpoint ({one_line(exc)}); {_REMEDY}") from None
    if meta.get("checkpoint_version") not in READABLE_VERSIONS:
        raise RunDirError(
            f"{path}: checkpoint version {meta.get('checkpoint_version')} is not one of {READABLE_VERSIONS}"
        )
    return meta, arrays


def read_checkpoint_metadata(path: str | Path) -> dict:
    """The metadata saved with a checkpoint (the arrays are not read)."""
    return _read(Path(path), leaves=False)[0]


def _by_name(path: Path, saved: dict, named: list) -> list:
    """``saved`` (path -> array) in the order of ``named`` (the template's ``(path, leaf)``),
    refusing names that one side has and the other lacks."""
    wanted = [jax.tree_util.keystr(p) for p, _ in named]
    missing, extra = [w for w in wanted if w not in saved], sorted(set(saved) - set(wanted))
    if missing or extra:
        raise RunDirError(
            f"{path}: the checkpoint's state does not match the config's: "
            + "; ".join(
                part
                for part in (
                    f"missing {', '.join(missing[:4])}{' ...' if len(missing) > 4 else ''}" if missing else "",
                    f"not in the config {', '.join(extra[:4])}{' ...' if len(extra) > 4 else ''}" if extra else "",
                )
                if part
            )
        )
    return [saved[w] for w in wanted]


def older_layout(layout: Callable) -> Callable:
    """Register ``layout(state)``: ``state``'s leaves laid out as checkpoints before version 3 stored
    them, or ``None`` where ``state`` is not its learner's (``algos.pbomac`` and ``algos.focal``
    register theirs; the others' layouts did not change)."""
    _OLDER_LAYOUTS.append(layout)
    return layout


def _older_layout(template) -> list[tuple[str, str]] | None:
    """``(path before version 3, path)`` of every leaf of ``template``, in the leaf order of checkpoints
    before version 3, where a registered layout knows ``template`` (``None``: the layout is unchanged)."""
    tagged = jax.tree_util.tree_map_with_path(lambda p, _: jax.tree_util.keystr(p), template)
    for layout in _OLDER_LAYOUTS:
        older = layout(tagged)
        if older is not None:
            return [(jax.tree_util.keystr(p), new) for p, new in jax.tree_util.tree_flatten_with_path(older)[0]]
    return None


def load_checkpoint(path: str | Path, template):
    """The saved state, rebuilt on ``template``'s structure, and its metadata."""
    path = Path(path)
    meta, saved = _read(path, leaves=True)
    named, treedef = jax.tree_util.tree_flatten_with_path(template)
    leaves = [leaf for _, leaf in named]
    older = _older_layout(template) if meta["checkpoint_version"] < 3 else None
    if "leaf_paths" in meta:
        paths = meta["leaf_paths"]
        if older is not None:
            new_name = dict(older)
            paths = [new_name.get(p, p) for p in paths]
        saved = _by_name(path, dict(zip(paths, saved, strict=True)), named)
    elif older is not None and len(saved) == len(older):  # version 1: by position in the older order
        at = dict(zip((new for _, new in older), saved, strict=True))
        saved = [at[jax.tree_util.keystr(p)] for p, _ in named]
    if meta["n_leaves"] != len(leaves):
        raise RunDirError(f"{path}: checkpoint has {meta['n_leaves']} arrays, the config needs {len(leaves)}")
    for (key, _), a, b in zip(named, saved, leaves, strict=True):
        if a.shape != np.shape(b):
            name = jax.tree_util.keystr(key)
            raise RunDirError(f"{path}: array {name} has shape {a.shape}, the config needs {np.shape(b)}")
    try:
        restored = [jax.numpy.asarray(a, dtype=np.asarray(b).dtype) for a, b in zip(saved, leaves, strict=True)]
    except (TypeError, ValueError) as exc:
        raise RunDirError(
            f"{path}: an array of the checkpoint has the wrong type ({one_line(exc)}); {_REMEDY}"
        ) from None
    return jax.tree.unflatten(treedef, restored), meta
