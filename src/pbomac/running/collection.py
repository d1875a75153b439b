"""``pbomac collect`` and ``pbomac demo``'s first step: a benchmark's expert data collected (or a
finished collection kept) and its behaviour returns reported."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from pbomac.errors import ConfigError


def collect_expert_data(
    env: str,
    out: Path,
    seed: int,
    env_steps: int | None,
    n_trajectories: int,
    env_options: dict | None = None,
    progress: bool = True,
    envs_per_task: int = 1,
    asynchronous: bool = False,
    expert: str = "sac",
    action_noise: float = 0.1,
    force: bool = False,
    hidden: tuple[int, ...] | None = None,
    log=print,
):
    """Collect ``env``'s offline data into ``out/dataset.npz`` with per-task SAC experts (``expert``
    ``"sac"``: :func:`pbomac.data.collect.collect`) or MetaWorld's scripted policies (``"scripted"``),
    keeping a finished collection of the same arguments unless ``force``; ``hidden`` replaces the
    SAC networks' widths of the family's default budget; ``log`` the phases, the
    throughput and the behaviour return per task. Returns the dataset."""
    from pbomac.data.collect import collect, default_budget, family_fields, finished_collection, record_arguments
    from pbomac.envs import get_family

    family = get_family(env, **(env_options or {}))
    if expert == "scripted":
        if hidden is not None:
            raise ConfigError("--hidden sets the SAC experts' widths; the scripted expert has no network")
        from pbomac.data.scripted import collect_scripted

        arguments = {
            "expert": "scripted",
            "env": family.id,
            "family": family_fields(family),
            "tasks": list(family.all_tasks),
            "seed": seed,
            "trajectories": n_trajectories,
            "action_noise": action_noise,
        }
        dataset, report = finished_collection(out, arguments, force), None
        already = dataset is not None
        if already:
            log(f"{out / 'dataset.npz'} is already collected with these arguments (pass --force to collect again)")
        else:
            log(
                f"rolling out the scripted expert: {len(family.all_tasks)} {family.id} tasks x "
                f"{n_trajectories} trajectories, action noise {action_noise}"
            )
            dataset = record_arguments(
                collect_scripted(family, out, n_trajectories=n_trajectories, action_noise=action_noise, seed=seed),
                arguments,
            )
    else:
        dataset, report = collect(
            family,
            out,
            seed=seed,
            env_steps=env_steps,
            n_trajectories=n_trajectories,
            progress=progress,
            tasks=family.all_tasks,
            envs_per_task=envs_per_task,
            asynchronous=asynchronous,
            force=force,
            config=None if hidden is None else dataclasses.replace(default_budget(family)["config"], hidden=hidden),
            log=log,
        )
        already = report.get("already_collected", False)
    assert dataset is not None  # found already collected, or just collected
    log_collection(dataset, report, out, n_trajectories, already, log)
    return dataset


def log_collection(dataset, report: dict | None, out: Path, n_trajectories: int, already: bool, log=print) -> None:
    """``log`` what a collection wrote (or kept), SAC's throughput (from ``report``, ``None`` for the
    scripted expert) and the behaviour return per task (and MetaWorld's success rate)."""
    log(
        f"{'kept' if already else 'wrote'} {out / 'dataset.npz'}: {len(dataset.tasks)} tasks x "
        f"{n_trajectories} trajectories ({dataset.behaviour})"
    )
    rates = (report or {}).get("throughput") or {"env_steps_per_s": None}
    if rates["env_steps_per_s"]:
        assert report is not None  # the rates come from the report
        log(
            f"SAC: {report['env_steps_per_task']} env steps and {report['gradient_steps_per_task']} "
            f"gradient steps per task; {rates['env_steps_per_s']:.0f} env steps/s, "
            f"{rates['gradient_steps_per_s_per_task']:.1f} gradient steps/s per task "
            f"({len(dataset.tasks)} tasks in parallel), {report['train_time_s']:.0f} s training"
        )
    log("behaviour return per task (mean ± std over trajectories):")
    for k, t in dataset.tasks.items():
        r = t.trajectory_returns()
        log(f"  task {k:3d}: {r.mean():9.3f} ± {r.std():.3f}")
    log(f"  all tasks: {dataset.mean_return():9.3f}")
    if "mean_success_rate" in dataset.extra:
        log(f"  success rate (MetaWorld's flag, any step), all tasks: {dataset.extra['mean_success_rate']:.3f}")
