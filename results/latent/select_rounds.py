"""The own-prior fit's selection rounds (return-selection.md), run and decided mechanically.

    python results/latent/select_rounds.py RUN OUT.json            # session 24's four rounds
    python results/latent/select_rounds.py RUN OUT.json --later    # session 25's two, from 24's choices
    python results/latent/select_rounds.py RUN OUT.json --later2 PREVIOUS.json  # rounds 7-8, from its choices
    # RUN: a validation run of cheetah-vel-100-latent (runs/cv100-val2: tasks 50-59; runs/cv100-val3)

Each round meta-tests ``RUN`` again (``evaluate_run``, the code of ``pbomac evaluate``) with one
``latent`` field at each of its candidates, the earlier rounds' winners fixed, and keeps:

- out: a candidate whose largest per-task certificate exceeds the round's first candidate's by more
  than 0.02, both computed without the charges of the fit fields (``FIELDS``: what a preset's
  validated choice pays on its meta-test tasks, nothing; the post-hoc ``ln 2`` of ``pbomac evaluate``
  differs between candidates and would otherwise decide);
- of the rest, those within 0.02 of the best worst task's normalised return (mean policy); of those,
  the highest mean.

Writes every candidate's per-task returns, mean, worst and certificate, and the winners, to OUT.json.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from pbomac.algos.latent import PRIOR_FIT_FIELDS
from pbomac.bounds.kl import kl_inverse
from pbomac.running.reload import evaluate_run

ROUNDS = (
    ("prior_fit_lr", (3e-5, 1e-4, 3e-4)),
    ("prior_fit_obs_noise", (0.0, 0.1, 0.3)),
    ("prior_fit_start_copies", (0, 4, 16)),
    ("prior_fit_neighbours", (0, 2, 5)),
)
# session 25 (return-selection.md, "Rounds 5-6"): from session 24's choices on runs/cv100-val2
LATER_START = {"prior_fit_lr": 3e-4, "prior_fit_obs_noise": 0.1, "prior_fit_start_copies": 4, "prior_fit_neighbours": 0}
LATER_ROUNDS = (
    ("prior_fit_steps", (5000, 1500, 15000)),
    ("prior_fit_start_steps", (20, 50)),
)
# rounds 7-8 (session 25), from the choices of rounds 5-6 (--later's OUT.json)
LATER2_ROUNDS = (
    ("prior_fit_steps", (15000, 50000)),
    ("prior_fit_ensemble", (1, 4)),
)
FIELDS = PRIOR_FIT_FIELDS  # every round's field is one (those no round varied are never charged)
MARGIN = 0.02


def score(summary: dict) -> dict:
    """Per-task normalised returns (mean policy), their mean and worst, and the largest per-task
    certificate without the fit fields' charges."""
    bound = summary["bound"]
    returns = {r["task"]: r["mean"] for r in bound["return"]["mean_policy"]["per_task"]}
    charged = sum(c["cost_nats"] for c in bound["choices"] if c["name"] in FIELDS)
    certs = [kl_inverse(r["empirical_upper"], (r["kl"] + r["const"] - charged) / r["m_eff"]) for r in bound["per_task"]]
    values = list(returns.values())
    return {
        "returns": returns,
        "mean": sum(values) / len(values),
        "worst": min(values),
        "certificate_max": max(certs),
        "charged_removed": charged,
    }


def decide(rows: list[dict]) -> dict:
    """The round's winner by the criterion (module docstring); ``rows[0]`` is the baseline."""
    kept = [r for r in rows if r["certificate_max"] <= rows[0]["certificate_max"] + MARGIN]
    best_worst = max(r["worst"] for r in kept)
    close = [r for r in kept if r["worst"] >= best_worst - MARGIN]
    return max(close, key=lambda r: r["mean"])


def main(run: str, out: str, rounds=ROUNDS, start: dict | None = None) -> None:
    fixed: dict = dict(start or {})
    record: dict = {"run": run, "start": fixed, "rounds": []}
    scored: dict = {}  # a round's first candidate is the last round's winner: meta-tested once
    for name, candidates in rounds:
        rows = []
        for value in candidates:
            # every field set: the rounds not yet run at their first candidate (as in the first rounds)
            latent = fixed | {n: fixed.get(n, c[0]) for n, c in rounds} | {name: value}
            key = json.dumps(latent, sort_keys=True)
            if key not in scored:
                scored[key] = score(evaluate_run(run, overrides={"latent": latent}, log=lambda _: None))
            rows.append({"latent": latent, **scored[key]})
            print(
                f"{name}={value}: worst {rows[-1]['worst']:.3f} mean {rows[-1]['mean']:.3f} "
                f"certificate {rows[-1]['certificate_max']:.4f}",
                flush=True,
            )
        winner = decide(rows)
        fixed = dict(winner["latent"])
        record["rounds"].append({"field": name, "candidates": rows, "chosen": winner["latent"][name]})
        Path(out).write_text(json.dumps(record, indent=1) + "\n")
        print(f"round {name}: chosen {winner['latent'][name]}", flush=True)
    record["chosen"] = fixed
    Path(out).write_text(json.dumps(record, indent=1) + "\n")


if __name__ == "__main__":
    if sys.argv[3:] == ["--later"]:
        main(sys.argv[1], sys.argv[2], LATER_ROUNDS, LATER_START)
    elif sys.argv[3:4] == ["--later2"]:
        main(sys.argv[1], sys.argv[2], LATER2_ROUNDS, json.loads(Path(sys.argv[4]).read_text())["chosen"])
    else:
        main(sys.argv[1], sys.argv[2])
