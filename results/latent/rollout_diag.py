"""Where do a pbomac-latent run's rollouts fail? Per-episode returns, velocities, flips."""

import sys

import numpy as np

from pbomac.envs import half_cheetah as h
from pbomac.running.reload import load_run
from pbomac.running.rollout import rollout
from pbomac.running.streams import stream_key

run = sys.argv[1]
episodes = int(sys.argv[2]) if len(sys.argv) > 2 else 10
overrides = {}
for a in sys.argv[3:]:
    k, v = a.split("=")
    overrides[k] = float(v) if "." in v or "e" in v else int(v)
learner, state, _ = load_run(run, overrides={"latent": overrides} if overrides else None)
setup = learner.setup
tasks = tuple(setup.test_tasks)
v = h.velocity_list(100)
ad = learner.adapt(state, tasks, stream_key(setup.cfg.seed, "evaluation", int(state.step)))
ro = rollout(setup.family, tasks, episodes, learner.policy(state, ad), seed=12345, record=True)
stats = ad.stats if hasattr(ad, "stats") else None
for i, t in enumerate(tasks):
    d = ro.data[i]
    obs = d.obs
    T = 200
    vel = obs[:, 8].reshape(episodes, -1).mean(1)
    flip = (np.abs(obs[:, 1]).reshape(episodes, -1).max(1) > 1.2).mean()
    data = setup.dataset.tasks[t]
    R = ro.returns[i]
    print(
        f"task {t} goal {v[t]:.2f}: return mean {R.mean():.1f} min {R.min():.1f} max {R.max():.1f} | "
        f"episode mean vel {np.round(vel, 2)} | flipped {flip:.2f} | data vel {data.obs[:, 8].mean():.2f} "
        f"data rooty max {np.abs(data.obs[:, 1]).max():.2f}",
        flush=True,
    )
np.savez(
    "/tmp/diag/rollouts.npz",
    **{f"obs{t}": ro.data[i].obs for i, t in enumerate(tasks)},
    **{f"act{t}": ro.data[i].action for i, t in enumerate(tasks)},
    returns=ro.returns,
)
