"""Tables of pbomac-latent runs: certificates, returns and return certificates per run and per seed.

    python results/latent/tabulate.py results/latent/cheetah-vel/seed*/ > results/latent/cheetah-vel/table.md

Reads each run's ``summary.json`` (what ``pbomac train`` writes) and prints one markdown row per
run, then the mean over the runs. The normalised return of a task is
``(R - R_random) / (R_data - R_random)`` with that task's random-policy and behaviour-data means
(the return certificate's baselines).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def row(run: Path) -> dict:
    s = json.loads((run / "summary.json").read_text())
    b = s["bound"]
    ret = b["return"]
    r_rand, r_data = ret["r_random"], ret["r_data"]
    norm = {k: (v - r_rand[k]) / (r_data[k] - r_rand[k]) for k, v in s["meta_test"]["per_task"].items()}
    gibbs = s["meta_test"].get("gibbs", {}).get("per_task", {})
    gnorm = {k: (v - r_rand[k]) / (r_data[k] - r_rand[k]) for k, v in gibbs.items()}
    per_task = b["per_task"]
    return {
        "run": run.name,
        "seed": s["seed"],
        "cert_max": max(r["value"] for r in per_task),
        "cert_mean": float(np.mean([r["value"] for r in per_task])),
        "valid": all(r["valid"] for r in per_task),
        "kl_mean": float(np.mean([r["kl"] for r in per_task])),
        "heldout_max": max(r.get("heldout", float("nan")) for r in per_task),
        "transfer": b["transfer"]["value"],
        "transfer_heldout": b["transfer"].get("heldout_bound", {}).get("value", float("nan")),
        "return": s["meta_test"]["return_mean"],
        "norm_mean": float(np.mean(list(norm.values()))),
        "norm_worst": float(min(norm.values())),
        "gibbs_norm_mean": float(np.mean(list(gnorm.values()))) if gnorm else float("nan"),
        "gibbs_norm_worst": float(min(gnorm.values())) if gnorm else float("nan"),
        "ret_lower_worst": min(t["lower"] for t in ret["gibbs_policy"]["per_task"]),
        "ret_lower_transfer": ret["gibbs_policy"]["transfer"]["lower"],
        "data": s["behaviour"]["return_mean"],
        "random": s["random"]["return_mean"],
        "tasks": s["meta_test"]["tasks"],
        "m_eff": per_task[0]["m_eff"],
    }


COLUMNS = [
    ("seed", "seed", "{}"),
    ("per-task cert. max (mean)", None, None),
    ("valid", "valid", "{}"),
    ("mean KL(Q‖P), nats", "kl_mean", "{:.2f}"),
    ("held-out loss max", "heldout_max", "{:.4f}"),
    ("transfer (held-out route)", None, None),
    ("return (data / random)", None, None),
    ("normalised return, mean policy: mean (worst task)", None, None),
    ("Gibbs policy: mean (worst)", None, None),
    ("return cert. (Gibbs): worst task lower / transfer lower", None, None),
]


def cells(r: dict) -> list[str]:
    return [
        str(r["seed"]),
        f"{r['cert_max']:.3f} ({r['cert_mean']:.3f})",
        str(r["valid"]),
        f"{r['kl_mean']:.2f}",
        f"{r['heldout_max']:.4f}",
        f"{r['transfer']:.3f} ({r['transfer_heldout']:.3f})",
        f"{r['return']:.1f} ({r['data']:.1f} / {r['random']:.1f})",
        f"{r['norm_mean']:.3f} ({r['norm_worst']:.3f})",
        f"{r['gibbs_norm_mean']:.3f} ({r['gibbs_norm_worst']:.3f})",
        f"{r['ret_lower_worst']:.3f} / {r['ret_lower_transfer']:.3f}",
    ]


def main(runs: list[str]) -> None:
    rows = [row(Path(r)) for r in runs]
    print("| " + " | ".join(c[0] for c in COLUMNS) + " |")
    print("|" + " --- |" * len(COLUMNS))
    for r in rows:
        print("| " + " | ".join(cells(r)) + " |")
    if len(rows) > 1:
        mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if isinstance(rows[0][k], float)}
        mean.update(seed="mean", valid=all(r["valid"] for r in rows))
        mean["norm_worst"] = min(r["norm_worst"] for r in rows)
        mean["gibbs_norm_worst"] = min(r["gibbs_norm_worst"] for r in rows)
        mean["cert_max"] = max(r["cert_max"] for r in rows)
        print("| " + " | ".join(cells(mean)) + " |")
        print("\n(the mean row's per-task max and worst tasks are over every seed)")
    print(f"\nmeta-test tasks {rows[0]['tasks']}, m_eff {rows[0]['m_eff']:g} per task")


if __name__ == "__main__":
    main(sys.argv[1:])
