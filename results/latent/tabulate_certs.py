"""Tables of pbomac-latent certificates from ``certificate.json`` (what ``pbomac certify`` and
``pbomac evaluate`` write) or a training run's ``summary.json``, one markdown row per run, then the mean over the runs:

    python results/latent/tabulate_certs.py RUN [RUN ...]              # a row per run
    python results/latent/tabulate_certs.py --per-task RUN             # a row per task

Returns are the return section's clipped normalised returns ``clip((R - R_random) / (R_data -
R_random), 0, 1)``, averaged over each task's final episodes (the quantity its lower bounds bound).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def _policy(cert: dict, name: str) -> dict:
    rows = cert["return"][name]["per_task"]
    return {
        "mean": float(np.mean([r["mean"] for r in rows])),
        "worst": min(r["mean"] for r in rows),
        "lower_worst": min(r["lower"] for r in rows),
        "transfer_lower": cert["return"][name]["transfer"]["lower"],
    }


def load(path: Path) -> dict:
    """A certificate: ``certificate.json`` (``pbomac certify``/``evaluate``), or a training run's
    ``summary.json``, whose ``bound`` section is the same record."""
    if path.name == "summary.json":
        return json.loads(path.read_text())["bound"]
    return json.loads(path.read_text())


def row(path: Path) -> dict:
    cert = load(path)
    per_task = cert["per_task"]
    return {
        "run": path.parent.name,
        "cert_max": max(r["value"] for r in per_task),
        "cert_mean": float(np.mean([r["value"] for r in per_task])),
        "valid": all(r["valid"] for r in per_task),
        "kl_mean": float(np.mean([r["kl"] for r in per_task])),
        "m_eff": min(r["m_eff"] for r in per_task),
        "transfer": cert["transfer"]["value"],
        "transfer_heldout": cert["transfer"].get("heldout_bound", {}).get("value", float("nan")),
        "mean_policy": _policy(cert, "mean_policy"),
        "gibbs_policy": _policy(cert, "gibbs_policy"),
        "cost_nats": sum(c["cost_nats"] for c in cert["choices"]),
    }


def runs_table(paths: list[Path]) -> str:
    head = (
        "| run | per-task cert. max (mean) | valid | mean KL, nats | m_eff | choices paid, nats | transfer "
        "(held-out route) | mean policy: norm. return mean (worst) | Gibbs: mean (worst) | return cert. (Gibbs): "
        "worst lower / transfer lower |\n" + "| --- " * 10 + "|"
    )
    lines = [head]
    for r in map(row, paths):
        m, g = r["mean_policy"], r["gibbs_policy"]
        lines.append(
            f"| {r['run']} | {r['cert_max']:.3f} ({r['cert_mean']:.3f}) | {r['valid']} | {r['kl_mean']:.2f} | "
            f"{r['m_eff']:.0f} | {r['cost_nats']:.2f} | {r['transfer']:.3f} ({r['transfer_heldout']:.3f}) | "
            f"{m['mean']:.3f} ({m['worst']:.3f}) | {g['mean']:.3f} ({g['worst']:.3f}) | "
            f"{g['lower_worst']:.3f} / {g['transfer_lower']:.3f} |"
        )
    return "\n".join(lines)


def per_task_table(path: Path) -> str:
    cert = load(path)
    mean = {r["task"]: r for r in cert["return"]["mean_policy"]["per_task"]}
    gibbs = {r["task"]: r for r in cert["return"]["gibbs_policy"]["per_task"]}
    lines = [
        "| task | cert. | KL, nats | e_hat | held-out | m_eff | norm. return, mean policy | Gibbs | Gibbs lower |",
        "| --- " * 9 + "|",
    ]
    for r in cert["per_task"]:
        t = r["task"]
        lines.append(
            f"| {t} | {r['value']:.3f} | {r['kl']:.2f} | {r['empirical']:.3f} | {r.get('heldout', float('nan')):.3f} | "
            f"{r['m_eff']:.0f} | {mean[t]['mean']:.3f} | {gibbs[t]['mean']:.3f} | {gibbs[t]['lower']:.3f} |"
        )
    return "\n".join(lines)


def _cert_path(arg: str) -> Path:
    p = Path(arg)
    if p.name in ("certificate.json", "summary.json"):
        return p
    return p / "certificate.json" if (p / "certificate.json").exists() else p / "summary.json"


if __name__ == "__main__":
    args = sys.argv[1:]
    if args and args[0] == "--per-task":
        print(per_task_table(_cert_path(args[1])))
    else:
        print(runs_table([_cert_path(a) for a in args]))
