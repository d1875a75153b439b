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
from pbomac.running.config import TrainConfig, config_from_json, flat_fields, to_dict, with_overrides
from pbomac.running.evaluation import EVAL_COLUMNS, _eval_key, _eval_values, evaluate_state, say, summarize
from pbomac.running.learners import Learner, make_learner
from pbomac.running.memory import trim_after_compiles
from pbomac.running.overrides import LATENT_ADAPTATION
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
    ("meta_test", "online_steps", ()),
    ("certificate", "cert_delta", ("delta",)),
    ("certificate", "cert_epsilon", ("epsilon", "eps")),
    ("certificate", "cert_samples", ()),
    ("certificate", "certify_on", ()),
    ("certificate", "norm_fraction", ()),
    ("certificate", "heldout_fraction", ()),
    ("certificate", "split_seed", ()),
    ("certificate", "loss_bound", ()),
    ("dataset", "dgod_window", ("window",)),
    *(("latent", name, ()) for name in LATENT_ADAPTATION),
)
SPLIT_FIELDS = ("norm_fraction", "heldout_fraction", "split_seed")  # with dataset.prior_fraction > 0, training's data
# overridden fields that keep evaluate's output in RUN/ itself (as before their flags were generated)
SAME_FOLDER = frozenset({"adapt_data", "adapt_steps", "num_evals", "final_episodes", "cert_samples", "certify_on"})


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


def overridden(trained: TrainConfig, cfg: TrainConfig, overrides: dict) -> tuple[TrainConfig, list[str]]:
    """``cfg`` (``trained``, maybe with other data or test tasks) with ``overrides`` applied
    (:func:`pbomac.running.config.with_overrides`: checked as a config file is), and the names of
    the choices they add. Only what meta-training never read can change: the ``meta_test`` and
    ``certificate`` sections (the splits only if meta-training read none of them) and the latent's
    :data:`LATENT_ADAPTATION`. ``certificate.choices`` are added to the run's (a choice named again
    replaces the run's, :func:`renewed_choices`)."""
    if not overrides:
        return cfg, []
    other = sorted(set(overrides) - {"meta_test", "certificate", "latent"})
    if other:
        raise ConfigError(
            f"{', '.join(other)} cannot change after training: only the meta_test and certificate sections "
            f"and the latent's adaptation fields ({', '.join(LATENT_ADAPTATION)})"
        )
    latent = set(overrides.get("latent", {})) - set(LATENT_ADAPTATION)
    if latent:
        raise ConfigError(
            f"latent fields {sorted(latent)} are read by meta-training; "
            f"after training only {', '.join(LATENT_ADAPTATION)} can change"
        )
    certificate = dict(overrides.get("certificate", {}))
    split = [k for k in SPLIT_FIELDS if k in certificate and certificate[k] != getattr(trained.certificate, k)]
    if split and trained.dataset.prior_fraction > 0:
        raise ConfigError(
            f"certificate.{split[0]} cannot change after training: with dataset.prior_fraction > 0 the splits "
            f"decide what meta-training read"
        )
    extra = tuple(certificate.pop("choices", ()))
    if extra:
        certificate["choices"] = list(renewed_choices(cfg.certificate.choices, extra) + extra)
    cfg = with_overrides(cfg, {**overrides, "certificate": certificate})
    return cfg, [str(c.get("name")) for c in extra if isinstance(c, dict)]


def load_run(
    run: str | Path,
    data: str | None = None,
    test_tasks: str | None = None,
    overrides: dict | None = None,
    window: int | None | bool = False,
    how: str = "after training",
) -> tuple[Learner, Any, dict]:
    """Rebuild a run's learner (``learner.setup``: its setup), its checkpointed state and the
    checkpoint's metadata from the run directory alone (``data``: the dataset's new path, or with
    ``test_tasks`` the data holding those meta-test tasks). ``overrides`` (``{section: {field:
    value}}``, :func:`overridden`) changes the run's ``meta_test`` and ``certificate`` settings and the
    latent's adaptation. Every setting of :data:`POST_HOC_SETTINGS` that differs from the run's is
    charged as a choice among 2 (:func:`post_hoc_choices`; ``how`` says where it changed), with the
    certificate's dependency ``window`` (``False``: the run's; ``None``: whole trajectories), which
    the caller passes to the certificate itself."""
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
    cfg, given = overridden(trained, cfg, overrides or {})
    compared = cfg
    if window is not False:
        compared = replace(compared, dataset=replace(cfg.dataset, dgod_window=-1 if window is None else window))
    auto = post_hoc_choices(trained, compared, given, how)
    if auto:
        cfg = replace(cfg, certificate=replace(cfg.certificate, choices=cfg.certificate.choices + auto))
    learner = make_learner(Setup.build(cfg))
    state, meta = load_checkpoint(run / CHECKPOINT_FILE, learner.init_state(stream_key(cfg.seed, "init")))
    return learner, state, meta


def output_folder(trained: TrainConfig, test_tasks: str | None, overrides: dict) -> str:
    """The folder of ``RUN`` that ``pbomac evaluate`` writes to (``""``: ``RUN`` itself): ``test-<tasks>``,
    then a part per overridden field that differs from the run's, ``<field>-<value>`` (``adapt-<objective>``,
    ``eps<epsilon>``; those of :data:`SAME_FOLDER` and added choices name none), joined by ``-``."""
    parts = [f"test-{test_tasks.replace(',', '_')}"] if test_tasks else []
    for section in ("meta_test", "latent", "certificate"):
        for key, value in overrides.get(section, {}).items():
            if key in SAME_FOLDER or key == "choices" or value == getattr(getattr(trained, section), key):
                continue
            shown = f"{value:g}" if isinstance(value, float) else str(value)
            parts.append({"adapt_objective": "adapt-", "cert_epsilon": "eps"}.get(key, f"{key}-") + shown)
    return "-".join(parts)


def evaluate_run(
    run: str | Path,
    data: str | None = None,
    test_tasks: str | None = None,
    overrides: dict | None = None,
    log=print,
) -> dict:
    """Reload a run's checkpoint, meta-test (and certify) it again and rewrite ``summary.json``;
    with ``test_tasks`` (held in ``data``, or in the run's own data) the meta-test runs on those
    tasks instead, and ``overrides`` change the run's settings as :func:`load_run` charges them; both
    write ``RUN/<folder>/summary.json`` and ``certificate.json`` instead (:func:`output_folder`;
    ``{"meta_test": {"adapt_lambda_ratio": 2048}}``: ``RUN/adapt_lambda_ratio-2048/``). ``log`` gets
    a line per phase."""
    run, overrides = Path(run), overrides or {}
    learner, state, meta = load_run(run, data, test_tasks, overrides, how="after training (pbomac evaluate)")
    setup = learner.setup
    trained = config_from_json(meta["config"])
    folder = output_folder(trained, test_tasks, overrides)
    previous = {}
    if (run / SUMMARY_FILE).exists():
        previous = json.loads((run / SUMMARY_FILE).read_text())
    summary = summarize(learner, state, previous.get("throughput", {}), log=log)
    metrics = MetricsLog.load(run / METRICS_FILE, int(state.step))
    out = run
    if folder:
        out = run / folder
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
