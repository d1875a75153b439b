"""How well can any network imitate each meta-test task's expert? A per-task imitation ceiling.

    python results/latent/ceiling.py RUN [STEPS]     # a pbomac-latent run (any z_dim)

For each meta-test task of ``RUN``, a fresh actor of the run's architecture (no latent) is fitted by
behaviour cloning (mean squared error, Adam) on that task's own adaptation split, with the run's
normaliser, and its loss ``mean clip((d - eps/2) / (eps/2), 0, 1)``, ``d = ||pi(s) - a||_inf / a_max``
(the certified loss of docs/certificates.md at the run's ``cert_epsilon``), is measured on the task's
held-out trajectories, which it never saw. Beside it, the run's frozen latent network at the adapted
posterior's mean (``pbomac certify``'s adaptation, the certify stream) on the same two splits.

A network that was fitted on the task's own data is the most any learner can expect of imitation from
35 trajectories: if its held-out loss is far above the loss a certificate needs (about 0.02 for a
per-task bound below 0.3 at 45 trajectories), the expert's actions are not predictable from the states
to that precision, and no posterior, over a latent or over every weight, certifies the task below 0.3
on this data. If it is small where the latent network's is large, the latent network is what fails
(results/latent/README.md, session 22).
"""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import optax

from pbomac.algos import latent as lt
from pbomac.algos import td3bc
from pbomac.running.streams import stream_key
from pbomac.running.train import load_run


def ramp_loss(pi, action, a_max: float, eps: float):
    """``mean clip((d - eps/2) / (eps/2), 0, 1)`` with ``d = ||pi - a||_inf / a_max``."""
    d = jnp.max(jnp.abs(pi - action), -1) / a_max
    return jnp.mean(jnp.clip((d - eps / 2) / (eps / 2), 0, 1))


def fit_actor(key, obs, action, hidden, a_max: float, steps: int, batch: int = 256, lr: float = 3e-4):
    """Behaviour cloning of ``a`` from ``s``: ``min E ||a_max tanh(f(s)) - a||^2`` by Adam."""
    k_init, k_batch = jax.random.split(key)
    actor, _ = td3bc.init_networks(k_init, k_init, obs.shape[-1], action.shape[-1], hidden)
    params = actor.mean
    tx = optax.adam(lr)

    def step(carry, k):
        params, opt = carry
        rows = jax.random.randint(k, (batch,), 0, obs.shape[0])
        loss, grad = jax.value_and_grad(lambda p: jnp.mean((td3bc.actor(p, obs[rows], a_max) - action[rows]) ** 2))(
            params
        )
        updates, opt = tx.update(grad, opt, params)
        return (optax.apply_updates(params, updates), opt), loss

    (params, _), _ = jax.lax.scan(step, (params, tx.init(params)), jax.random.split(k_batch, steps))
    return params


def main(run: str, steps: int = 20000) -> None:
    learner, state, _ = load_run(run)
    setup = learner.setup
    cfg = setup.cfg
    tasks = tuple(setup.test_tasks)
    eps, a_max = cfg.certificate.cert_epsilon, setup.max_action
    adaptation = learner.adapt(state, tasks, stream_key(cfg.seed, "certify"))
    data, post = adaptation.data, adaptation.adapted.actor_post
    stats, _, _ = setup.adaptation_data(tasks)
    held = setup.arrays(tasks, stats, setup.part(tasks, "heldout"))
    print(f"{run}: eps {eps}, per-task behaviour cloning {steps} Adam steps, hidden {cfg.td3bc.hidden}")
    print(
        "| task | adapt rows | held-out rows | BC on the task: adapt (in-sample) | BC: held out "
        "| latent at mean: adapt | latent: held out |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for i, task in enumerate(tasks):
        n, h = int(data.size[i]), int(held.size[i])
        obs, action = data.obs[i, :n], data.action[i, :n]
        h_obs, h_action = held.obs[i, :h], held.action[i, :h]
        params = jax.jit(fit_actor, static_argnums=(3, 4, 5))(
            jax.random.PRNGKey(task), obs, action, tuple(cfg.td3bc.hidden), a_max, steps
        )
        bc_in = float(ramp_loss(td3bc.actor(params, obs, a_max), action, a_max, eps))
        bc_out = float(ramp_loss(td3bc.actor(params, h_obs, a_max), h_action, a_max, eps))
        z = post.mean[i]
        lat_in = float(ramp_loss(lt.actor_actions(state.actor.net, obs, z, a_max), action, a_max, eps))
        lat_out = float(ramp_loss(lt.actor_actions(state.actor.net, h_obs, z, a_max), h_action, a_max, eps))
        print(f"| {task} | {n} | {h} | {bc_in:.4f} | {bc_out:.4f} | {lat_in:.4f} | {lat_out:.4f} |", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], *(int(a) for a in sys.argv[2:3]))
