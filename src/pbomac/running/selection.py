"""Settings chosen on validation tasks: :func:`choose` reads the finished validation trials of
the spec's ``select`` blocks and picks, per (algorithm, benchmark), the best grid point.

With ``select``, each (algorithm in ``select.algos``, benchmark in ``select.benchmarks``; each pair
in one block at most) first runs one validation trial per ``select.vary`` point and select seed
(:func:`pbomac.running.expansion.expand_selection`), with ``validation_tasks = K``: meta-trained
without the last ``K`` training tasks and meta-tested on them. The point with the best mean
``metric`` (:data:`pbomac.running.scores.METRICS`) is chosen, and the experiment's own trials then
meta-train on all training tasks with it and meta-test once on the meta-test tasks. Each chosen
key is recorded in the trial's ``certificate.choices`` with the validation tasks it looked at
(disjoint from the meta-test tasks, so the certificates do not pay for it). Validation trials live
under ``trials/select/``; ``experiment.json`` holds them and the choice under ``selection``.

A benchmark without tasks to validate on (Fwd-Back meta-tests on its two training tasks) can take
the choice of a block with one benchmark: ``"apply_to": ["cheetah-dir"]`` gives the block's
algorithms there the point chosen on the block's benchmark. The choice then looked at another
task family's data only (``certificate.choices`` names its ``env``), so it is free as well.
"""

from __future__ import annotations

import os
import typing
from pathlib import Path

from pbomac.errors import RunDirError
from pbomac.running.aggregate import SUMMARY_FILE
from pbomac.running.expansion import _grid
from pbomac.running.records import Summary, TrialRecord
from pbomac.running.scores import METRICS
from pbomac.running.spec import ExperimentSpec, experiment_spec


def choose(
    spec: str | os.PathLike | dict | ExperimentSpec, records: typing.Sequence[TrialRecord], exp_dir: str | os.PathLike
) -> dict | None:
    """The selection from the finished validation trials ``records``: per selected (algorithm,
    benchmark), each grid point's mean ``metric`` over its seeds and the best point (``chosen``,
    ``None`` until every point has all its seeds). Ties go to the first point in grid order."""
    spec = experiment_spec(spec)
    if not spec.select:
        return None
    groups = []
    for block in spec.select:
        sense, value_of = METRICS[block.metric]
        for algo in block.algos:
            for bench in (b for b in spec.benchmark_ids if b in block.benchmarks):
                scores: list[dict[str, typing.Any]]
                scores, tasks, env = [], None, None
                for point in _grid(block.vary):
                    recs = [r for r in records if r.algo == algo and r.benchmark == bench and r.vary == point]
                    values, missing = [], []
                    for r in recs:
                        summary = _summary(Path(exp_dir) / r.dir)
                        value = value_of(summary) if summary else None
                        if value is None:
                            missing.append(r.id)
                        else:
                            assert summary is not None  # the value came from it
                            values.append(float(value))
                            if summary.meta_test.tasks is not None:
                                tasks = list(summary.meta_test.tasks)
                            env = summary.env if summary.env is not None else env
                    scores.append(
                        {
                            "point": point,
                            "mean": sum(values) / len(values) if values else None,
                            "seeds": len(values),
                            "missing": missing,
                        }
                    )
                complete = all(not sc["missing"] and sc["seeds"] for sc in scores)
                pick = min if sense == "min" else max
                best = pick(scores, key=lambda sc: sc["mean"]) if complete else None
                group = {
                    "algo": algo,
                    "benchmark": bench,
                    "env": env,
                    "grid": block.vary,
                    "at": block.at,
                    "metric": block.metric,
                    "sense": sense,
                    "validation_tasks": block.validation_tasks,
                    "seeds": list(block.seeds),
                    "chosen": dict(best["point"]) if best else None,
                    "validation_task_ids": list(tasks or []),
                    "scores": scores,
                }
                groups.append(group)
                # a benchmark without tasks to validate on takes the choice made here
                groups += [{**group, "benchmark": target, "applied_from": bench} for target in block.apply_to]
    first = spec.select[0]
    return {
        "metric": first.metric,
        "sense": METRICS[first.metric][0],
        "validation_tasks": first.validation_tasks,
        "groups": groups,
    }


def _summary(run: Path) -> Summary | None:
    """The run's summary, ``None`` when it has none or cannot be read (the trial counts as missing)."""
    try:
        return Summary.read(run / SUMMARY_FILE)
    except RunDirError:
        return None
