"""The certificate: Theorem 1 evaluated for a trained run (THEORY.md sections 3-4).

``X*(S)`` comes from the sample-level dependency graph of the training data (the ``k``-window
model, its optimal cover checked before use) and ``X*(D)`` from the task graph (edgeless: tasks
i.i.d. from ``tau``). The loss is a bounded surrogate, the critic's squared TD error clipped to
``[0, b]`` (*our choice*): its empirical value on the training tasks' data enters the bound, and
the same surrogate measured on the meta-test tasks after adaptation is reported beside it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from pbomac.algos import pbomac as pb
from pbomac.bounds.pac_bayes import expected_kl_posterior_prior, kl_hyper, theorem1, tightened_theorem1
from pbomac.dgod import check_cover, check_window_cover, fractional_cover, task_graph, window_cover, window_graph
from pbomac.errors import PbomacError


def sample_x_star(dataset, tasks, k: int | None) -> dict:
    """``X*(S)`` of the window graph of ``tasks``' transitions, with its checked optimal cover."""
    graph = window_graph(dataset, k, tasks)
    cover = window_cover(graph)
    weight = check_window_cover(graph, cover)
    if abs(weight - cover.x_star) > 1e-9:
        raise PbomacError(f"window cover weight {weight} differs from X* = {cover.x_star}")
    return {"x_star": cover.x_star, "window": graph.k, "vertices": graph.n_vertices,
            "sets": len(cover.sets), "model": "k-dependence window within trajectories, "
            "trajectories and tasks independent"}


def task_x_star(tasks) -> dict:
    """``X*(D)`` of the edgeless task graph (tasks drawn i.i.d.), with its checked cover."""
    graph = task_graph(tasks)
    x_star, cover = fractional_cover(graph)
    check_cover(graph, cover)
    return {"x_star": float(x_star), "vertices": graph.number_of_nodes(), "model": "tasks i.i.d. (edgeless)"}


def x_stars(setup, window: int | None | bool = False) -> tuple[dict, dict]:
    """Both graphs of ``setup``'s training tasks (``window`` overrides the config's ``dgod_window``)."""
    cfg = setup.cfg.pbomac
    k = pb.dgod_window(cfg) if window is False else window
    tasks = setup.train_tasks
    return sample_x_star(setup.dataset, tasks, k), task_x_star(tasks)


def certificate(setup, state: pb.AgentState, adapted_test: pb.AgentState, test_data: pb.TaskArrays, key,
                window: int | None | bool = False, delta: float | None = None, grid_size: int = 32) -> dict:
    """Every term of Theorem 1 (at the training objective's ``lambda_ratio``, also at the paper's
    ``lambda_ratio = 1`` when it differs, and the tightened grid-``lambda`` form) for the critic's
    bounded surrogate loss, with the same surrogate measured on the meta-test tasks."""
    cfg = setup.cfg.pbomac
    delta = cfg.delta if delta is None else delta
    tasks, _, train_data = setup.train
    n, m = len(tasks), setup.m(tasks)
    graph_s, graph_d = x_stars(setup, window)
    xs, xd = graph_s["x_star"], graph_d["x_star"]
    surrogate = pb.make_surrogate_fn(cfg, setup.max_action)
    k1, k2 = jax.random.split(key)
    empirical = float(jnp.mean(surrogate(state, train_data, k1)))
    held_out = float(jnp.mean(surrogate(adapted_test, test_data, k2)))
    kl_hq = float(kl_hyper(state.critic_prior.mean, state.critic_prior.log_var, cfg.kappa_prior, cfg.kappa_post))
    ekl = float(jnp.sum(jax.vmap(expected_kl_posterior_prior, in_axes=(0, 0, None, None, None))(
        state.critic_post.mean, state.critic_post.log_var, state.critic_prior.mean, state.critic_prior.log_var,
        cfg.kappa_post)))
    b = cfg.loss_bound
    c = cfg.lambda_ratio
    paper = theorem1(empirical, kl_hq, ekl, n, m, delta, b, xs, xd, c)
    value = paper.pop("value")
    tight = tightened_theorem1(empirical, kl_hq, ekl, n, m, delta, b, xs, xd, grid_size)
    tight_value = tight["terms"].pop("value")
    return {
        "value": value,
        "terms": paper,
        "vacuous": bool(value > b),
        "lambda_ratio": c,
        **({"paper_lambda": theorem1(empirical, kl_hq, ekl, n, m, delta, b, xs, xd)} if c != 1 else {}),
        "tightened": {**tight, "value": tight_value, "vacuous": bool(tight_value > b)},
        "loss": f"critic squared TD error (Q1(s,a) - y)^2 clipped to [0, {b}], y from the target networks",
        "loss_range": [0.0, b],
        "meta_test_surrogate": held_out,
        "kl_hyper": kl_hq, "kl_tasks_sum": ekl,
        "n": n, "m": m, "delta": delta,
        "x_star_s": xs, "x_star_d": xd,
        "sample_graph": graph_s, "task_graph": graph_d,
        "assumption": f"dependency graphs: X*(S) = {xs:g} ({graph_s['model']}, k = {graph_s['window']}), "
                      f"X*(D) = {xd:g} ({graph_d['model']})",
    }
