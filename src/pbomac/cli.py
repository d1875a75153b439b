"""The ``pbomac`` command line: ``envs``, ``presets``, ``algos``, ``collect``, ``train``, ``evaluate``, ``certify``,
``check-data``, ``data export``, ``experiment``, ``demo``."""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

from pbomac.errors import PbomacError

DEMO_STEPS = 4000


# --------------------------------------------------------------------------------------------
# commands


def cmd_envs(args) -> int:
    from pbomac.envs import DESCRIPTIONS, FAMILIES

    for env_id in FAMILIES:
        print(f"{env_id:<22} {'pbomac/' + env_id + '-v0':<31} {DESCRIPTIONS.get(env_id, '')}")
    return 0


def cmd_presets(args) -> int:
    import json

    from pbomac.presets import config_path, experiment_specs, spec_path, train_presets

    print(f"train presets (pbomac train --config NAME), in {config_path(train_presets()[0]).parent}:")
    width = max(map(len, train_presets() + experiment_specs()))
    for name in train_presets():
        data = json.loads(config_path(name).read_text())
        print(f"  {name:<{width}}  {data.get('env', '?')}, {data.get('steps', 'default')} meta-steps")
    print("experiments (pbomac experiment NAME):")
    for name in experiment_specs():
        data = json.loads(spec_path(name).read_text())
        benchmarks = ", ".join(str(b.get("id")) for b in data.get("benchmarks", []))
        print(f"  {name:<{width}}  {len(data.get('algos', []))} algorithms x {benchmarks}")
    return 0


def cmd_algos(args) -> int:
    from pbomac.algos.registry import ALGORITHMS

    width = max(len(a) for a in ALGORITHMS)
    for spec in ALGORITHMS.values():
        print(f"{spec.id:<{width}}  {spec.summary}")
        if args.verbose:
            print(f"{'':<{width}}  isolates: {spec.isolates}")
    return 0


def cmd_collect(args) -> int:
    from pbomac.io import output_dir
    from pbomac.running.collection import collect_expert_data

    for flag, value in (
        ("--budget", args.budget),
        ("--trajectories", args.trajectories),
        ("--envs-per-task", args.envs_per_task),
    ):
        if value is not None and value < 1:
            raise PbomacError(f"{flag} must be >= 1, got {value}")
    from pbomac.algos.checks import MAX_SEED

    if not 0 <= args.seed <= MAX_SEED:
        raise PbomacError(f"--seed must be in [0, {MAX_SEED}] (31-bit seeds), got {args.seed}")
    if not args.action_noise >= 0 or args.action_noise == float("inf"):
        raise PbomacError(f"--action-noise must be a finite number >= 0, got {args.action_noise}")
    hidden = _parse_widths("--hidden", args.hidden)
    from pbomac.io import collection_lock

    out = output_dir(args.out)
    with collection_lock(out):  # a concurrent collect into the same folder waits, then finds this one's data
        collect_expert_data(
            args.env,
            out,
            args.seed,
            args.budget,
            args.trajectories,
            progress=not args.no_progress,
            envs_per_task=args.envs_per_task,
            asynchronous=args.async_envs,
            expert=args.expert or ("scripted" if args.env.startswith("metaworld-") else "sac"),
            action_noise=args.action_noise,
            force=args.force,
            hidden=hidden,
            log=print,
        )
    return 0


def _parse_widths(flag: str, text: str | None) -> tuple[int, ...] | None:
    """``"64,64"`` -> ``(64, 64)``; ``None`` stays ``None``; anything but positive integers is an error."""
    if text is None:
        return None
    try:
        widths = tuple(int(w) for w in text.split(","))
    except ValueError:
        widths = ()
    if not widths or min(widths) < 1:
        raise PbomacError(f"{flag} must be comma-separated positive integers such as 64,64, got {text!r}")
    return widths


def cmd_train(args) -> int:
    from pbomac.io import output_dir
    from pbomac.running.config import resolve
    from pbomac.running.report import format_summary
    from pbomac.running.rundir import check_run_files
    from pbomac.running.train import train

    cfg = resolve(args)
    out = output_dir(args.out)
    if (out / "checkpoint.npz").exists():
        check_run_files(out)
    summary = train(cfg, out, progress=not args.no_progress, tensorboard=args.log == "tensorboard")
    print(format_summary(summary))
    print(f"run directory: {args.out}")
    return 0


def cmd_evaluate(args) -> int:
    from pbomac.running.overrides import overrides_from_args
    from pbomac.running.reload import evaluate_run
    from pbomac.running.report import format_summary
    from pbomac.running.rundir import check_run_files

    check_run_files(Path(args.run))
    summary = evaluate_run(args.run, args.data, args.test_tasks, overrides_from_args(args))
    print(format_summary(summary))
    print(f"wrote {summary['out']}")
    return 0


def cmd_certify(args) -> int:
    from pbomac.running.certify import CERTIFICATE_FILE, certify_trained_run
    from pbomac.running.overrides import overrides_from_args, window_from_args
    from pbomac.running.report import format_certificate

    overrides = overrides_from_args(args)
    cert = certify_trained_run(args.run, args.data, overrides, window_from_args(args), args.grid_size, log=print)
    print(format_certificate(cert))
    print(f"wrote {Path(args.run) / CERTIFICATE_FILE}")
    return 0


def cmd_check_data(args) -> int:
    """Re-simulate logged transitions; exit 1 with a one-line reason when a task is above tolerance."""
    from dataclasses import replace

    from pbomac.data.check import DEFAULT_TOLERANCES, check_dataset, family_for_check, format_table, load_for_check
    from pbomac.errors import ConfigError
    from pbomac.io import output_dir, write_json

    if args.out:
        output_dir(args.out)
    family = family_for_check(args.env, args.n_tasks)
    tol = DEFAULT_TOLERANCES[family.id]
    given = {"reward_median": args.reward_tol, "reward_p90": args.reward_p90_tol, "param": args.param_tol}
    for name, value in given.items():
        if value is not None and not value >= 0:
            raise ConfigError(f"tolerance {name} must be >= 0, got {value}")
    tol = replace(tol, **{k: v for k, v in given.items() if v is not None})
    limit = None if args.transitions is not None and args.transitions < 0 else args.transitions
    dataset = load_for_check(args.data, family)
    report = check_dataset(family, dataset, limit, tol)
    print(format_table(report))
    if args.out:
        write_json(Path(args.out) / "check.json", report)
        print(f"wrote {Path(args.out) / 'check.json'}")
    if not report["passed"]:
        print(f"pbomac: check-data failed: {report['reason']}", file=sys.stderr)
        return 1
    return 0


def cmd_data_export(args) -> int:
    """Write a dataset (any form ``--data`` reads) as local Minari datasets ``NAME/task-<k>-v0``."""
    from pbomac.data import load_every_task
    from pbomac.data.minari_io import datasets_root, export_minari

    dataset = load_every_task(args.dir, env=args.env, n_tasks=args.n_tasks)
    ids = export_minari(dataset, args.minari)
    print(
        f"wrote {len(ids)} Minari datasets {ids[0]} .. {ids[-1]} ({dataset.env}, "
        f"{sum(len(t) for t in dataset.tasks.values())} transitions) under {datasets_root()}"
    )
    print(f"train on it with --data minari:{args.minari}")
    return 0


def cmd_experiment(args) -> int:
    from pbomac.presets import spec_path
    from pbomac.running.aggregate import aggregate_experiment
    from pbomac.running.experiment import failed, load_spec, only_benchmarks, run_experiment

    spec: Path | dict  # the spec file, then with --benchmarks the spec itself
    spec = spec_path(args.name)
    if not spec.is_file():
        raise PbomacError(
            f"no experiment {args.name!r}: {spec} does not exist (pbomac presets lists the packaged ones)"
        )
    if args.aggregate_only:  # the records rebuilt from the spec and the trial folders, then aggregated
        run_experiment(spec, args.out, run_trials=False, aggregate=False, progress=False)
        result = aggregate_experiment(Path(args.out) / load_spec(spec)["name"])
        print(f"aggregated {result['finished']} finished trials: {', '.join(result['files'])}")
        return 0
    if args.benchmarks:
        spec = only_benchmarks(load_spec(spec), [b.strip() for b in args.benchmarks.split(",") if b.strip()])
    records = run_experiment(
        spec,
        args.out,
        address=args.address,
        num_cpus=args.num_cpus,
        cpus_per_trial=args.cpus_per_trial,
        trial_retries=args.trial_retries,
        ray_mode=not args.local,
        progress=not args.no_progress,
    )
    bad = failed(records)
    for rec in bad:
        print(f"pbomac: trial {rec['id']} failed: {rec['error']}", file=sys.stderr)
    return 1 if bad else 0


def cmd_demo(args) -> int:
    from pbomac.data.cache import cached_data_dir
    from pbomac.io import output_dir
    from pbomac.presets import config_path
    from pbomac.running.collection import collect_expert_data
    from pbomac.running.config import config_from_json, load_config_file, with_overrides
    from pbomac.running.report import format_summary
    from pbomac.running.train import train

    output_dir(args.out)
    data_dir = output_dir(args.data_cache, "--data-cache") if args.data_cache else cached_data_dir("point-robot-wind")
    if (data_dir / "dataset.npz").exists():
        print(f"using cached expert data {data_dir / 'dataset.npz'}")
    else:
        print(f"step 1/2: collecting expert data with per-task SAC into {data_dir}")
        collect_expert_data(
            "point-robot-wind",
            data_dir,
            seed=0,
            env_steps=None,
            n_trajectories=50,
            progress=not args.no_progress,
            log=print,
        )
    print(f"step 2/2: meta-training PBOMAC for {args.steps} meta-steps into {args.out}")
    preset = config_from_json(load_config_file(config_path("point-robot-wind")))  # its validated settings
    cfg = with_overrides(preset, {"data": str(data_dir), "steps": args.steps, "seed": args.seed})
    summary = train(cfg, args.out, progress=not args.no_progress)
    print(format_summary(summary))
    print(f"run directory: {args.out} (summary.json, metrics.csv, curve.png, checkpoint.npz)")
    return 0


# --------------------------------------------------------------------------------------------
# the parser: one function per subcommand, in the order ``pbomac --help`` lists them


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pbomac", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (
        _add_listings,
        _add_collect,
        _add_train,
        _add_evaluate,
        _add_certify,
        _add_check_data,
        _add_data,
        _add_experiment,
        _add_demo,
    ):
        add(sub)
    return parser


def _add_listings(sub) -> None:
    p = sub.add_parser("envs", help="list the registered benchmarks")
    p.set_defaults(fn=cmd_envs)

    p = sub.add_parser("presets", help="list the packaged train presets and experiment specs")
    p.set_defaults(fn=cmd_presets)

    p = sub.add_parser("algos", help="list the algorithms (pbomac train --algo ID)")
    p.add_argument("-v", "--verbose", action="store_true", help="also say what each comparison isolates")
    p.set_defaults(fn=cmd_algos)


def _add_collect(sub) -> None:
    p = sub.add_parser("collect", help="train per-task SAC experts and record offline data")
    p.add_argument("--env", required=True)
    p.add_argument("--out", required=True, help="output folder (dataset.npz, collect.json)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--budget", type=int, default=None, help="SAC environment steps per task (default: per env)")
    p.add_argument("--trajectories", type=int, default=50, help="trajectories recorded per task")
    p.add_argument(
        "--hidden",
        default=None,
        help="hidden-layer widths of the SAC actor and critics, e.g. 64,64 (default: per env)",
    )
    p.add_argument(
        "--envs-per-task",
        type=int,
        default=1,
        help="env copies per task in the vector env (the budget is split over them)",
    )
    p.add_argument(
        "--async-envs", action="store_true", help="step the envs in worker processes (gymnasium AsyncVectorEnv)"
    )
    p.add_argument(
        "--expert",
        choices=("sac", "scripted"),
        default=None,
        help="per-task SAC (default) or MetaWorld's scripted policies (default for metaworld-*)",
    )
    p.add_argument(
        "--action-noise", type=float, default=0.1, help="std of the Gaussian noise on the scripted expert's actions"
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="collect again and overwrite a finished dataset in --out (by default a finished "
        "collection with the same arguments is kept, one with other arguments refused)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars; still a line per phase")
    p.set_defaults(fn=cmd_collect)


def _add_train(sub) -> None:
    from pbomac.running.config import add_config_flags

    p = sub.add_parser("train", help="meta-train an algorithm (default PBOMAC), meta-test it, write a run directory")
    p.add_argument("--out", required=True, help="run directory (resumed if it holds a checkpoint)")
    p.add_argument(
        "--config", help="a packaged preset's name (pbomac presets lists them) or a JSON config file; flags override it"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar; still a line per phase")
    p.add_argument(
        "--log",
        choices=("csv", "tensorboard"),
        default="csv",
        help="tensorboard: also every metrics.csv value and the final numbers as TensorBoard scalars in "
        "RUN/tensorboard/ (tensorboard --logdir RUN; needs the tensorboard extra)",
    )
    add_config_flags(p)
    p.set_defaults(fn=cmd_train)


_CHANGES = (
    "A setting changed from the run's (meta_test, certificate, --latent, certify's --window) that can change a "
    "certificate costs ln 2 in every bound (running.reload.POST_HOC_SETTINGS); bad values are refused as "
    "pbomac train refuses them."
)


def _add_evaluate(sub) -> None:
    p = sub.add_parser(
        "evaluate",
        help="reload a run's checkpoint and meta-test it again",
        description=f"{_CHANGES} Each changed setting writes RUN/<field>-<value>/ (RUN/adapt-<objective>/, "
        "RUN/eps<epsilon>/, RUN/test-<tasks>/) instead of RUN/summary.json, except --adapt, --adapt-steps, "
        "--num-evals, --final-episodes, --cert-samples, --certify-on and --choice.",
    )
    p.add_argument("run")
    p.add_argument(
        "--data",
        default=None,
        help="dataset path, if it moved since training; with --test-tasks the data holding those tasks "
        "(our format or the authors' layout)",
    )
    p.add_argument(
        "--test-tasks",
        default=None,
        help="meta-test (and certify) on these tasks instead, e.g. 80-99; writes RUN/test-<tasks>/",
    )
    _add_override_flags(p)
    p.set_defaults(fn=cmd_evaluate)


def _add_override_flags(p) -> None:
    """Every ``meta_test`` and ``certificate`` field as a flag (``running.overrides``), ``--choice``, ``--latent``."""
    from pbomac.running.config import add_section_flags
    from pbomac.running.overrides import FLAG_ALIASES, FLAG_HELPS, LATENT_ADAPTATION, OVERRIDE_SECTIONS

    add_section_flags(p, OVERRIDE_SECTIONS, aliases=FLAG_ALIASES, helps=FLAG_HELPS, default_note="(default: the run's)")
    p.add_argument(
        "--choice",
        action="append",
        metavar="NAME=K[:WHY]",
        help="a setting chosen among K candidates after seeing these tasks (e.g. this --cert-epsilon): "
        "costs ln K in every bound; repeatable",
    )
    p.add_argument(
        "--latent",
        action="append",
        metavar="FIELD=VALUE",
        help=f"a pbomac-latent adaptation field instead of the run's ({', '.join(LATENT_ADAPTATION)}; "
        "repeatable; charged ln 2 each); evaluate writes RUN/<field>-<value>/",
    )


def _add_window_flag(p) -> None:
    """certify's dependency window: train's ``dataset.dgod_window`` flag, generated from the section
    as train's (``--dgod-window``, the same checks and errors), ``--window`` kept as its alias."""
    from pbomac.running.config import SECTIONS, add_section_flags
    from pbomac.running.overrides import WINDOW_ALIASES, WINDOW_FIELD, WINDOW_HELPS

    section, name = WINDOW_FIELD
    others = {f.name for f in dataclasses.fields(SECTIONS[section])} - {name}
    add_section_flags(p, (section,), skip=others, aliases=WINDOW_ALIASES, helps=WINDOW_HELPS)


def _add_certify(sub) -> None:
    p = sub.add_parser(
        "certify",
        help="the certificates of a trained run (per-task, transfer, Theorem 1 for comparison) into certificate.json",
        description=_CHANGES,
    )
    p.add_argument("run")
    _add_window_flag(p)
    p.add_argument("--grid-size", type=int, default=32, help="lambda grid of the tightened bound")
    p.add_argument("--data", default=None, help="dataset path, if it moved since training")
    _add_override_flags(p)
    p.set_defaults(fn=cmd_certify)


def _add_check_data(sub) -> None:
    p = sub.add_parser(
        "check-data", help="re-simulate a dataset's transitions in our envs and check rewards and task parameters"
    )
    p.add_argument("--env", required=True, help="point-robot-wind, cheetah-vel, cheetah-dir or ant-dir")
    p.add_argument("--data", required=True, help="dataset: the authors' folder, a dataset.npz or its folder")
    p.add_argument("--n-tasks", type=int, default=None, help="the family's task count (e.g. 100 for cheetah-vel)")
    p.add_argument(
        "--transitions",
        type=int,
        default=2000,
        help="transitions checked per task, whole trajectories from the start (-1: all)",
    )
    p.add_argument(
        "--reward-tol",
        "--tolerance",
        type=float,
        default=None,
        help="median |reward residual| allowed (default: 2e-2; point-robot-wind 1e-5)",
    )
    p.add_argument(
        "--reward-p90-tol",
        type=float,
        default=None,
        help="90th-percentile |reward residual| allowed (default: 0.1; point-robot-wind 1e-5)",
    )
    p.add_argument(
        "--param-tol",
        type=float,
        default=None,
        help="task-parameter error allowed (default: velocity 0.02, direction 0.05, heading 0.05 rad, wind 1e-6)",
    )
    p.add_argument("--out", default=None, help="folder to write check.json into")
    p.set_defaults(fn=cmd_check_data)


def _add_data(sub) -> None:
    p = sub.add_parser("data", help="convert datasets: 'data export DIR --minari NAME'")
    data_sub = p.add_subparsers(dest="data_command", required=True)
    q = data_sub.add_parser(
        "export",
        help="write a dataset as local Minari datasets NAME/task-<k>-v0 "
        "(MINARI_DATASETS_PATH; needs pbomac[minari]); read back with --data minari:NAME",
    )
    q.add_argument("dir", help="dataset: a dataset.npz or its folder, the authors' folder, or minari:NAME")
    q.add_argument("--minari", required=True, metavar="NAME", help="Minari namespace to create, e.g. pbomac/prw-expert")
    q.add_argument("--env", default=None, help="benchmark of the authors' layout (our format names its own)")
    q.add_argument("--n-tasks", type=int, default=None, help="the family's task count for the authors' layout")
    q.set_defaults(fn=cmd_data_export)


def _add_experiment(sub) -> None:
    p = sub.add_parser(
        "experiment", help="run a grid of algorithms x benchmarks x seeds on Ray, then aggregate curves and tables"
    )
    p.add_argument(
        "name", help="a packaged experiment (pbomac presets lists them, e.g. figure3-point-robot-wind) or a spec file"
    )
    p.add_argument("--out", default="runs/experiments", help="root folder; the experiment writes OUT/NAME/")
    p.add_argument("--address", default=None, help="address of an existing Ray cluster (default: local Ray)")
    p.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray instance (default: all)")
    p.add_argument("--cpus-per-trial", type=float, default=1, help="CPUs Ray reserves per trial")
    p.add_argument(
        "--trial-retries",
        type=int,
        default=2,
        help="times a trial whose Ray worker or node died runs again, from its checkpoint (default 2)",
    )
    p.add_argument("--local", action="store_true", help="run trials one by one in this process, without Ray")
    p.add_argument("--aggregate-only", action="store_true", help="only aggregate the finished trials")
    p.add_argument(
        "--benchmarks",
        default="",
        metavar="ID,...",
        help="run only these benchmarks of the spec (a later full run skips what they finished)",
    )
    p.add_argument(
        "--no-progress",
        action="store_true",
        help="no per-trial lines; still a line per phase (validation, selection, trials, aggregation)",
    )
    p.set_defaults(fn=cmd_experiment)


def _add_demo(sub) -> None:
    p = sub.add_parser(
        "demo", help="collect expert data (cached), meta-train the point-robot-wind preset, meta-test, print a table"
    )
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--steps", type=int, default=DEMO_STEPS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data-cache", default=None, help="where the expert data is cached")
    p.add_argument("--no-progress", action="store_true", help="no progress bars; still a line per phase")
    p.set_defaults(fn=cmd_demo)


def _enable_compile_cache() -> None:
    """Keep compiled XLA programs on disk so that later runs of the same config start at once."""
    import jax

    if os.environ.get("PBOMAC_NO_COMPILE_CACHE"):
        return
    from pbomac.data.cache import cache_dir

    jax.config.update("jax_compilation_cache_dir", str(cache_dir() / "jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from pbomac.sharding import configure_cpu_devices

    try:
        configure_cpu_devices()  # one CPU device per core, the tasks split between them (pbomac.sharding)
        _enable_compile_cache()
        return args.fn(args)
    except (PbomacError, OSError) as exc:  # OSError: a file system refusal no check caught, still one line
        from pbomac.io import remove_empty_output_dirs

        remove_empty_output_dirs()  # a refused command leaves no empty --out behind
        print(f"pbomac: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("pbomac: interrupted (a run resumes from its last checkpoint)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
