"""Where do a validation run's bad episodes go wrong? Pitch and speed of the worst episodes per task.

    python results/latent/stuck_starts.py RUN      # e.g. runs/cv100-val3 (validation tasks only)

Adapts RUN's meta-test tasks once with the carve-out's fit settings (one fit draw), rolls out 20
episodes per task on one environment seed and prints, for each task's four worst episodes and its
best, the largest |root angle| in steps 0-29 and overall, and the mean forward speed early and late,
beside the task's data (its expert's largest start pitch, its gait speed). Session 25's reading is in
results/latent/README.md.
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
ad = learner.adapt(state, tasks, jax.random.fold_in(stream_key(0, "evaluation", int(state.step)), 1000))
E = 20
ro = rollout(learner.setup.family, tasks, E, learner.policy(state, ad), seed=777, record=True)
for i, t in enumerate(tasks):
    obs = ro.data[i].obs.reshape(E, -1, ro.data[i].obs.shape[-1])
    R = np.clip((ro.returns[i] - lo[t]) / (hi[t] - lo[t]), 0, 1)
    data = learner.setup.dataset.tasks[t]
    dp = np.abs(data.obs[:, 1])
    dv = data.obs[:, 8]
    print(
        f"task {t}: data start pitch max {np.max(dp[data.step < 30]):.2f}, gait vel {np.mean(dv[data.step >= 50]):.2f}"
    )
    for e in np.argsort(R)[:4]:
        p = np.abs(obs[e, :, 1])
        v = obs[e, :, 8]
        print(
            f"   ep {e}: R {R[e]:.2f} pitch max(0-30) {p[:30].max():.2f} at {p[:30].argmax()} "
            f"max(all) {p.max():.2f} at {p.argmax()} vel mean(0-30) {v[:30].mean():.2f} "
            f"(100-200) {v[100:].mean():.2f} rootz min {obs[e, :, 0].min():.2f}"
        )
    good = np.argsort(R)[-1]
    p = np.abs(obs[good, :, 1])
    print(
        f"   best ep {good}: R {R[good]:.2f} pitch max(0-30) {p[:30].max():.2f} "
        f"vel(100-200) {obs[good, 100:, 8].mean():.2f}"
    )
