"""Meta-test and certify a trained run again with its config file's latent adaptation fields.

    python results/latent/retest_fields.py CONFIG RUN FIELD [FIELD ...]
    # e.g. results/latent/cheetah-vel-100-latent-tasks30-49.json runs/cv100-30-49 prior_fit_obs_noise

Each ``latent.FIELD`` of ``CONFIG`` (fields meta-training never reads: ``--latent`` of ``pbomac
evaluate``) replaces the run's, and ``CONFIG``'s choice entries of the same names and its ``looks``
entry replace the run's (``reload.renewed_choices``: only if they pay no less), so the bounds pay
what a run of ``CONFIG`` as it is now pays. Written to ``RUN/<field>-<value>/``.
"""

from __future__ import annotations

import json
import sys

from pbomac.algos.latent import LatentConfig
from pbomac.running.reload import evaluate_run


def main(config: str, run: str, fields: list[str]) -> None:
    spec = json.loads(open(config).read())
    latent = {f: spec["latent"].get(f, getattr(LatentConfig(), f)) for f in fields}  # absent: the default
    named = {c["name"]: c for c in spec["certificate"]["choices"]}
    choices = [named[n] for n in [*fields, "looks"] if n in named]
    summary = evaluate_run(run, overrides={"latent": latent, "certificate": {"choices": choices}})
    print(f"{run}: wrote {summary['out']}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
