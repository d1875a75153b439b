"""Is the start instability the network's size? (session 26, diagnostic D3, validation tasks only)

    python results/latent/width_probe.py RUN [HIDDEN ...]   # e.g. runs/cv100-val3 64,64 256,256

For each meta-test task of ``RUN``, fresh actors without a latent (widths ``HIDDEN``, default
``64,64`` and ``256,256``) are fitted by behaviour cloning (ceiling.py's ``fit_actor``: 15,000 Adam
steps, lr 3e-4, minibatch 256) on what the own-prior fit reads: the task's normaliser split with the
carve-out's start copies (``prior_fit_data``), normalised as fit_noise.py's draw 0 normalises it; each
is rolled out as fit_noise.py rolls out (20 episodes, one fixed environment seed), two fit draws per
width. Beside them, fit_noise.py's draw 0 (the own prior at the carve-out's settings, 64 x 64 from the
meta-trained network). Not a candidate: a from-scratch network carries no meta-learned prior and no
certificate here; it says whether five trajectories can teach a wider network a stable start.
"""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import numpy as np
from ceiling import fit_actor
from fit_noise import ENV_SEED, EPISODES, adapted, carve_out_learner, draw_key

from pbomac.algos import td3bc
from pbomac.bounds.returns import episode_costs
from pbomac.running.certified_learners import prior_fit_data
from pbomac.running.rollout import rollout

STEPS = 15000


def normalised(ro, tasks, bounds) -> list[float]:
    return [1 - float(episode_costs(np.mean(ro.returns[i]), *bounds[t])) for i, t in enumerate(tasks)]


def main(run: str, widths: list[tuple[int, ...]]) -> None:
    learner, state, bounds = carve_out_learner(run)
    setup, a_max = learner.setup, learner.setup.max_action
    tasks = tuple(setup.test_tasks)
    adaptation = learner.adapt(state, tasks, draw_key(learner, state, 0))
    _, ro = adapted(learner, state, 0, adaptation=adaptation)
    rows = {"own prior (draw 0)": normalised(ro, tasks, bounds)}
    fit = setup.arrays(tasks, adaptation.stats, prior_fit_data(setup.part(tasks, "norm"), setup.cfg.latent))
    fit_fn = jax.jit(fit_actor, static_argnums=(3, 4, 5))
    for hidden in widths:
        for draw in range(2):
            nets = []
            for i, task in enumerate(tasks):
                n = int(fit.size[i])
                key = jax.random.fold_in(jax.random.PRNGKey(task), draw)
                nets.append(fit_fn(key, fit.obs[i, :n], fit.action[i, :n], hidden, a_max, STEPS))
            policy = td3bc.make_policy(jax.tree.map(lambda *w: jnp.stack(w), *nets), adaptation.stats, a_max)
            ro = rollout(setup.family, tasks, EPISODES, policy, seed=ENV_SEED)
            rows[f"BC {'x'.join(map(str, hidden))}, draw {draw}"] = normalised(ro, tasks, bounds)
            print(f"{'x'.join(map(str, hidden))} draw {draw}: done", flush=True)
    print("| actor | " + " | ".join(map(str, tasks)) + " | mean | worst |")
    print("| --- " * (len(tasks) + 3) + "|")
    for name, values in rows.items():
        cells = " | ".join(f"{v:.2f}" for v in values)
        print(f"| {name} | {cells} | {np.mean(values):.3f} | {min(values):.3f} |")


if __name__ == "__main__":
    shapes = [tuple(int(x) for x in a.split(",")) for a in sys.argv[2:]] or [(64, 64), (256, 256)]
    main(sys.argv[1], shapes)
