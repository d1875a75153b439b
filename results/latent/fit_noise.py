"""How much of a task's return is its own-prior fit's random draw? (session 25, results/latent/README.md)

    python results/latent/fit_noise.py RUN      # e.g. runs/cv100-val3 (validation tasks only)

Adapts RUN's meta-test tasks three times with the carve-out's fit settings (the ``latent`` fit
fields of ``cheetah-vel-100-latent-tasks30-49.json``), each with another adaptation key (another fit
draw: minibatches and observation noise), and rolls each out for 20 episodes on one fixed
environment seed; prints per task the normalised return (of the mean return) and the share of
episodes below 0.5 (stuck). :func:`carve_out_learner` and :func:`adapted` serve stuck_starts.py too.
"""

import json
import sys
from pathlib import Path

import jax
import numpy as np

from pbomac.algos.latent import PRIOR_FIT_FIELDS
from pbomac.bounds.returns import episode_costs
from pbomac.running.reload import load_run
from pbomac.running.rollout import rollout
from pbomac.running.streams import stream_key

CARVE_OUT = Path(__file__).with_name("cheetah-vel-100-latent-tasks30-49.json")
EPISODES, ENV_SEED = 20, 777


def carve_out_learner(run: str, fit: dict | None = None):
    """``(learner, state, bounds)``: ``run`` reloaded with the carve-out config's fit fields (or the
    ``latent`` fields ``fit``), and each meta-test task's ``(R_random, R_data)`` from the run's summary
    (the return certificate's)."""
    if fit is None:
        latent = json.loads(CARVE_OUT.read_text())["latent"]
        fit = {name: latent[name] for name in PRIOR_FIT_FIELDS if name in latent}
    learner, state, _ = load_run(run, overrides={"latent": fit})
    rows = json.loads((Path(run) / "summary.json").read_text())["bound"]["return"]["mean_policy"]["per_task"]
    return learner, state, {r["task"]: (r["r_random"], r["r_data"]) for r in rows}


def draw_key(learner, state, draw: int):
    """The adaptation key of fit draw ``draw``."""
    return jax.random.fold_in(stream_key(learner.setup.cfg.seed, "evaluation", int(state.step)), 1000 + draw)


def adapted(learner, state, draw: int, record: bool = False, adaptation=None):
    """The meta-test tasks adapted with fit draw ``draw`` (or ``adaptation``, that draw's) and rolled
    out: ``(tasks, rollouts)``."""
    tasks = tuple(learner.setup.test_tasks)
    if adaptation is None:
        adaptation = learner.adapt(state, tasks, draw_key(learner, state, draw))
    policy = learner.policy(state, adaptation)
    return tasks, rollout(learner.setup.family, tasks, EPISODES, policy, seed=ENV_SEED, record=record)


def draw_returns(learner, state, bounds, draw: int) -> tuple[list, list, list]:
    """Fit draw ``draw``: ``(tasks, normalised return of each task's mean return, share of its
    episodes below 0.5)``."""
    tasks, ro = adapted(learner, state, draw)
    norm = [1 - float(episode_costs(np.mean(ro.returns[i]), *bounds[t])) for i, t in enumerate(tasks)]
    stuck = [float(np.mean(episode_costs(ro.returns[i], *bounds[t]) > 0.5)) for i, t in enumerate(tasks)]
    return list(tasks), norm, stuck


def main(run: str) -> None:
    learner, state, bounds = carve_out_learner(run)
    for draw in range(3):
        tasks, norm, stuck = draw_returns(learner, state, bounds, draw)
        cells = " ".join(f"{t}:{v:.2f}/{st:.2f}" for t, v, st in zip(tasks, norm, stuck, strict=True))
        print(f"fit draw {draw}: {cells} | mean {np.mean(norm):.3f} worst {min(norm):.3f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1])
