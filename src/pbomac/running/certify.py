"""``pbomac certify``: a trained run's certificates (per task, transfer, returns, Theorem 1 for
comparison) computed after training and written to ``RUN/certificate.json``.

The keys come from one stream, ``stream_key(seed, "certify", step)``: split into the adaptation's
and the certificate's, and the return certificates' rollouts fold the whole key with their own
constants (:func:`pbomac.running.evaluation.certify_returns`). The adaptation reads the test tasks'
data only and rolls out no episode."""

from __future__ import annotations

from pathlib import Path

import jax

from pbomac.algos.checks import check_int
from pbomac.errors import PbomacError
from pbomac.io import write_json
from pbomac.running.config import DatasetConfig, from_dict
from pbomac.running.evaluation import certify_returns
from pbomac.running.learners import is_certified
from pbomac.running.reload import load_run
from pbomac.running.streams import stream_key

CERTIFICATE_FILE = "certificate.json"


def window_option(flag: int | None) -> int | None | bool:
    """The certificates' ``window`` for ``--window``: absent (``None``) the run's ``dgod_window``
    (``False``), negative whole trajectories (``None``), else the window ``k``."""
    return False if flag is None else (None if flag < 0 else flag)


def certify_trained_run(
    run: str | Path,
    data: str | None = None,
    overrides: dict | None = None,
    window: int | None = None,
    grid_size: int = 32,
    log=print,
) -> dict:
    """Reload ``run``, adapt to its test tasks (no rollouts), certify the adaptation (``window``: the
    dependency window ``k``, ``-1`` whole trajectories, ``None`` the run's ``dgod_window``;
    ``grid_size`` the lambda grid of the tightened bound) and the adapted policies' returns (``log``
    their rollouts), and write ``RUN/certificate.json``. ``data`` and ``overrides`` (``{section:
    {field: value}}``) change the run's settings as :func:`pbomac.running.reload.load_run` charges
    them. Returns the certificate; a run without a PAC-Bayes posterior is refused."""
    if window is not None:
        from_dict(DatasetConfig, {"dgod_window": window}, "dataset.")  # checked as train's dataset.dgod_window
    check_int("grid_size", grid_size, 1, "points of the tightened bound's lambda grid")
    learner, state, _ = load_run(
        run, data, overrides=overrides, window=window_option(window), how="after training (pbomac certify)"
    )
    setup = learner.setup
    if not is_certified(learner):
        raise PbomacError(f"{run}: a {setup.cfg.algo} run has no PAC-Bayes posterior to certify")
    key = stream_key(setup.cfg.seed, "certify", int(state.step))
    k_adapt, k_cert = jax.random.split(key)
    adaptation = learner.adapt(state, setup.test_tasks, k_adapt)  # the adaptation only: no rollouts
    cert = learner.certificate(state, adaptation, k_cert, window=window_option(window), grid_size=grid_size)
    # the return certificates roll the adapted policies out, from the certify key folded with their constants
    cert["return"] = certify_returns(learner, state, adaptation, key, log=log)
    cert["run"] = str(run)
    cert["steps"] = int(state.step)
    write_json(Path(run) / CERTIFICATE_FILE, cert)
    return cert
