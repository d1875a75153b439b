"""What the certificates (:mod:`pbomac.running.certificate`) are computed from: the dependency
graphs of the data and their checked optimal covers (``X*(S)`` of the window graph, ``X*(D)`` of
the task graph; docs/theory.md §3), the split of the confidence ``delta`` over the statements, the
cost of the config's data-dependent choices, and each task's per-task constants (its cover's
independent units and ``ln xi``, the constant of ``kl^-1(e_hat, (KL + const) / units)``).
"""

from __future__ import annotations

import math

import numpy as np

from pbomac.bounds.kl import cover_log_xi
from pbomac.data.dataset import MultiTaskDataset
from pbomac.dgod import check_cover, check_window_cover, fractional_cover, task_graph, window_cover, window_graph
from pbomac.errors import PbomacError

# shares of the certificate's total delta (``certificate.cert_delta``)
DELTA_SHARES = {
    "paper": 0.05,
    "transfer_task_level": 0.15,
    "transfer_heldout": 0.1,
    "per_task_sample_level": 0.5,
    "per_task_monte_carlo": 0.1,
    "return_per_task": 0.05,
    "return_transfer": 0.05,
}


def checked_window_cover(dataset, tasks, k: int | None):
    """The window graph of ``tasks``' transitions and its optimal cover, checked to be an exact
    proper fractional cover of weight ``X*``."""
    graph = window_graph(dataset, k, tasks)
    cover = window_cover(graph)
    weight = check_window_cover(graph, cover)
    if abs(weight - cover.x_star) > 1e-9:
        raise PbomacError(f"window cover weight {weight} differs from X* = {cover.x_star}")
    return graph, cover


def sample_x_star(dataset, tasks, k: int | None) -> dict:
    """``X*(S)`` of the window graph of ``tasks``' transitions, with its checked optimal cover."""
    return x_star_record(*checked_window_cover(dataset, tasks, k))


def x_star_record(graph, cover) -> dict:
    """``X*(S)`` of a window graph and its checked cover, with the graph's size and model."""
    return {
        "x_star": cover.x_star,
        "window": graph.k,
        "vertices": graph.n_vertices,
        "sets": len(cover.sets),
        "model": "k-dependence window within trajectories, trajectories and tasks independent",
    }


def task_x_star(tasks) -> dict:
    """``X*(D)`` of the edgeless task graph (tasks drawn i.i.d.), with its checked cover."""
    graph = task_graph(tasks)
    x_star, cover = fractional_cover(graph)
    check_cover(graph, cover)
    return {"x_star": float(x_star), "vertices": graph.number_of_nodes(), "model": "tasks i.i.d. (edgeless)"}


def x_stars(setup, window: int | None | bool = False) -> tuple[dict, dict]:
    """Both graphs of ``setup``'s training tasks (``window`` overrides the config's ``dgod_window``)."""
    tasks = setup.train_tasks
    if window is False:
        return setup.sample_x_star, task_x_star(tasks)
    return sample_x_star(setup.training_dataset, tasks, window), task_x_star(tasks)


def delta_split(delta: float, n_tasks: int) -> dict:
    """How the total ``delta`` is shared (:data:`DELTA_SHARES`, summing to 1): every statement of
    the certificate holds at once with probability ``>= 1 - delta`` (union bound); the per-task
    shares are divided equally over the ``n_tasks`` meta-test tasks (``return_per_task`` and
    ``return_transfer`` are further divided by :func:`return_section` over the policies it covers)."""
    if not 0 < delta < 1:
        raise PbomacError(f"delta must be in (0, 1), got {delta}")
    n = max(1, n_tasks)
    return {
        "total": delta,
        "shares": dict(DELTA_SHARES),
        "n_tasks": n_tasks,
        "paper": DELTA_SHARES["paper"] * delta,
        "transfer_task_level": DELTA_SHARES["transfer_task_level"] * delta,
        "transfer_heldout": DELTA_SHARES["transfer_heldout"] * delta,
        "per_task_sample_level": DELTA_SHARES["per_task_sample_level"] * delta / n,
        "per_task_monte_carlo": DELTA_SHARES["per_task_monte_carlo"] * delta / n,
        "return_per_task": DELTA_SHARES["return_per_task"] * delta / n,
        "return_transfer": DELTA_SHARES["return_transfer"] * delta,
    }


def choices_cost(setup, tasks=None) -> tuple[list[dict], float]:
    """The config's data-dependent choices and their total cost in the bounds of ``tasks`` (default
    the meta-test tasks). A choice costs ``ln(candidates)`` nats (a union bound over the
    candidates), unless it names the ``tasks`` it looked at and they are disjoint from the
    certified ones, or belong to another benchmark (``env``): the certified data are then
    independent of the choice, which is free."""
    certified = set(setup.test_tasks if tasks is None else tasks)
    rows = []
    for c in setup.cfg.certificate.choices:
        seen = c.get("tasks")
        elsewhere = c.get("env", setup.cfg.env) != setup.cfg.env
        free = bool(seen) and (elsewhere or not certified & set(seen))
        rows.append(
            {
                **c,
                "cost_nats": 0.0 if free else math.log(c["candidates"]),
                "paid": (
                    (
                        "no: chosen on another benchmark's tasks"
                        if elsewhere
                        else "no: chosen on tasks disjoint from the certified ones"
                    )
                    if free
                    else "ln(candidates)"
                ),
            }
        )
    return rows, float(sum(r["cost_nats"] for r in rows))


def cover_units(part: MultiTaskDataset, task: int, k: int | None) -> dict:
    """The DGOD cover of one task's split under the window model: ``K`` samples, its weight ``X*``,
    the independent units ``K / X*`` and ``ln sum_j (w_j / W) xi(|C_j|)``."""
    graph, cover = checked_window_cover(part, [task], k)
    sizes = np.array([len(c) for c in cover.sets])
    return {
        "samples": graph.n_vertices,
        "x_star": float(cover.x_star),
        "window": graph.k,
        "units": graph.n_vertices / cover.x_star,
        "log_xi": cover_log_xi(sizes, cover.weights),
        "trajectory_span": trajectory_span(graph),
    }


def trajectory_span(graph) -> int:
    """The largest step span ``max t - min t`` within one trajectory of window graph ``graph``: a
    window ``k`` below it treats transitions of one trajectory more than ``k`` steps apart as
    independent."""
    if not len(graph.step):
        return 0
    _, which = np.unique(np.stack([graph.task.astype(np.int64), graph.traj]), axis=1, return_inverse=True)
    which = np.ravel(which)
    hi = np.full(which.max() + 1, np.iinfo(np.int64).min)
    lo = np.full(which.max() + 1, np.iinfo(np.int64).max)
    np.maximum.at(hi, which, graph.step)
    np.minimum.at(lo, which, graph.step)
    return int(np.max(hi - lo))


def window_assumption(window: int, span: int) -> str | None:
    """Why a per-task bound at dependency window ``window`` holds only under an assumption (``None``
    when the window covers whole trajectories, ``window >= span``)."""
    if window >= span:
        return None
    return (
        f"the window k = {window} is below the trajectories' step span {span}: the bound treats "
        f"transitions more than {window} steps apart as independent, which Markov trajectories break "
        f"(each state depends on every earlier one); it holds only under that assumption"
    )


def per_task_constants(setup, tasks, window: int | None | bool = False, delta: float | None = None, part=None):
    """For each task: its cover of the certified split (``Setup.part(tasks, "certified")``, or
    ``part``, a dataset holding the tasks: a collected context) (:func:`cover_units`) and the constant
    ``const = ln(candidates) + ln xi + ln(1/delta_i)`` of ``kl^-1(e_hat, (KL + const) / units)``."""
    cfg = setup.cfg.certificate
    split = delta_split(cfg.cert_delta if delta is None else delta, len(tasks))
    _, cost = choices_cost(setup, tasks)
    k = setup.cfg.dataset.window if window is False else window
    adapt = setup.part(tasks, "certified") if part is None else part
    rows = [cover_units(adapt, t, k) for t in tasks]
    consts = [cost + r["log_xi"] + math.log(1 / split["per_task_sample_level"]) for r in rows]
    return rows, consts, split
