"""The ``pbomac`` command line: ``envs``, ``presets``, ``algos``, ``collect``, ``train``, ``evaluate``, ``certify``,
``check-data``, ``data export``, ``experiment``, ``demo``."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from pbomac.errors import PbomacError

DEMO_STEPS = 4000


def format_summary(summary: dict) -> str:
    """The short results table printed after training or evaluation."""
    from pbomac.running.setup import task_span as _span

    rows = [("meta-test return (tasks " + _span(summary["meta_test"]["tasks"]) + ")", _pm(summary["meta_test"]))]
    if "gibbs" in summary["meta_test"]:
        rows.append(("meta-test return, Gibbs policy", _pm(summary["meta_test"]["gibbs"])))
    if "meta_train" in summary:
        rows.append(
            ("meta-train return (tasks " + _span(summary["meta_train"]["tasks"]) + ")", _pm(summary["meta_train"]))
        )
    rows += [
        ("behaviour data return (test tasks)", _pm(summary["behaviour"])),
        ("random policy return (test tasks)", _pm(summary["random"])),
    ]
    for key, name in (("meta_test", "meta-test"), ("behaviour", "behaviour data"), ("random", "random policy")):
        if "success_rate" in summary.get(key, {}):
            rows.append((f"{name} success rate", f"{summary[key]['success_rate']:8.3f}"))
    bound = summary.get("bound")
    if bound:
        per_task = bound["per_task"]
        rows.append(("per-task certificates (max, test tasks)", f"{max(r['value'] for r in per_task):.4f}"))
        if all("heldout" in r for r in per_task):
            rows.append(("held-out certified loss (max)", f"{max(r['heldout'] for r in per_task):.4f}"))
        t = bound["transfer"]
        rows.append(("transfer certificate", f"{t['value']:.4f}" + _not_valid(t)))
        if "heldout_bound" in t:
            rows.append(
                (
                    "transfer certificate from held-out losses",
                    f"{t['heldout_bound']['value']:.4f}" + _not_valid(t["heldout_bound"]),
                )
            )
        if "paper" in bound:
            rows.append(("paper's Theorem 1 (comparison)", f"{bound['paper']['value']:.4g}"))
    returns = (bound or {}).get("return") or summary.get("return_certificate")
    for name in (returns or {}).get("policies", ()):
        assert returns is not None  # the loop only runs over a returns section's policies
        r = returns[name]
        lowest = min(row["lower"] for row in r["per_task"])
        rows.append(
            (
                f"normalised return, lower bound ({name.replace('_', ' ')})",
                f"transfer {r['transfer']['lower']:.3f}{_not_valid(r['transfer'], short=True)}, per task min "
                f"{lowest:.3f} ({r['per_task'][0]['episodes']} episodes; empirical {r['transfer']['mean']:.3f})",
            )
        )
    sps = summary.get("throughput", {}).get("steps_per_s")
    if sps:
        rows.append(("meta-steps / s", f"{sps:.1f}"))
    width = max(len(r[0]) for r in rows)
    lines = [
        f"{summary.get('algo', 'pbomac')} on {summary['env']}, seed {summary['seed']}, {summary['steps']} meta-steps"
    ]
    if summary.get("protocol", "").startswith("meta-test tasks = meta-train tasks"):
        lines.append(f"  note: {summary['protocol']}")
    lines += [f"  {name:<{width}}  {value}" for name, value in rows]
    if bound:
        lines.append(f"  certified loss: {bound['loss']}; {bound['meaning']} (delta = {bound['delta']['total']:g})")
    if returns:
        lines.append(f"  normalised return: {returns['meaning']}")
    return "\n".join(lines)


def _not_valid(section: dict, short: bool = False) -> str:
    """`` (not valid: WHY)`` for a section or row marked ``valid: false`` (``short``: no reason)."""
    if section.get("valid", True):
        return ""
    return " (not valid)" if short else f" (not valid: {section.get('why_not_valid', 'see certificate.json')})"


def _pm(block: dict) -> str:
    return f"{block['return_mean']:8.3f} ± {block['return_std']:.3f}"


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


def _collect(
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
):
    from pbomac.data.collect import collect, family_fields, finished_collection, record_arguments
    from pbomac.envs import get_family

    family = get_family(env, **(env_options or {}))
    if expert == "scripted":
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
            print(f"{out / 'dataset.npz'} is already collected with these arguments (pass --force to collect again)")
        else:
            print(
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
            log=print,
        )
        already = report.get("already_collected", False)
    assert dataset is not None  # found already collected, or just collected
    print(
        f"{'kept' if already else 'wrote'} {out / 'dataset.npz'}: {len(dataset.tasks)} tasks x "
        f"{n_trajectories} trajectories ({dataset.behaviour})"
    )
    rates = (report or {}).get("throughput") or {"env_steps_per_s": None}
    if rates["env_steps_per_s"]:
        assert report is not None  # the rates come from the report
        print(
            f"SAC: {report['env_steps_per_task']} env steps and {report['gradient_steps_per_task']} "
            f"gradient steps per task; {rates['env_steps_per_s']:.0f} env steps/s, "
            f"{rates['gradient_steps_per_s_per_task']:.1f} gradient steps/s per task "
            f"({len(dataset.tasks)} tasks in parallel), {report['train_time_s']:.0f} s training"
        )
    print("behaviour return per task (mean ± std over trajectories):")
    for k, t in dataset.tasks.items():
        r = t.trajectory_returns()
        print(f"  task {k:3d}: {r.mean():9.3f} ± {r.std():.3f}")
    print(f"  all tasks: {dataset.mean_return():9.3f}")
    if "mean_success_rate" in dataset.extra:
        print(f"  success rate (MetaWorld's flag, any step), all tasks: {dataset.extra['mean_success_rate']:.3f}")
    return dataset


def cmd_collect(args) -> int:
    from pbomac.io import output_dir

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
    from pbomac.io import collection_lock

    out = output_dir(args.out)
    with collection_lock(out):  # a concurrent collect into the same folder waits, then finds this one's data
        _collect(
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
        )
    return 0


def cmd_train(args) -> int:
    from pbomac.io import output_dir
    from pbomac.running.config import resolve
    from pbomac.running.train import train

    cfg = resolve(args)
    out = output_dir(args.out)
    if (out / "checkpoint.npz").exists():
        _check_run_files(out)
    summary = train(cfg, out, progress=not args.no_progress, tensorboard=args.log == "tensorboard")
    print(format_summary(summary))
    print(f"run directory: {args.out}")
    return 0


def _check_run_files(run: Path) -> None:
    """One-line errors for a run directory's ``config.json``, ``summary.json`` and ``metrics.csv``
    when present but unreadable (training reads them on resume, evaluation reads the last two)."""
    import csv

    from pbomac.errors import RunDirError
    from pbomac.io import read_json_object

    for name in ("config.json", "summary.json"):
        if (run / name).exists():
            read_json_object(run / name, "run file", RunDirError)
    metrics = run / "metrics.csv"
    if metrics.exists():
        try:
            with open(metrics, newline="") as fh:
                for row in csv.DictReader(fh):
                    for value in row.values():
                        if value not in ("", None):
                            float(value)
                    if row.get("step") not in ("", None):
                        int(float(row["step"]))
        except (ValueError, TypeError, OverflowError, csv.Error, UnicodeDecodeError) as exc:
            raise RunDirError(
                f"{metrics}: unreadable metrics ({type(exc).__name__}: {exc}); delete or "
                f"repair it (it only holds the training curve)"
            ) from None


def _check_numbers(args) -> None:
    """The numeric flags of ``evaluate`` and ``certify``, checked before the run is loaded."""
    checks = (
        ("delta", lambda v: 0 < v < 1, "in (0, 1)"),
        ("cert_epsilon", lambda v: 0 < v <= 2, "in (0, 2]"),
        ("cert_samples", lambda v: v >= 1, ">= 1"),
        ("grid_size", lambda v: v >= 1, ">= 1"),
        ("num_evals", lambda v: v >= 1, ">= 1"),
        ("adapt_steps", lambda v: v >= 0, ">= 0"),
        ("adapt_lambda_ratio", lambda v: v >= 0, ">= 0"),
        ("adapt_trajectories", lambda v: v >= 0, ">= 0 (0: the whole adaptation split)"),
        ("window", lambda v: v >= -1, ">= -1 (-1: whole trajectories), as train's --dgod-window"),
    )
    for name, ok, rule in checks:
        value = getattr(args, name, None)
        if value is not None and not ok(value):
            raise PbomacError(f"--{name.replace('_', '-')} must be {rule}, got {value}")


def cmd_evaluate(args) -> int:
    from pbomac.running.train import evaluate_run

    _check_numbers(args)
    _check_run_files(Path(args.run))
    summary = evaluate_run(
        args.run,
        adapt=args.adapt,
        num_evals=args.num_evals,
        data=args.data,
        adapt_steps=args.adapt_steps,
        test_tasks=args.test_tasks,
        adapt_objective=args.adapt_objective,
        certificate=_certificate_overrides(args),
        meta_test={
            k: v
            for k, v in (
                ("adapt_lambda_ratio", args.adapt_lambda_ratio),
                ("adapt_init", args.adapt_init),
                ("adapt_trajectories", args.adapt_trajectories),
            )
            if v is not None
        },
        latent=_latent_overrides(args.latent),
    )
    print(format_summary(summary))
    print(f"wrote {summary['out']}")
    return 0


def _latent_overrides(texts) -> dict:
    """``--latent FIELD=VALUE`` (repeatable): values typed as the field's default."""
    from dataclasses import fields

    from pbomac.algos.latent import LatentConfig
    from pbomac.running.train import LATENT_ADAPTATION

    types: dict[str, type] = {f.name: type(f.default) for f in fields(LatentConfig) if f.name in LATENT_ADAPTATION}
    out = {}
    for text in texts or ():
        name, _, value = text.partition("=")
        if name not in types or not value:
            raise PbomacError(f"--latent must look like FIELD=VALUE with FIELD one of {', '.join(types)}, got {text!r}")
        try:
            out[name] = types[name](value)
        except ValueError:
            raise PbomacError(f"--latent {name}: expected a {types[name].__name__}, got {value!r}") from None
    return out


def format_certificate(cert: dict) -> str:
    """The per-task and transfer certificates, the held-out loss beside each, and the paper's form."""
    d = cert["delta"]
    lines = [
        f"Certificates ({cert['loss']})",
        f"  {cert['meaning']}",
        f"  delta = {d['total']:g} in all: per task {d['per_task_sample_level']:.3g} (sample level) + "
        f"{d['per_task_monte_carlo']:.3g} (Monte Carlo), transfer {d['transfer_task_level']:.3g}, "
        f"transfer from held-out losses {d['transfer_heldout']:.3g}, returns {d['return_per_task']:.3g} per task "
        f"+ {d['return_transfer']:.3g} transfer, paper {d['paper']:.3g}; adaptation objective: "
        f"{cert['adapt_objective']}",
        f"  {'task':>6} {'bound':>8} {'heldout':>8} {'empirical':>10} {'KL(Q||P)':>10} {'m_eff':>8}",
    ]
    for r in cert["per_task"]:
        held = f"{r['heldout']:.4f}" if "heldout" in r else "-"
        flag = "" if r["valid"] else "  (not valid: " + r["why_not_valid"] + ")"
        lines.append(
            f"  {r['task']:>6} {r['value']:>8.4f} {held:>8} {r['empirical']:>10.4f} {r['kl']:>10.4g} "
            f"{r['m_eff']:>8.4g}{flag}"
        )
    t = cert["transfer"]
    held = f", held-out {t['heldout']:.4f}" if "heldout" in t else ""
    lines.append(
        f"  transfer (new task from the task distribution, n = {t['n_tasks']}): {t['value']:.4f} "
        f"(floor {t['floor']:.4f}, mean per-task bound {t['per_task_mean']:.4f}{held})" + _not_valid(t)
    )
    if "heldout_bound" in t:
        h = t["heldout_bound"]
        lines.append(
            f"  transfer from the held-out losses: {h['value']:.4f} (floor {h['floor']:.4f}, delta "
            f"{h['delta']:.3g})" + _not_valid(h)
        )
    covers = cert.get("covers", {})
    if covers:
        lines.append(f"  per-task and transfer bounds cover {covers['per_task']}")
    returns = cert.get("return")
    if returns:
        d = returns["delta"]
        lines.append(
            f"  return certificates (delta {d['per_task']:.3g} per task, {d['transfer']:.3g} transfer, per policy): "
            + returns["meaning"]
        )
        for name in returns["policies"]:
            r = returns[name]
            tr = r["transfer"]
            per_task = ", ".join(f"{row['task']}: {row['lower']:.3f} ({row['mean']:.3f})" for row in r["per_task"])
            lines.append(
                f"    {name.replace('_', ' ')} ({r['covers']}): transfer {tr['lower']:.3f} (empirical "
                f"{tr['mean']:.3f}, at most {tr['ceiling']:.3f} with n = {tr['n_tasks']}){_not_valid(tr)}; "
                f"per task lower (empirical), {r['per_task'][0]['episodes']} episodes: {per_task}"
            )
    for c in cert["choices"]:
        lines.append(
            f"  choice {c['name']}: {c['candidates']} candidates ({c.get('chosen_on', '')}), "
            f"{c['cost_nats']:.3g} nats in every bound"
        )
    p = cert.get("paper")
    if p:
        lines.append(
            f"  paper's Theorem 1 (not valid as stated; comparison): {p['value']:.6g}, tightened "
            f"{p['tightened']['value']:.6g}, for {p['loss']}"
        )
    return "\n".join(lines)


def _certificate_overrides(args) -> dict:
    """``--cert-epsilon``, ``--cert-samples`` and ``--choice NAME=K[:WHY]`` (repeatable) of certify / evaluate."""
    choices = []
    for text in args.choice or ():
        name, _, rest = text.partition("=")
        count, _, why = rest.partition(":")
        try:
            k = int(count)
        except ValueError:
            k = 0
        if not name or k < 1:
            raise PbomacError(f"--choice must look like NAME=K or NAME=K:WHY with K >= 1, got {text!r}")
        choices.append({"name": name, "candidates": k, "chosen_on": why or "after training"})
    return {
        "cert_epsilon": args.cert_epsilon,
        "cert_samples": args.cert_samples,
        "certify_on": args.certify_on,
        "choices": choices,
    }


def _add_certificate_flags(p) -> None:
    from pbomac.running.config import CERTIFY_ON

    p.add_argument(
        "--cert-epsilon",
        type=float,
        default=None,
        help="certified deviation, a share of max_action (default: the run's)",
    )
    p.add_argument("--cert-samples", type=int, default=None, help="posterior draws per row of the Gibbs estimate")
    p.add_argument(
        "--certify-on",
        choices=CERTIFY_ON,
        default=None,
        help="the trajectories each per-task certificate counts (default: the run's certificate.certify_on)",
    )
    p.add_argument(
        "--choice",
        action="append",
        metavar="NAME=K[:WHY]",
        help="a setting chosen among K candidates after seeing these tasks (e.g. this --cert-epsilon): "
        "costs ln K in every bound; repeatable",
    )


def cmd_certify(args) -> int:
    import jax

    from pbomac.io import write_json
    from pbomac.running.learners import is_certified
    from pbomac.running.streams import stream_key
    from pbomac.running.train import certify_returns, load_run

    _check_numbers(args)
    # --window absent: the run's dgod_window; negative: whole trajectories (None); else k
    window = False if args.window is None else (None if args.window < 0 else args.window)
    learner, state, _ = load_run(
        args.run,
        args.data,
        adapt_objective=args.adapt_objective,
        certificate={**_certificate_overrides(args), "cert_delta": args.delta},
        window=window,
        how="after training (pbomac certify)",
    )
    setup = learner.setup
    if not is_certified(learner):
        raise PbomacError(f"{args.run}: a {setup.cfg.algo} run has no PAC-Bayes posterior to certify")
    key = stream_key(setup.cfg.seed, "certify", int(state.step))
    k_adapt, k_cert = jax.random.split(key)
    adaptation = learner.adapt(state, setup.test_tasks, k_adapt)  # the adaptation only: no rollouts
    cert = learner.certificate(state, adaptation, k_cert, window=window, grid_size=args.grid_size)
    # the return certificates roll the adapted policies out, from the certify key folded with their constants
    cert["return"] = certify_returns(learner, state, adaptation, key, log=print)
    cert["run"] = str(args.run)
    cert["steps"] = int(state.step)
    write_json(Path(args.run) / "certificate.json", cert)
    print(format_certificate(cert))
    print(f"wrote {Path(args.run) / 'certificate.json'}")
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
    from pbomac.running.config import TrainConfig
    from pbomac.running.train import train

    output_dir(args.out)
    data_dir = output_dir(args.data_cache, "--data-cache") if args.data_cache else cached_data_dir("point-robot-wind")
    if (data_dir / "dataset.npz").exists():
        print(f"using cached expert data {data_dir / 'dataset.npz'}")
    else:
        print(f"step 1/2: collecting expert data with per-task SAC into {data_dir}")
        _collect("point-robot-wind", data_dir, seed=0, env_steps=None, n_trajectories=50, progress=not args.no_progress)
    print(f"step 2/2: meta-training PBOMAC for {args.steps} meta-steps into {args.out}")
    cfg = TrainConfig(env="point-robot-wind", data=str(data_dir), steps=args.steps, seed=args.seed)
    summary = train(cfg, args.out, progress=not args.no_progress)
    print(format_summary(summary))
    print(f"run directory: {args.out} (summary.json, metrics.csv, curve.png, checkpoint.npz)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from pbomac.algos.pbomac import ADAPT_INITS
    from pbomac.running.config import ADAPT_DATA, add_config_flags

    parser = argparse.ArgumentParser(prog="pbomac", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("envs", help="list the registered benchmarks")
    p.set_defaults(fn=cmd_envs)

    p = sub.add_parser("presets", help="list the packaged train presets and experiment specs")
    p.set_defaults(fn=cmd_presets)

    p = sub.add_parser("algos", help="list the algorithms (pbomac train --algo ID)")
    p.add_argument("-v", "--verbose", action="store_true", help="also say what each comparison isolates")
    p.set_defaults(fn=cmd_algos)

    p = sub.add_parser("collect", help="train per-task SAC experts and record offline data")
    p.add_argument("--env", required=True)
    p.add_argument("--out", required=True, help="output folder (dataset.npz, collect.json)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--budget", type=int, default=None, help="SAC environment steps per task (default: per env)")
    p.add_argument("--trajectories", type=int, default=50, help="trajectories recorded per task")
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

    p = sub.add_parser("evaluate", help="reload a run's checkpoint and meta-test it again")
    p.add_argument("run")
    p.add_argument(
        "--adapt",
        choices=ADAPT_DATA,
        default=None,
        help="the test tasks' context: their offline data, or episodes of the prior's policy or of uniform "
        "random actions",
    )
    p.add_argument("--num-evals", type=int, default=None)
    p.add_argument(
        "--adapt-steps",
        type=int,
        default=None,
        help="meta-test adaptation steps (default: the run's meta_test.adapt_steps)",
    )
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
    p.add_argument(
        "--adapt-objective",
        choices=("td3bc", "bound"),
        default=None,
        help="adapt this way instead of the run's; writes RUN/adapt-<objective>/",
    )
    p.add_argument(
        "--adapt-lambda-ratio",
        type=float,
        default=None,
        help="PBOMAC's adaptation c instead of the run's (0: its lambda_ratio); writes RUN/adapt_lambda_ratio-<c>/",
    )
    p.add_argument(
        "--adapt-init",
        choices=ADAPT_INITS,
        default=None,
        help="where PBOMAC's new posteriors start instead of the run's; writes RUN/adapt_init-<init>/",
    )
    p.add_argument(
        "--adapt-trajectories",
        type=int,
        default=None,
        help="adapt (and certify) on the first K trajectories of each test task's adaptation split, or "
        "K online episodes, instead of the run's (0: the whole split); writes RUN/adapt_trajectories-<K>/",
    )
    p.add_argument(
        "--latent",
        action="append",
        metavar="FIELD=VALUE",
        help="a pbomac-latent adaptation field instead of the run's (z_adapt_lr, z_adapt_init, z_fit_steps, "
        "z_adapt_bc; repeatable; charged ln 2 each); writes RUN/<field>-<value>/",
    )
    _add_certificate_flags(p)
    p.set_defaults(fn=cmd_evaluate)

    p = sub.add_parser(
        "certify",
        help="the certificates of a trained run (per-task, transfer, Theorem 1 for comparison) into certificate.json",
    )
    p.add_argument("run")
    p.add_argument(
        "--window",
        type=int,
        default=None,
        help="k of the dependency window (-1: whole trajectories; default: the run's dgod_window)",
    )
    p.add_argument(
        "--delta",
        type=float,
        default=None,
        help="total confidence of the certificate, split over its statements (default: the run's cert_delta)",
    )
    p.add_argument(
        "--adapt-objective",
        choices=("td3bc", "bound"),
        default=None,
        help="adaptation certified (default: the run's; choosing after seeing both costs ln 2)",
    )
    p.add_argument("--grid-size", type=int, default=32, help="lambda grid of the tightened bound")
    _add_certificate_flags(p)
    p.add_argument("--data", default=None, help="dataset path, if it moved since training")
    p.set_defaults(fn=cmd_certify)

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

    p = sub.add_parser("demo", help="collect expert data (cached), meta-train, meta-test, print a table")
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--steps", type=int, default=DEMO_STEPS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data-cache", default=None, help="where the expert data is cached")
    p.add_argument("--no-progress", action="store_true", help="no progress bars; still a line per phase")
    p.set_defaults(fn=cmd_demo)
    return parser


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
