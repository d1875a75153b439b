"""The session-20 selection's numbers: per candidate run, the worst and mean normalised return of the
mean policy on the validation tasks, the largest and mean per-task certificate, and the Gibbs policy.

    python results/latent/validation/pick.py results/latent/validation/*/*
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def normalised(per_task: dict, r_random: dict, r_data: dict) -> dict:
    return {k: (v - r_random[k]) / (r_data[k] - r_random[k]) for k, v in per_task.items()}


def line(run: Path) -> str:
    s = json.loads((run / "summary.json").read_text())
    bound, ret = s["bound"], s["bound"]["return"]
    norm = normalised(s["meta_test"]["per_task"], ret["r_random"], ret["r_data"])
    gibbs = normalised(s["meta_test"].get("gibbs", {}).get("per_task", {}), ret["r_random"], ret["r_data"])
    certs = [r["value"] for r in bound["per_task"]]
    return (
        f"{run}: worst {min(norm.values()):.3f} mean {np.mean(list(norm.values())):.3f} | cert max {max(certs):.3f} "
        f"mean {np.mean(certs):.3f} | Gibbs mean {np.mean(list(gibbs.values())):.3f} worst {min(gibbs.values()):.3f}"
        f" | loss {np.mean([r['empirical'] for r in bound['per_task']]):.4f} "
        f"KL {np.mean([r['kl'] for r in bound['per_task']]):.2f}\n"
        f"   per task: { ({k: round(v, 2) for k, v in norm.items()}) }"
    )


if __name__ == "__main__":
    for arg in sys.argv[1:]:
        print(line(Path(arg)))
