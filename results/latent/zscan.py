"""Search a two-dimensional task latent for the smallest certified loss on each meta-test task.

    python results/latent/zscan.py RUN            # a pbomac-latent run with latent.z_dim 2

Adapts the run's meta-test tasks as ``pbomac certify`` does (the certify stream), then evaluates the
certified loss ``mean clip((d - eps/2) / (eps/2), 0, 1)``, ``d = ||pi(s, z) - a||_inf / a_max``, of the frozen
actor on each task's adaptation split at every ``z`` of a 41 x 41 grid over ``[-4, 4]^2``, at the adapted
posterior's mean and at every training posterior's mean. If no ``z`` reaches a small loss, no posterior
over ``z`` alone can certify the task below the bound at that loss (results/latent/README.md, session 21).
"""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import numpy as np

from pbomac.algos import latent as lt
from pbomac.running.streams import stream_key
from pbomac.running.train import load_run


def main(run: str, half_width: float = 4.0, points: int = 41) -> None:
    learner, state, _ = load_run(run)
    setup = learner.setup
    if setup.cfg.latent.z_dim != 2:
        raise SystemExit(f"{run}: latent.z_dim is {setup.cfg.latent.z_dim}; the grid search needs 2")
    tasks = tuple(setup.test_tasks)
    adaptation = learner.adapt(state, tasks, stream_key(setup.cfg.seed, "certify"))
    data, post = adaptation.data, adaptation.adapted.actor_post
    eps, a_max = setup.cfg.certificate.cert_epsilon, setup.max_action
    axis = np.linspace(-half_width, half_width, points)
    grid = jnp.asarray(np.stack(np.meshgrid(axis, axis), -1).reshape(-1, 2))
    for i, task in enumerate(tasks):
        n = int(data.size[i])
        obs, action = data.obs[i, :n], data.action[i, :n]

        def loss(z, obs=obs, action=action):
            d = jnp.max(jnp.abs(lt.actor_actions(state.actor.net, obs, z, a_max) - action), -1) / a_max
            return jnp.mean(jnp.clip((d - eps / 2) / (eps / 2), 0, 1))

        on_grid = np.asarray(jax.lax.map(loss, grid))
        best = int(np.argmin(on_grid))
        at_mean = float(loss(post.mean[i]))
        training = np.asarray(jax.lax.map(loss, state.actor.post.mean))
        print(
            f"task {task}: smallest loss on the grid {on_grid[best]:.4f} at z = {np.asarray(grid[best]).round(2)}; "
            f"at the adapted mean {at_mean:.4f}; best training latent {training.min():.4f} "
            f"(training task {int(np.argmin(training))})"
        )


if __name__ == "__main__":
    main(sys.argv[1])
