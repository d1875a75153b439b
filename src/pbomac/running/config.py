"""Run configuration: frozen dataclasses, JSON files and command-line flags generated from them.

Precedence: dataclass defaults < ``--config FILE`` (or a packaged preset's name) < command-line
flags. The resolved config is written into every run directory as ``config.json`` and is enough
to rebuild the run.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import inspect
import json
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path

from pbomac.algos.checks import MAX_SEED, check_int, check_number
from pbomac.algos.focal import FocalConfig
from pbomac.algos.latent import LatentConfig
from pbomac.algos.pbomac import ADAPT_INITS, PBOMACConfig
from pbomac.algos.td3bc import TD3BCConfig
from pbomac.errors import ConfigError
from pbomac.running.strict import from_dict

MAX_STEPS = 10**9  # meta-steps of one run (a larger count is a typo, not a plan)


NORMALISERS = ("task", "pooled")


@dataclass(frozen=True)
class DatasetConfig:
    """How the offline data is read and sampled (docs/theory.md §3).

    A trajectory's transitions are dependent; under the ``k``-dependence model (``dgod_window``)
    transitions ``t, t'`` of one trajectory are adjacent when ``|t - t'| <= k``. The ``"dgod"``
    sampler draws each task's minibatch from one i.i.d. sub-dataset ``S_j`` of an exact fractional
    cover, with probability ``w_j |S_j| / K``; ``"uniform"`` draws rows uniformly."""

    terminal_at_timeout: bool = True  # authors' loaders mark a trajectory's last row terminal
    sampler: str = "uniform"  # minibatches: "uniform", or "dgod" (one i.i.d. sub-dataset each)
    dgod_window: int = -1  # k of the k-dependence window; -1 = whole trajectory (clique)
    prior_fraction: float = 0.0  # tasks both trained and tested on: share of trajectories meta-training reads (0: all)
    normaliser: str = "task"  # observation statistics: "task" (each task its own), "pooled" (the training tasks')

    def __post_init__(self):
        if self.sampler not in ("uniform", "dgod"):
            raise ConfigError(f"sampler must be 'uniform' or 'dgod', got {self.sampler!r}")
        if self.normaliser not in NORMALISERS:
            raise ConfigError(f"normaliser must be one of {', '.join(NORMALISERS)}, got {self.normaliser!r}")
        check_int("dgod_window", self.dgod_window, -1, "the window k; -1 = whole trajectories")
        check_number(
            "prior_fraction", self.prior_fraction, 0, 1, "a share of a task's trajectories (0: all)", high_open=True
        )

    @property
    def window(self) -> int | None:
        """The window ``k`` of the dependency model (``None``: whole trajectories are cliques)."""
        return None if self.dgod_window < 0 else self.dgod_window


CERTIFY_ON = ("adapt", "adapt+heldout")  # the trajectories a per-task certificate is computed on
ADAPT_DATA = ("offline", "online", "random")  # meta-test contexts: the task's data, the prior's policy, uniform actions
TASK_PRIORS = ("none", "norm")  # pbomac-latent's prior of a test task: the meta-learned P, or its own (norm split)


@dataclass(frozen=True)
class MetaTestConfig:
    """Meta-testing (Algorithm 2, docs/theory.md §6): each test task's posterior starts at the
    learned prior and takes ``adapt_steps`` steps on its adaptation data (the task's offline
    adaptation split, or ``ceil(online_steps / horizon)`` episodes of the prior's mean policy; with
    ``adapt_trajectories = K > 0`` the split's first ``K`` trajectories, or ``K`` episodes, and
    the per-task certificates are computed on those ``K`` offline trajectories), minimising
    ``lhat(Q) + X*(S) E KL(Q||P) / (c m)`` ("td3bc") or its per-task certificate ("bound"); the
    adapted mean policy is then scored over ``num_evals`` episodes per task at every evaluation of
    the learning curve, and over ``final_episodes`` in the final evaluation (``summary.json`` and
    its return certificate, ``docs/certificates.md`` (C))."""

    adapt_data: str = "offline"  # meta-test context: "offline" (task data), "online" (the prior's policy) or "random"
    adapt_steps: int = 20  # meta-test adaptation steps (critic steps; every learner that adapts gets these)
    adapt_objective: str = "td3bc"  # meta-test adaptation: "td3bc" (Algorithm 2) or "bound" (its certificate)
    adapt_lambda_ratio: float = 0.0  # c of PBOMAC's "td3bc" adaptation only (ours; 0: pbomac.lambda_ratio, the paper)
    adapt_init: str = "prior"  # PBOMAC's new posteriors start at: "prior" (the paper) or "trained-variance" (ours)
    online_steps: int = 600  # environment steps of online adaptation data (adapt_data "online")
    adapt_trajectories: int = 0  # context size K: the adaptation split's first K trajectories, or K episodes (0: all)
    task_prior: str = "none"  # pbomac-latent: "norm" fits each test task's own prior on its normaliser split
    num_evals: int = 10  # evaluation episodes per task (the learning curve's)
    final_episodes: int = 50  # episodes per test task of the final evaluation (summary, return certificate)
    eval_train_tasks: bool = True  # also meta-test the training tasks (meta-overfitting gap)
    random_episodes: int = 10  # episodes per task of the uniform random baseline

    def __post_init__(self):
        if self.adapt_data not in ADAPT_DATA:
            raise ConfigError(f"adapt_data must be one of {', '.join(ADAPT_DATA)}, got {self.adapt_data!r}")
        check_int("adapt_steps", self.adapt_steps, 0, "meta-test adaptation steps")
        if self.adapt_objective not in ("td3bc", "bound"):
            raise ConfigError(f"adapt_objective must be 'td3bc' or 'bound', got {self.adapt_objective!r}")
        check_number("adapt_lambda_ratio", self.adapt_lambda_ratio, 0, why="c of adaptation (0: pbomac.lambda_ratio)")
        if self.adapt_init not in ADAPT_INITS:
            raise ConfigError(f"adapt_init must be one of {', '.join(ADAPT_INITS)}, got {self.adapt_init!r}")
        check_int("online_steps", self.online_steps, 0, "environment steps of online adaptation data")
        check_int("adapt_trajectories", self.adapt_trajectories, 0, "trajectories of the adaptation context (0: all)")
        if self.task_prior not in TASK_PRIORS:
            raise ConfigError(f"task_prior must be one of {', '.join(TASK_PRIORS)}, got {self.task_prior!r}")
        check_int("num_evals", self.num_evals, 1, "evaluation episodes per task")
        check_int("final_episodes", self.final_episodes, 1, "episodes per test task of the final evaluation")
        check_int("random_episodes", self.random_episodes, 1, "the random baseline needs an episode per task")


@dataclass(frozen=True)
class CertificateConfig:
    """The per-task and transfer certificates (``docs/certificates.md``), fixed before training."""

    norm_fraction: float = 0.1  # share of each task's trajectories that only fits its observation normaliser
    heldout_fraction: float = 0.2  # share held out from adaptation (the measured loss; certified with certify_on)
    certify_on: str = "adapt"  # "adapt+heldout": the per-task certificates also count the held-out trajectories
    split_seed: int = 0  # seed of the trajectory splits (independent of the data's content)
    cert_delta: float = 0.05  # total confidence of certificate.json, split over its statements
    cert_epsilon: float = 0.5  # certified deviation: ||pi(s) - a||_inf >= epsilon * max_action counts as an error
    cert_samples: int = 2000  # posterior draws per row of the Gibbs estimate (independent across rows)
    loss_bound: float = 1.0  # b of the bounded surrogate loss min((Q1 - y)^2, b) in [0, b]
    choices: tuple[dict, ...] = ()  # data-dependent choices {name, candidates, chosen_on[, tasks, env]}: ln(K) each

    def __post_init__(self):
        from pbomac.data.splits import check_fractions

        for name in ("norm_fraction", "heldout_fraction"):
            check_number(name, getattr(self, name), 0, 1, "a share of each task's trajectories", high_open=True)
        check_fractions(self.norm_fraction, self.heldout_fraction)
        if self.certify_on not in CERTIFY_ON:
            raise ConfigError(f"certify_on must be one of {', '.join(CERTIFY_ON)}, got {self.certify_on!r}")
        if self.certify_on == "adapt+heldout" and self.heldout_fraction == 0:
            raise ConfigError("certify_on 'adapt+heldout' needs a held-out split: set heldout_fraction > 0")
        check_int("split_seed", self.split_seed, 0, "a NumPy seed")
        check_number("cert_delta", self.cert_delta, 0, 1, "a confidence", low_open=True, high_open=True)
        check_number(
            "cert_epsilon", self.cert_epsilon, 0, 2, "a share of max_action; actions span 2 max_action", low_open=True
        )
        check_int("cert_samples", self.cert_samples, 1, "posterior draws of the Gibbs estimate")
        check_number("loss_bound", self.loss_bound, 0, why="b of the surrogate loss in [0, b]", low_open=True)
        for choice in self.choices:
            tasks = choice.get("tasks", []) if isinstance(choice, dict) else None
            if (
                not isinstance(choice, dict)
                or set(choice) - {"name", "candidates", "chosen_on", "tasks", "env"}
                or not isinstance(choice.get("name"), str)
                or not isinstance(choice.get("env", ""), str)
                or isinstance(choice.get("candidates"), bool)
                or not isinstance(choice.get("candidates"), int)
                or choice["candidates"] < 1
                or not isinstance(tasks, (list, tuple))
                or not all(isinstance(t, int) and not isinstance(t, bool) for t in tasks)
            ):
                raise ConfigError(
                    f'each of certificate.choices must be {{"name": str, "candidates": int >= 1, '
                    f'"chosen_on": str[, "tasks": [the task ids the choice looked at]][, "env": their '
                    f"benchmark, if another]}}, "
                    f"got {choice!r}"
                )


@dataclass(frozen=True)
class TrainConfig:
    """One meta-training run: what to train on which tasks, for how long; the sections hold the
    learner (``td3bc``, ``pbomac``, ``focal``), the data, the meta-test and the certificates."""

    algo: str = "pbomac"  # algorithm id (``pbomac algos`` lists them)
    env: str = "point-robot-wind"  # benchmark id (``pbomac envs`` lists them)
    env_options: dict = field(default_factory=dict)  # task-family options, e.g. {"action_scale": 0.1}
    data: str = ""  # dataset: our .npz / folder, the authors' goal_idx<k> folder, minari:NAME or own (collected)
    steps: int = 4000  # meta-steps (critic updates)
    seed: int = 0  # seed of initialisation, minibatches and evaluation
    steps_per_call: int = 250  # meta-steps compiled into one call (the last call runs the remainder)
    eval_every: int = 1000  # meta-steps between evaluations and checkpoints (at the first call boundary after each)
    train_task_limit: int = 0  # meta-train on the first k training tasks only (0: all)
    train_tasks: str = ""  # meta-train on these of the family's training tasks, "A-B,C-D" (default: all of them)
    validation_tasks: int = 0  # hold the last K training tasks out of meta-training, meta-test on them (to choose)
    test_tasks: str = ""  # meta-test tasks "A-B" or "a,b,c" (default: the family's)
    test_data: str = ""  # dataset holding the meta-test tasks, if not --data (pbomac evaluate --test-tasks)
    td3bc: TD3BCConfig = field(default_factory=TD3BCConfig)  # the TD3+BC actor-critic every algorithm trains
    pbomac: PBOMACConfig = field(default_factory=PBOMACConfig)  # PBOMAC's prior, posteriors and objective
    focal: FocalConfig = field(default_factory=FocalConfig)  # FOCAL's own settings (--algo focal)
    latent: LatentConfig = field(default_factory=LatentConfig)  # the task latent of --algo pbomac-latent
    dataset: DatasetConfig = field(default_factory=DatasetConfig)  # reading and sampling the data
    meta_test: MetaTestConfig = field(default_factory=MetaTestConfig)  # adaptation and evaluation
    certificate: CertificateConfig = field(default_factory=CertificateConfig)  # data splits and the certificates

    def __post_init__(self):
        check_int("steps", self.steps, 0, "meta-steps; 10^9 take weeks at any throughput measured here", MAX_STEPS)
        check_int("seed", self.seed, 0, "a non-negative 31-bit integer, as JAX keys and NumPy seeds take", MAX_SEED)
        check_int("steps_per_call", self.steps_per_call, 1, "meta-steps per compiled call")
        check_int("eval_every", self.eval_every, 1, "meta-steps between evaluations")
        check_int("train_task_limit", self.train_task_limit, 0, "0: all training tasks")
        check_int("validation_tasks", self.validation_tasks, 0, "0: no validation tasks")
        pf = self.td3bc.policy_freq
        if self.steps_per_call % pf:
            raise ConfigError(
                f"steps_per_call={self.steps_per_call} must be a multiple of policy_freq={pf} "
                f"(a call runs whole actor cycles); try {_nearest_multiples(self.steps_per_call, pf)}"
            )
        if self.steps % pf:
            raise ConfigError(
                f"steps={self.steps} must be a multiple of policy_freq={pf} (training runs whole "
                f"actor cycles); try {_nearest_multiples(self.steps, pf)}"
            )
        if self.validation_tasks and self.test_tasks:
            raise ConfigError(
                "validation_tasks and test_tasks exclude each other: a validation run meta-tests on "
                "its held-out training tasks"
            )
        from pbomac.algos.registry import get_algo

        get_algo(self.algo)  # unknown ids raise ConfigError listing the known ones


def _nearest_multiples(value: int, k: int) -> str:
    """``"a or b"``: the multiples of ``k`` nearest ``value`` (below and above; only positive ones)."""
    below, above = value - value % k, value - value % k + k
    return " or ".join(str(v) for v in (below, above) if v > 0)


# Fields of the earlier layout, where one PBOMACConfig held the TD3+BC, data, meta-test and
# certificate settings and TrainConfig the meta-test's: old dotted path -> new. Old config files,
# presets and run directories load through :func:`upgrade`.
MOVED = {
    **{
        f"pbomac.{name}": f"td3bc.{name}"
        for name in (
            "hidden",
            "batch_size",
            "lr",
            "decay_step",
            "gamma",
            "tau",
            "policy_noise",
            "noise_clip",
            "policy_freq",
            "alpha",
        )
    },
    **{f"pbomac.{name}": f"dataset.{name}" for name in ("terminal_at_timeout", "sampler", "dgod_window")},
    "pbomac.loss_bound": "certificate.loss_bound",
    "pbomac.task_complexity": "pbomac.task_kl_term",  # the objective's terms, not Theorem 1's of that name
    "pbomac.meta_complexity": "pbomac.meta_kl_term",
    "pbomac.snap_iter_nums": "meta_test.adapt_steps",
    "pbomac.adapt_objective": "meta_test.adapt_objective",
    "pbomac.snap_init_steps": "meta_test.online_steps",
    "pbomac.num_evals": "meta_test.num_evals",
    "adapt": "meta_test.adapt_data",
    "eval_train_tasks": "meta_test.eval_train_tasks",
    "random_episodes": "meta_test.random_episodes",
}
_RENAMED = {old.rpartition(".")[2]: new.rpartition(".")[2] for old, new in MOVED.items()}


def moved_key(key: str) -> str:
    """The current dotted path of config field ``key`` (itself unless it moved, see :data:`MOVED`)."""
    return MOVED.get(key, key)


def upgrade(data: dict) -> dict:
    """A copy of the (possibly partial) TrainConfig dict ``data`` with the fields of the earlier
    layout moved to their sections (:data:`MOVED`) and the names in ``certificate.choices``
    renamed; a field given both ways with different values is a :class:`ConfigError` naming both."""
    out = copy.deepcopy(data)
    for old, new in MOVED.items():
        old_section, _, old_name = old.rpartition(".")
        source = out.get(old_section) if old_section else out
        if not isinstance(source, dict) or old_name not in source:
            continue
        value = source.pop(old_name)
        new_section, _, new_name = new.rpartition(".")
        target = out.setdefault(new_section, {})
        if not isinstance(target, dict):
            raise ConfigError(f"config field {new_section}: expected an object, got {target!r}")
        if new_name in target and target[new_name] != value:
            raise ConfigError(
                f"config field {old} is now {new}; both are given, with different values "
                f"({value!r} and {target[new_name]!r}): keep {new}"
            )
        target[new_name] = value
    certificate = out.get("certificate")
    if isinstance(certificate, dict) and isinstance(certificate.get("choices"), (list, tuple)):
        certificate["choices"] = [
            {**c, "name": _RENAMED.get(c["name"], c["name"])}
            if isinstance(c, dict) and isinstance(c.get("name"), str)
            else c
            for c in certificate["choices"]
        ]
    return out


def flat_fields(d: dict, prefix: str = "") -> dict:
    """A nested config dict as ``{dotted path: value}``."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flat_fields(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def to_dict(cfg) -> dict:
    """A JSON-ready dict of a (nested) config dataclass."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def merge(base: dict, override: dict) -> dict:
    """Deep merge of nested dicts (``override`` wins)."""
    out = dict(base)
    for k, v in override.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config_file(path: str | Path) -> dict:
    from pbomac.io import read_json_object

    return read_json_object(path, "config file", ConfigError)


# --------------------------------------------------------------------------------------------
# command-line flags generated from the dataclasses

SECTIONS = {
    "td3bc": TD3BCConfig,
    "pbomac": PBOMACConfig,
    "focal": FocalConfig,
    "latent": LatentConfig,
    "dataset": DatasetConfig,
    "meta_test": MetaTestConfig,
    "certificate": CertificateConfig,
}  # nested sections; each field gets a flag
_TITLES = {
    "td3bc": "TD3+BC, the actor-critic every algorithm trains",
    "pbomac": "PBOMAC's prior, posteriors and objective",
    "focal": "FOCAL hyperparameters (--algo focal)",
    "latent": "the task latent of --algo pbomac-latent",
    "dataset": "reading and sampling the data",
    "meta_test": "meta-test: adaptation and evaluation",
    "certificate": "data splits and certificates",
}
_FLAG_ALIASES = {  # flags of renamed fields that keep working
    "meta_test.adapt_data": ("--adapt",),
    "meta_test.adapt_steps": ("--snap-iter-nums",),
    "meta_test.online_steps": ("--snap-init-steps",),
}
_FLAG_FIELDS = {  # TrainConfig fields that get a flag; every section field gets one too
    "algo",
    "env",
    "data",
    "steps",
    "seed",
    "steps_per_call",
    "eval_every",
    "train_task_limit",
    "train_tasks",
    "validation_tasks",
    "test_tasks",
}


def _flag_type(tp):
    if typing.get_origin(tp) is tuple:
        inner = typing.get_args(tp)[0]
        return lambda s: tuple(inner(x) for x in s.split(",") if x.strip())
    return tp


def field_comments(cls) -> dict[str, str]:
    """The ``# comment`` after each field of dataclass ``cls`` in its source (the flag's help)."""
    pattern = re.compile(r"^\s+(\w+):[^#]*#\s*(.*)$")
    return {m.group(1): m.group(2) for line in inspect.getsource(cls).splitlines() if (m := pattern.match(line))}


def add_config_flags(parser: argparse.ArgumentParser, skip: typing.AbstractSet[str] = frozenset()) -> None:
    """Add one flag per config field (defaults ``None``: unset flags do not override)."""
    _add_flags(parser, TrainConfig, "", "run", _FLAG_FIELDS - set(skip), {}, {}, "")
    add_section_flags(parser, tuple(SECTIONS), skip=skip)


def add_section_flags(
    parser: argparse.ArgumentParser,
    sections: typing.Iterable[str],
    skip: typing.AbstractSet[str] = frozenset(),
    aliases: typing.Mapping[str, tuple[str, ...]] | None = None,
    helps: typing.Mapping[str, str] | None = None,
    default_note: str = "",
) -> None:
    """One flag per field of each of ``sections`` (names of :data:`SECTIONS`), ``dest`` the dotted
    path (``meta_test.adapt_steps``), default ``None`` (:func:`section_overrides` reads them back);
    ``aliases`` / ``helps`` (by dotted path) add flag names / replace the help; ``default_note``
    replaces ``(default VALUE)`` in every help (e.g. ``"(default: the run's)"``)."""
    extra = {**_FLAG_ALIASES, **(aliases or {})}
    for name in sections:
        fields_ = {f.name for f in dataclasses.fields(SECTIONS[name])} - set(skip)
        _add_flags(parser, SECTIONS[name], name + ".", _TITLES[name], fields_, extra, helps or {}, default_note)


def _add_flags(
    parser, cls, prefix: str, title: str, names, aliases: typing.Mapping, helps: typing.Mapping, default_note: str
) -> None:
    hints = typing.get_type_hints(cls)
    comments = field_comments(cls)
    group = parser.add_argument_group(title)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if f.name not in names or (typing.get_origin(tp) is tuple and typing.get_args(tp)[0] is dict):
            continue  # lists of objects live in config files only
        dest = prefix + f.name
        flags = ("--" + f.name.replace("_", "-"), *aliases.get(dest, ()))
        default = f.default if f.default is not dataclasses.MISSING else None
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
        text = helps.get(dest) or f"{comments.get(f.name, '')} {default_note or f'(default {shown})'}"
        if tp is bool:
            kwargs: dict = {"action": argparse.BooleanOptionalAction}
        else:
            kwargs = {"type": _flag_type(tp), "metavar": "V"}
        group.add_argument(*flags, dest=dest, default=None, help=text.replace("%", "%%"), **kwargs)


def section_overrides(args: argparse.Namespace, sections: typing.Iterable[str] = tuple(SECTIONS)) -> dict:
    """The section flags set in ``args`` (those :func:`add_section_flags` adds) as
    ``{section: {field: value}}``, sections without one left out."""
    wanted = set(sections)
    out: dict[str, dict] = {}
    for dest, value in vars(args).items():
        section, _, name = dest.partition(".")
        if value is not None and name and section in wanted and section in SECTIONS:
            out.setdefault(section, {})[name] = value
    return out


def resolve(args: argparse.Namespace, base: dict | None = None) -> TrainConfig:
    """TrainConfig from defaults, ``args.config`` (a packaged preset's name or a JSON file, see
    :func:`pbomac.presets.config_path`) and the flags set in ``args``."""
    from pbomac.presets import config_path

    data = upgrade(base or {})
    if getattr(args, "config", None):
        data = merge(data, upgrade(load_config_file(config_path(args.config))))
    flags: dict = {k: v for k, v in vars(args).items() if k in _FLAG_FIELDS and v is not None}
    data = merge(data, merge(flags, section_overrides(args)))
    return from_dict(TrainConfig, data)


def with_overrides(cfg: TrainConfig, overrides: dict) -> TrainConfig:
    """``cfg`` with ``overrides`` (a partial TrainConfig dict, ``{section: {field: value}}``)
    deep-merged in and checked as :func:`resolve` checks a config (types, ranges, cross-field rules)."""
    return from_dict(TrainConfig, merge(to_dict(cfg), upgrade(overrides)))


def config_from_json(data: dict) -> TrainConfig:
    """TrainConfig from a config file's dict, in this layout or the earlier one (:func:`upgrade`)."""
    return from_dict(TrainConfig, upgrade(data))
