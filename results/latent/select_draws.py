"""Round 9 of the own-prior fit's selection (return-selection.md), scored over several fit draws.

    python results/latent/select_draws.py RUN OUT.json     # RUN: runs/cv100-val3 (validation tasks only)
    python results/latent/select_draws.py RUN OUT.json --score   # the carve-out's fit settings on RUN alone

As select_rounds.py, from the carve-out config's fit fields (rounds 1-8's choices), one new field at
each of its candidates, but a candidate's returns are each task's normalised return averaged over
four fit draws: ``pbomac evaluate``'s (``evaluate_run``: its own adaptation key, 50 episodes) and
fit_noise.py's draws 0-2 (20 episodes each, one fixed environment seed). Session 25 measured a single
draw moving the worst task by 0.18, more than the rounds' 0.02 margin. The certificate is
``evaluate_run``'s, as in select_rounds.py; the criterion is :func:`select_rounds.decide`'s.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from fit_noise import CARVE_OUT, carve_out_learner, draw_returns
from select_rounds import decide, score

from pbomac.algos.latent import PRIOR_FIT_FIELDS
from pbomac.running.reload import evaluate_run

ROUND9 = ("prior_fit_q_weight", (0.0, 1.0, 5.0, 15.0))
DRAWS = 3


def carve_out_fit() -> dict:
    """The carve-out config's fit fields (what rounds 1-8 chose)."""
    latent = json.loads(CARVE_OUT.read_text())["latent"]
    return {name: latent[name] for name in PRIOR_FIT_FIELDS if name in latent}


def scored(run: str, latent: dict) -> dict:
    """``latent``'s certificate (``evaluate_run``) and per-task returns averaged over the four draws."""
    first = score(evaluate_run(run, overrides={"latent": latent}, log=lambda _: None))
    learner, state, bounds = carve_out_learner(run, latent)
    draws = [first["returns"]]
    for draw in range(DRAWS):
        tasks, norm, _ = draw_returns(learner, state, bounds, draw)
        draws.append(dict(zip(tasks, norm, strict=True)))
    returns = {t: float(np.mean([d[t] for d in draws])) for t in first["returns"]}
    values = list(returns.values())
    return {
        **first,
        "returns": returns,
        "draws": draws,
        "mean": float(np.mean(values)),
        "worst": min(values),
        "draw_worst": [min(d.values()) for d in draws],
    }


def main(run: str, out: str, field=ROUND9) -> None:
    name, candidates = field
    start = carve_out_fit()
    rows = []
    for value in candidates:
        latent = start | {name: value}
        rows.append({"latent": latent, **scored(run, latent)})
        r = rows[-1]
        print(
            f"{name}={value}: worst {r['worst']:.3f} mean {r['mean']:.3f} certificate {r['certificate_max']:.4f} "
            f"(worst per draw {' '.join(f'{w:.2f}' for w in r['draw_worst'])})",
            flush=True,
        )
        record = {"run": run, "start": start, "field": name, "draws": 1 + DRAWS, "candidates": rows}
        Path(out).write_text(json.dumps(record, indent=1) + "\n")
    winner = decide(rows)
    record |= {"chosen": winner["latent"][name]}
    Path(out).write_text(json.dumps(record, indent=1) + "\n")
    print(f"round {name}: chosen {winner['latent'][name]}", flush=True)


def score_carve_out(run: str, out: str) -> None:
    """The carve-out's fit settings on ``run`` alone, scored as a round's candidate (design D5)."""
    row = {"latent": carve_out_fit(), **scored(run, carve_out_fit())}
    Path(out).write_text(json.dumps({"run": run, "draws": 1 + DRAWS, "candidates": [row]}, indent=1) + "\n")
    print(
        f"{run}: worst {row['worst']:.3f} mean {row['mean']:.3f} certificate {row['certificate_max']:.4f} "
        f"(worst per draw {' '.join(f'{w:.2f}' for w in row['draw_worst'])}); "
        + " ".join(f"{t}:{v:.2f}" for t, v in row["returns"].items()),
        flush=True,
    )


if __name__ == "__main__":
    if sys.argv[3:] == ["--score"]:  # python select_draws.py RUN OUT.json --score
        score_carve_out(sys.argv[1], sys.argv[2])
    else:
        main(sys.argv[1], sys.argv[2])
