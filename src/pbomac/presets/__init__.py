"""The presets shipped inside the package: train configs (``NAME.json``, for ``pbomac train --config
NAME``) and experiment specs (``experiments/NAME.json``, for ``pbomac experiment NAME``).

In the repository they live in ``src/pbomac/presets/`` (``configs/`` is a link to it, so the
paths ``configs/NAME.json`` keep working from the repository root). A text without a ``/`` and
without the ``.json`` suffix that is not an existing file is a preset name; anything else is a path.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path
from typing import cast

from pbomac.errors import ConfigError

EXPERIMENTS = "experiments"


def _folder(sub: str = "") -> Path:
    # setuptools installs the package as plain files, so the resource root is a file system path
    root = Path(cast(Path, resources.files(__name__)))
    return root / sub if sub else root


def train_presets() -> list[str]:
    """Names of the packaged train presets, sorted."""
    return sorted(p.stem for p in _folder().glob("*.json"))


def experiment_specs() -> list[str]:
    """Names of the packaged experiment specs, sorted."""
    return sorted(p.stem for p in _folder(EXPERIMENTS).glob("*.json"))


def is_name(text: str | os.PathLike) -> bool:
    """Whether ``text`` names a preset rather than a file: no ``/``, no ``.json``, not an existing file."""
    text = os.fspath(text)
    return (
        bool(text)
        and "/" not in text
        and os.sep not in text
        and not text.endswith(".json")
        and not Path(text).is_file()
    )


def _lookup(name: str, what: str, sub: str, names: list[str]) -> Path:
    path = _folder(sub) / f"{name}.json"
    if not path.is_file():
        raise ConfigError(
            f"no {what} {name!r} (not a file, and not one of the packaged ones: {', '.join(names)}); "
            "name one of them or give a path to a JSON file"
        )
    return path


def config_path(text: str | os.PathLike, folder: str | os.PathLike | None = None) -> Path:
    """The file of a train config: the packaged preset ``text`` if it is a name, else the path
    ``text``; a relative path missing from the working directory is looked up in ``folder``
    (e.g. the folder of the experiment spec that names it) when that holds it."""
    if is_name(text):
        return _lookup(os.fspath(text), "train preset", "", train_presets())
    path = Path(text)
    if folder is not None and not path.is_absolute() and not path.exists() and (Path(folder) / path).exists():
        return Path(folder) / path
    return path


def spec_path(text: str | os.PathLike) -> Path:
    """The file of an experiment spec: the packaged spec ``text`` if it is a name, else the path ``text``."""
    if is_name(text):
        return _lookup(os.fspath(text), "experiment spec", EXPERIMENTS, experiment_specs())
    return Path(text)
