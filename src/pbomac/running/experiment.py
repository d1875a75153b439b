"""Experiments: a JSON spec expanded into trials (algorithms x benchmarks x vary-grid x seeds),
each trained into its own ordinary run directory, in parallel through Ray or in-process.

This module is the public API; each job lives in its own module, layered in this order (each
imports only those above it):

- :mod:`pbomac.running.scores`: the normalised score and the selection metrics (``METRICS``);
- :mod:`pbomac.running.records`: the typed records, :class:`Trial`, :class:`TrialRecord` (its
  ``status`` a :class:`TrialStatus`), :class:`UnchosenPair`, and their strict loader;
- :mod:`pbomac.running.spec`: the spec format (documented there), :func:`load_spec` (the file as
  given), :func:`validate_spec` (an :class:`ExperimentSpec` of :class:`Benchmark` and
  :class:`SelectBlock` records), :func:`experiment_spec` (both), :func:`only_benchmarks`, the data
  hook :func:`default_data`;
- :mod:`pbomac.running.expansion`: trials, their ids, configs and folders: :func:`expand_spec`,
  :func:`expand_selection`, :func:`trial_dir`;
- :mod:`pbomac.running.selection`: settings chosen on validation trials, :func:`choose`;
- :mod:`pbomac.running.execution`: running the trials (Ray or in-process) and ``experiment.json``:
  :func:`run_experiment`, :func:`run_trial`, shared meta-training (:func:`shared_meta_training`,
  :func:`retest_trial`), :func:`is_finished`, :func:`failed`.

The experiment folder's aggregates are :mod:`pbomac.running.aggregate`'s. Import from here; a
test that patches a private name patches it in the module that holds it.
"""

from __future__ import annotations

from pbomac.running.aggregate import SUMMARY_FILE
from pbomac.running.execution import (
    CONFIG_FILE,
    LOG_FILE,
    TrialFn,
    failed,
    is_finished,
    retest_trial,
    run_experiment,
    run_trial,
    shared_meta_training,
)
from pbomac.running.expansion import SELECT_DIR, TRIALS_DIR, VARY_LABELS, expand_selection, expand_spec, trial_dir
from pbomac.running.records import STATUSES, Record, Trial, TrialRecord, TrialStatus, UnchosenPair
from pbomac.running.scores import METRICS
from pbomac.running.selection import choose
from pbomac.running.spec import (
    BENCHMARK_KEYS,
    FIXED_KEYS,
    SELECT_KEYS,
    SPEC_KEYS,
    Benchmark,
    ExperimentSpec,
    SelectBlock,
    default_data,
    experiment_spec,
    load_spec,
    only_benchmarks,
    validate_spec,
)

__all__ = [
    "BENCHMARK_KEYS",
    "Benchmark",
    "CONFIG_FILE",
    "ExperimentSpec",
    "Record",
    "SelectBlock",
    "Trial",
    "TrialRecord",
    "TrialStatus",
    "UnchosenPair",
    "FIXED_KEYS",
    "LOG_FILE",
    "METRICS",
    "SELECT_DIR",
    "SELECT_KEYS",
    "SPEC_KEYS",
    "STATUSES",
    "SUMMARY_FILE",
    "TRIALS_DIR",
    "TrialFn",
    "VARY_LABELS",
    "choose",
    "default_data",
    "experiment_spec",
    "expand_selection",
    "expand_spec",
    "failed",
    "is_finished",
    "load_spec",
    "only_benchmarks",
    "retest_trial",
    "run_experiment",
    "run_trial",
    "shared_meta_training",
    "trial_dir",
    "validate_spec",
]
