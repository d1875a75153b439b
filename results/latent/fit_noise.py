"""How much of a task's return is its own-prior fit's random draw? (session 25, results/latent/README.md)

    python results/latent/fit_noise.py RUN      # e.g. runs/cv100-val3 (validation tasks only)

Adapts RUN's meta-test tasks three times with the carve-out's fit settings, each with another
adaptation key (another fit draw: minibatches and observation noise), and rolls each out for 20
episodes on one fixed environment seed; prints per task the normalised return and the share of
episodes below 0.5 (stuck).
"""

import json
import sys

import jax
import numpy as np

from pbomac.running.reload import load_run
from pbomac.running.rollout import rollout
from pbomac.running.streams import stream_key

run = sys.argv[1]
lat = {"prior_fit_lr": 3e-4, "prior_fit_obs_noise": 0.1, "prior_fit_start_copies": 4, "prior_fit_steps": 15000}
learner, state, _ = load_run(run, overrides={"latent": lat})
s = json.load(open(run + "/summary.json"))["bound"]["return"]["mean_policy"]["per_task"]
lo = {r["task"]: r["r_random"] for r in s}
hi = {r["task"]: r["r_data"] for r in s}
tasks = tuple(learner.setup.test_tasks)
base = stream_key(0, "evaluation", int(state.step))
for k in range(3):
    ad = learner.adapt(state, tasks, jax.random.fold_in(base, 1000 + k))
    ro = rollout(learner.setup.family, tasks, 20, learner.policy(state, ad), seed=777)
    norm = [float(np.clip((np.mean(ro.returns[i]) - lo[t]) / (hi[t] - lo[t]), 0, 1)) for i, t in enumerate(tasks)]
    stuck = [
        float(np.mean(np.clip((ro.returns[i] - lo[t]) / (hi[t] - lo[t]), 0, 1) < 0.5)) for i, t in enumerate(tasks)
    ]
    print(
        f"fit draw {k}: "
        + " ".join(f"{t}:{v:.2f}/{st:.2f}" for t, v, st in zip(tasks, norm, stuck, strict=True))
        + f" | mean {np.mean(norm):.3f} worst {min(norm):.3f}",
        flush=True,
    )
