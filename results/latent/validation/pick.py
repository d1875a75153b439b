import json, sys
from pathlib import Path
import numpy as np
for d in sys.argv[1:]:
    p = Path(d) / "summary.json"
    if not p.exists():
        print(d, "missing"); continue
    s = json.loads(p.read_text()); b = s["bound"]; ret = b["return"]
    rr, rd = ret["r_random"], ret["r_data"]
    norm = {k: (v - rr[k]) / (rd[k] - rr[k]) for k, v in s["meta_test"]["per_task"].items()}
    certs = [r["value"] for r in b["per_task"]]
    g = s["meta_test"].get("gibbs", {}).get("per_task", {})
    gn = {k: (v - rr[k]) / (rd[k] - rr[k]) for k, v in g.items()}
    print(f"{Path(d).name:45s} worst {min(norm.values()):.3f} mean {np.mean(list(norm.values())):.3f} | cert max {max(certs):.3f} mean {np.mean(certs):.3f} | gibbs mean {np.mean(list(gn.values())):.3f} worst {min(gn.values()):.3f} | loss {np.mean([r['empirical'] for r in b['per_task']]):.4f} kl {np.mean([r['kl'] for r in b['per_task']]):.2f}")
    print("   per task norm:", {k: round(v, 2) for k, v in norm.items()})
