"""Retest pbomac-latent runs with each test task's own prior (``meta_test.task_prior = "norm"``).

    python results/latent/task_prior.py PRESET RUN [RUN ...]   # e.g. cheetah-vel-latent runs/cv-latent-s0

The runs were trained before the preset chose ``task_prior``; each is meta-tested and certified again
(``pbomac evaluate RUN --task-prior norm``, written to ``RUN/task_prior-norm/``) with the preset's own
account of the choice: its ``task_prior`` entry (chosen on validation tasks, free on the meta-test
tasks) and its ``looks`` entry, which replaces the run's (one statement more on the same tasks), so
the bounds pay what a run of the preset as it is now would pay.
"""

from __future__ import annotations

import json
import sys

from pbomac.presets import config_path
from pbomac.running.reload import evaluate_run


def preset_choices(preset: str) -> list[dict]:
    config = json.loads(config_path(preset).read_text())
    choices = {c["name"]: c for c in config["certificate"]["choices"]}
    return [choices["task_prior"], choices["looks"]]


def main(preset: str, runs: list[str]) -> None:
    choices = preset_choices(preset)
    for run in runs:
        overrides = {"meta_test": {"task_prior": "norm"}, "certificate": {"choices": choices}}
        summary = evaluate_run(run, overrides=overrides)
        print(f"{run}: wrote {summary['out']}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
