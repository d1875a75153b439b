"""Checkpoints: the leaves of a state pytree + JSON metadata in one ``.npz``, written atomically.

Loading rebuilds the pytree on a template of the same structure (made from the saved config),
so a checkpoint is weights + config + format version and nothing else.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import jax
import numpy as np

from pbomac.errors import RunDirError
from pbomac.io import atomic_path

CHECKPOINT_VERSION = 1


def save_checkpoint(path: str | Path, state, metadata: dict) -> None:
    """Write ``state`` (any pytree of arrays) and ``metadata`` (JSON-ready) to ``path``."""
    leaves = jax.tree.leaves(state)
    arrays = {f"leaf{i:05d}": np.asarray(leaf) for i, leaf in enumerate(leaves)}
    meta = {"checkpoint_version": CHECKPOINT_VERSION, "n_leaves": len(leaves), **metadata}
    arrays["metadata"] = np.array(json.dumps(meta))
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def read_checkpoint_metadata(path: str | Path) -> dict:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            meta = json.loads(str(npz["metadata"]))
    except FileNotFoundError:
        raise RunDirError(f"{path}: no checkpoint") from None
    except (zipfile.BadZipFile, OSError, ValueError, KeyError, EOFError) as exc:
        raise RunDirError(f"{path}: unreadable checkpoint ({exc})") from None
    if meta.get("checkpoint_version") != CHECKPOINT_VERSION:
        raise RunDirError(f"{path}: checkpoint version {meta.get('checkpoint_version')} is not "
                          f"{CHECKPOINT_VERSION}")
    return meta


def load_checkpoint(path: str | Path, template):
    """The saved state, rebuilt on ``template``'s structure, and its metadata."""
    meta = read_checkpoint_metadata(path)
    leaves, treedef = jax.tree.flatten(template)
    if meta["n_leaves"] != len(leaves):
        raise RunDirError(f"{path}: checkpoint has {meta['n_leaves']} arrays, the config needs {len(leaves)}")
    with np.load(path, allow_pickle=False) as npz:
        saved = [npz[f"leaf{i:05d}"] for i in range(len(leaves))]
    for i, (a, b) in enumerate(zip(saved, leaves)):
        if a.shape != np.shape(b):
            raise RunDirError(f"{path}: array {i} has shape {a.shape}, the config needs {np.shape(b)}")
    restored = [jax.numpy.asarray(a, dtype=np.asarray(b).dtype) for a, b in zip(saved, leaves)]
    return jax.tree.unflatten(treedef, restored), meta
