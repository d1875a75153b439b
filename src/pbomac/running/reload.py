"""A trained run reloaded from its directory: ``load_run`` (the learner, the checkpointed state and
every setting changed after training charged as a choice, :data:`POST_HOC_SETTINGS`), ``evaluate_run``
(``pbomac evaluate``) and ``retest`` (a run's final state meta-tested under another ``meta_test``)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

from pbomac.checkpoint import load_checkpoint, read_checkpoint_metadata, save_checkpoint
from pbomac.errors import ConfigError, RunDirError
from pbomac.io import read_json_object, write_json
from pbomac.running.config import TrainConfig, config_from_json, flat_fields, to_dict
from pbomac.running.evaluation import EVAL_COLUMNS, _eval_key, _eval_values, evaluate_state, say, summarize
from pbomac.running.learners import Learner, make_learner
from pbomac.running.memory import trim_after_compiles
from pbomac.running.rundir import (
    CHECKPOINT_FILE,
    CONFIG_FILE,
    METRICS_FILE,
    SUMMARY_FILE,
    MetricsLog,
    _resolved,
    config_differences,
    finish_run,
    run_lock,
)
from pbomac.running.setup import Setup
from pbomac.running.streams import stream_key

# settings that change a certificate when changed after training (pbomac certify / evaluate), each
# charged as a choice among 2 (the run's value and the new one): (section, field, other names a
# --choice may give it)
POST_HOC_SETTINGS = (
    ("meta_test", "adapt_objective", ()),
    ("meta_test", "adapt_steps", ()),
    ("meta_test", "adapt_lambda_ratio", ()),
    ("meta_test", "adapt_init", ()),
    ("meta_test", "adapt_data", ("adapt",)),
    ("meta_test", "adapt_trajectories", ()),
    ("meta_test", "task_prior", ()),
    ("meta_test", "final_episodes", ("num_evals", "episodes")),
    ("certificate", "cert_delta", ("delta",)),
    ("certificate", "cert_epsilon", ("epsilon", "eps")),
    ("certificate", "cert_samples", ()),
    ("certificate", "certify_on", ()),
    ("dataset", "dgod_window", ("window",)),
    ("latent", "z_adapt_lr", ()),
    ("latent", "z_adapt_init", ()),
    ("latent", "z_fit_steps", ()),
    ("latent", "z_adapt_bc", ()),
    ("latent", "prior_fit_steps", ()),
    ("latent", "prior_fit_lr", ()),
)
# what meta-training never reads
LATENT_ADAPTATION = ("z_adapt_lr", "z_adapt_init", "z_fit_steps", "z_adapt_bc", "prior_fit_steps", "prior_fit_lr")


def post_hoc_choices(trained: TrainConfig, cfg: TrainConfig, given=(), how: str = "after training") -> tuple[dict, ...]:
    """A choice among 2 candidates (``ln 2`` in every bound) for each of :data:`POST_HOC_SETTINGS`
    whose value in ``cfg`` differs from the run's config ``trained``, unless a choice of ``given``
    (names) already names it: a setting changed after the certified data were seen could be the
    better of the two, so both are paid for (a union bound)."""
    given = set(given)
    out = []
    for section, name, aliases in POST_HOC_SETTINGS:
        old, new = getattr(getattr(trained, section), name), getattr(getattr(cfg, section), name)
        if old == new or given & {name, *aliases}:
            continue
        out.append(
            {
                "name": name,
                "candidates": 2,
                "chosen_on": f"changed {how}: {json.dumps(old)} in the run's config.json, {json.dumps(new)} "
                f"here; charged automatically (the better of the two could be the one reported)",
            }
        )
    return tuple(out)


def renewed_choices(choices: tuple[dict, ...], extra: tuple[dict, ...]) -> tuple[dict, ...]:
    """``choices`` less those that a choice of ``extra`` names again: a new account of the same choice
    (e.g. ``looks``, 3 statements on these tasks before, 4 now) replaces the run's, if it pays no less:
    at least as many candidates, and paid wherever the run's was (no ``tasks`` where it had none)."""
    renewed = {c["name"]: c for c in extra}
    for old in choices:
        new = renewed.get(old["name"])
        if new is None:
            continue
        if int(new["candidates"]) < int(old["candidates"]) or (not old.get("tasks") and new.get("tasks")):
            raise ConfigError(
                f"choice {old['name']!r} is in the run's config with {old['candidates']} candidates"
                f"{'' if old.get('tasks') else ', paid'}: a new account of it must pay no less"
            )
    return tuple(c for c in choices if c["name"] not in renewed)


def _check_config_file(run: Path, trained: TrainConfig) -> None:
    """Refuse a run whose ``config.json`` no longer says what its checkpoint was trained with (a
    hand edit would otherwise be ignored silently: evaluate and certify read the checkpoint's)."""
    path = run / CONFIG_FILE
    if not path.exists():
        return
    try:
        edited = config_from_json(read_json_object(path, "run file", RunDirError))
    except ConfigError as exc:
        raise RunDirError(f"{path}: {exc} (the checkpoint holds the run's config; restore the file)") from None
    a, b = flat_fields(to_dict(trained)), flat_fields(to_dict(edited))
    differ = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    if differ:
        raise RunDirError(
            f"{path} differs from the config the checkpoint was trained with in {', '.join(differ)}; "
            f"evaluate and certify use the checkpoint's: restore the file, or pass the change as a flag "
            f"(e.g. --test-tasks, --adapt-steps, --cert-epsilon) where there is one"
        )


def load_run(
    run: str | Path,
    data: str | None = None,
    adapt_steps: int | None = None,
    test_tasks: str | None = None,
    adapt_objective: str | None = None,
    certificate: dict | None = None,
    meta_test: dict | None = None,
    window: int | None | bool = False,
    adapt: str | None = None,
    episodes: int | None = None,
    how: str = "after training",
    latent: dict | None = None,
) -> tuple[Learner, Any, dict]:
    """Rebuild a run's learner (``learner.setup``: its setup), its checkpointed state and the
    checkpoint's metadata from the run directory alone (``data``: the dataset's new path, or with
    ``test_tasks`` the data holding those meta-test tasks; ``adapt_steps``: another meta-test
    adaptation budget; ``meta_test``: other ``meta_test`` fields; ``latent``: other fields of the
    latent's adaptation, :data:`LATENT_ADAPTATION`). Every setting of
    :data:`POST_HOC_SETTINGS` that differs from the run's is charged as a choice among 2
    (:func:`post_hoc_choices`; ``how`` says where it changed), with those the caller passes on
    itself: the certificate's dependency ``window`` (``False``: the run's), the adaptation data
    ``adapt`` and the final ``episodes`` per task (``None``: the run's)."""
    run = Path(run)
    if not (run / CHECKPOINT_FILE).exists():
        raise RunDirError(f"{run}: not a run directory (no {CHECKPOINT_FILE})")
    meta = read_checkpoint_metadata(run / CHECKPOINT_FILE)
    trained = cfg = config_from_json(meta["config"])
    _check_config_file(run, trained)
    if test_tasks:
        cfg = replace(cfg, test_tasks=test_tasks, test_data=data or "")
    elif data:
        cfg = replace(cfg, data=data)
    if adapt_steps is not None:
        cfg = replace(cfg, meta_test=replace(cfg.meta_test, adapt_steps=adapt_steps))
    if adapt_objective is not None:
        cfg = replace(cfg, meta_test=replace(cfg.meta_test, adapt_objective=adapt_objective))
    if meta_test:
        cfg = replace(cfg, meta_test=replace(cfg.meta_test, **meta_test))
    if latent:
        if set(latent) - set(LATENT_ADAPTATION):
            raise ConfigError(
                f"latent fields {sorted(set(latent) - set(LATENT_ADAPTATION))} are read by meta-training; "
                f"after training only {', '.join(LATENT_ADAPTATION)} can change"
            )
        cfg = replace(cfg, latent=replace(cfg.latent, **latent))
    if certificate:  # post-hoc certificate settings: epsilon, posterior draws, choices added after training
        extra = tuple(certificate.get("choices", ()))
        rest = {k: v for k, v in certificate.items() if k != "choices" and v is not None}
        kept = renewed_choices(cfg.certificate.choices, extra)
        cfg = replace(cfg, certificate=replace(cfg.certificate, **rest, choices=kept + extra))
    given = [c["name"] for c in (certificate or {}).get("choices", ())]
    compared = cfg
    if window is not False:
        compared = replace(compared, dataset=replace(cfg.dataset, dgod_window=-1 if window is None else window))
    if adapt or episodes:
        compared = replace(
            compared,
            meta_test=replace(
                cfg.meta_test,
                adapt_data=adapt or cfg.meta_test.adapt_data,
                final_episodes=episodes or cfg.meta_test.final_episodes,
            ),
        )
    auto = post_hoc_choices(trained, compared, given, how)
    if auto:
        cfg = replace(cfg, certificate=replace(cfg.certificate, choices=cfg.certificate.choices + auto))
    learner = make_learner(Setup.build(cfg))
    state, meta = load_checkpoint(run / CHECKPOINT_FILE, learner.init_state(stream_key(cfg.seed, "init")))
    return learner, state, meta


def evaluate_run(
    run: str | Path,
    adapt: str | None = None,
    num_evals: int | None = None,
    data: str | None = None,
    adapt_steps: int | None = None,
    test_tasks: str | None = None,
    adapt_objective: str | None = None,
    certificate: dict | None = None,
    log=print,
    meta_test: dict | None = None,
    latent: dict | None = None,
) -> dict:
    """Reload a run's checkpoint, meta-test (and certify) it again and rewrite ``summary.json``;
    with ``test_tasks`` (held in ``data``, or in the run's own data) the meta-test runs on those
    tasks instead, and with an ``adapt_objective`` other than the run's it adapts that way: both
    write ``RUN/<test-TASKS>[-]<adapt-OBJECTIVE>/summary.json`` and ``certificate.json`` instead, as
    do other ``meta_test`` fields (``{"adapt_lambda_ratio": 2048}``: ``RUN/adapt_lambda_ratio-2048/``).
    ``log`` gets a line per phase."""
    run = Path(run)
    learner, state, _ = load_run(
        run,
        data,
        adapt_steps,
        test_tasks,
        adapt_objective,
        certificate,
        meta_test,
        adapt=adapt,
        episodes=num_evals,
        how="after training (pbomac evaluate)",
        latent=latent,
    )
    setup = learner.setup
    trained = config_from_json(read_checkpoint_metadata(run / CHECKPOINT_FILE)["config"])
    other = [f"test-{test_tasks.replace(',', '_')}"] if test_tasks else []
    if adapt_objective and adapt_objective != trained.meta_test.adapt_objective:
        other.append(f"adapt-{adapt_objective}")
    for section, changed in (("meta_test", meta_test), ("latent", latent)):
        for key, value in (changed or {}).items():
            if value != getattr(getattr(trained, section), key):
                other.append(f"{key}-{value:g}" if isinstance(value, float) else f"{key}-{value}")
    epsilon = (certificate or {}).get("cert_epsilon")
    if epsilon is not None and epsilon != trained.certificate.cert_epsilon:
        other.append(f"eps{epsilon:g}")
    previous = {}
    if (run / SUMMARY_FILE).exists():
        previous = json.loads((run / SUMMARY_FILE).read_text())
    summary = summarize(learner, state, previous.get("throughput", {}), adapt, num_evals, log=log)
    metrics = MetricsLog.load(run / METRICS_FILE, int(state.step))
    out = run
    if other:
        out = run / "-".join(other)
        out.mkdir(exist_ok=True)
        summary["test_data"] = setup.cfg.test_data or setup.cfg.data
        if "bound" in summary:
            write_json(out / "certificate.json", summary["bound"])
    finish_run(out, summary, metrics)
    summary["out"] = str(out)
    return summary


def retest(cfg: TrainConfig, trained: str | Path, out: str | Path, log=print) -> dict:
    """Meta-test run ``trained``'s final state under ``cfg`` into run directory ``out``, without
    meta-training again: ``cfg`` may differ from ``trained``'s config in its ``meta_test`` section
    only (nothing in meta-training reads it, and evaluations draw their own streams), so ``out``
    ends as a run of ``cfg`` trained from scratch would (same checkpoint, same final evaluation and
    summary), except that its curve keeps training's columns and only the final evaluation.
    ``summary.json``'s ``meta_trained_by`` names ``trained``."""
    trim_after_compiles()
    trained, out = Path(trained), Path(out)
    if not (trained / SUMMARY_FILE).is_file():
        raise RunDirError(f"{trained}: not a finished run (no {SUMMARY_FILE}); it cannot be retested")
    meta = read_checkpoint_metadata(trained / CHECKPOINT_FILE)
    resolved = _resolved(cfg)
    other = {k: v for k, v in resolved.items() if k != "meta_test"}
    diffs = config_differences(
        {k: v for k, v in to_dict(config_from_json(meta["config"])).items() if k != "meta_test"}, other
    )
    if diffs or int(meta["step"]) != cfg.steps:
        why = "; ".join(diffs[:6]) or f"its checkpoint is at step {meta['step']}, not {cfg.steps}"
        raise RunDirError(f"{trained}: meta-trained with another config than {out}'s beyond meta_test ({why})")
    out.mkdir(parents=True, exist_ok=True)
    with run_lock(out):
        log(f"loading {cfg.env} data {cfg.data or '(default)'}")
        learner = make_learner(Setup.build(cfg))
        state, _ = load_checkpoint(trained / CHECKPOINT_FILE, learner.init_state(stream_key(cfg.seed, "init")))
        rows = MetricsLog.load(trained / METRICS_FILE, cfg.steps).rows
        metrics = MetricsLog(out / METRICS_FILE, [{k: v for k, v in r.items() if k not in EVAL_COLUMNS} for r in rows])
        write_json(out / CONFIG_FILE, resolved)
        save_checkpoint(out / CHECKPOINT_FILE, state, {"step": cfg.steps, "config": resolved})
        say(log, f"step {cfg.steps}: meta-testing the state meta-trained by {trained}")
        evaluation = evaluate_state(learner, state, _eval_key(cfg, cfg.steps), log=log)
        if not metrics.rows or metrics.rows[-1]["step"] != cfg.steps:
            metrics.append({"step": cfg.steps})
        metrics.update_last(_eval_values(evaluation))
        metrics.write()
        previous = json.loads((trained / SUMMARY_FILE).read_text())
        summary = summarize(learner, state, previous.get("throughput", {}), log=log, evaluation=evaluation)
        summary["meta_trained_by"] = str(trained)
        finish_run(out, summary, metrics)
    return summary
