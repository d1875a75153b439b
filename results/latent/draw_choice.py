"""Does a fit draw's certificate tell which draw rolls out well? (session 26, diagnostic D2)

    python results/latent/draw_choice.py RUN [DRAWS]    # e.g. runs/cv100-val3 (validation tasks only)

Adapts RUN's meta-test tasks with fit_noise.py's draws 0..DRAWS-1 (default 4; the carve-out's fit
settings), certifies each (its own certificate key) and rolls each out as fit_noise.py does. Prints per
task and draw the empirical loss on the adaptation split, the held-out loss, the per-task certificate
and the normalised return, then the return of choosing per task the draw with the smallest
certificate (a choice among DRAWS priors fixed before the adaptation split is read: it would cost
``ln DRAWS`` in that task's certificate) against the draws' average.
"""

import sys

import jax
import numpy as np
from fit_noise import adapted, carve_out_learner, draw_key

from pbomac.bounds.returns import episode_costs


def main(run: str, draws: int = 4) -> None:
    learner, state, bounds = carve_out_learner(run)
    tasks = tuple(learner.setup.test_tasks)
    rows = []  # per draw: {task: (empirical, heldout, certificate, return)}
    for draw in range(draws):
        key = draw_key(learner, state, draw)
        adaptation = learner.adapt(state, tasks, key)
        cert = learner.certificate(state, adaptation, jax.random.fold_in(key, 7))
        _, ro = adapted(learner, state, draw, adaptation=adaptation)
        per = {r["task"]: r for r in cert["per_task"]}
        rows.append(
            {
                t: (
                    per[t]["empirical"],
                    per[t]["heldout"],
                    per[t]["value"],
                    1 - float(episode_costs(np.mean(ro.returns[i]), *bounds[t])),
                )
                for i, t in enumerate(tasks)
            }
        )
        print(f"draw {draw}: " + " ".join(f"{t}:{rows[-1][t][2]:.3f}/{rows[-1][t][3]:.2f}" for t in tasks), flush=True)
    print("task | per draw: empirical heldout certificate return | chosen draw (smallest certificate)")
    chosen, average = [], []
    for t in tasks:
        cells = "  ".join(f"{r[t][0]:.4f} {r[t][1]:.4f} {r[t][2]:.3f} {r[t][3]:.2f}" for r in rows)
        best = min(range(draws), key=lambda d: rows[d][t][2])
        chosen.append(rows[best][t][3])
        average.append(float(np.mean([r[t][3] for r in rows])))
        print(f"{t} | {cells} | {best}")
    print(f"by smallest certificate: mean {np.mean(chosen):.3f} worst {min(chosen):.3f}")
    print(f"draws' average: mean {np.mean(average):.3f} worst {min(average):.3f}")


if __name__ == "__main__":
    main(sys.argv[1], *(int(a) for a in sys.argv[2:3]))
