"""Meta-training throughput: the compiled PBOMAC update vs a per-task Python loop (same losses, JAX).

    python benchmarks/throughput.py --out FILE.json [--quick]

One *meta-step* is one critic update of every task's posterior and of the prior; the actor, its
prior and the soft target updates run every ``policy_freq`` (= 2) meta-steps, as in
:func:`pbomac.algos.pbomac.make_train_fn`. Two implementations are timed, interleaved rep by rep:

1. *compiled*: ``make_train_fn(td3, cfg, n, m, max_action=1.0, steps_per_call=K)``, one jitted
   ``lax.scan`` call running K meta-steps for all tasks at once (posteriors stacked on a task axis,
   losses vmapped);
2. *loop*: the way the authors' PyTorch code works. Every meta-step runs a Python loop over the
   tasks, each calling a jitted per-task gradient function (``critic_objective`` /
   ``actor_objective`` of :mod:`pbomac.algos.pbomac` on a one-task slice, with the task-complexity
   coefficient rescaled so that its gradient is exactly the full objective's), accumulates the
   prior's gradient over tasks plus the gradient of the meta-complexity term, then applies Adam
   (optax, the same schedule) to each task's posterior and to the prior, and soft-updates the
   targets task by task.

Before timing, the script asserts on a small size that one TD3 cycle of the loop (2 critic steps,
1 actor step, target update) from a trained state gives the compiled step's parameters, optimiser
moments and gradients to ~1e-5: the loop replays the compiled step's key splits and batches, and a
"pass-through" PRNG implementation (threefry underneath) makes ``critic_objective``'s internal
``split(key, 1)`` of a one-task slice return the very per-task key that the vmapped version uses,
so both draw identical local-reparameterisation and target-policy noise.

Rates exclude compilation (two warm-up calls of the compiled update, one warm-up cycle for the
loop). The machine may be shared: compare ``ratio`` (median of per-rep compiled/loop ratios), not
absolute numbers across runs.

``--authors`` also times the authors' PyTorch code at each size in the same run, through the shared
harness (``../shared/tools/authors-bench``: ``setup.sh`` builds its venv on first use,
``time_authors.py`` times ``MetaLearner.train`` on their Point-Robot-Wind config with 1 and 2 torch
threads), and reports ``authors_steps_per_s`` (the faster thread count) and ``vs_authors`` (compiled
over authors) per size. ``--memory`` runs ``pbomac train`` on Point-Robot-Wind at each size in a child
process and reports its peak resident memory (``train_peak_rss_mb``, the same measure as the harness's
``peak_rss_mb``: the whole process, data loading included).
"""

from __future__ import annotations

import argparse
import json
import contextlib
import datetime as _dt
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.extend.random as jxr
import jax.numpy as jnp
import optax

from pbomac.algos import pbomac as pb
from pbomac.algos import td3bc
from pbomac.algos.td3bc import TD3BCConfig
from pbomac.bounds.pac_bayes import kl_hyper
from pbomac.io import write_json

OBS_DIM, ACT_DIM, M_PER_TASK, N_TASKS, BATCH = 2, 2, 1000, 10, 256
MAX_ACTION = 1.0
PAPER_HIDDEN = (300, 300, 300)


# --------------------------------------------------------------------------------------------
# analytic FLOP count


def _mlp_flop(sizes) -> int:
    """Matmul FLOPs of one forward pass of a mean (deterministic) MLP, per example."""
    return sum(2 * a * b for a, b in zip(sizes[:-1], sizes[1:]))


def flop_per_step(
    hidden,
    n_tasks: int = N_TASKS,
    batch: int = BATCH,
    obs_dim: int = OBS_DIM,
    act_dim: int = ACT_DIM,
    policy_freq: int = 2,
) -> dict:
    """Analytic matmul FLOPs of one meta-step (all tasks); only matmuls are counted.

    A matmul of ``in -> out`` costs ``2 in out`` FLOPs per example forward. Its backward costs
    ``2 in out`` for the weight gradient (when the weights are differentiated) plus ``2 in out`` for
    the input gradient (when the layer's input needs one), so "backward = 2x forward" for layers
    that need both, 1x for the first layer of a network whose input is data. A stochastic layer
    (local reparameterisation) does two matmuls, ``x W_mu`` and ``x^2 exp(W_logvar)``.

    Per task and per example:

    * critic step (every meta-step): target actor mean net on ``s'`` (forward only) + twin target
      critic mean nets on ``(s', a')`` (forward only) + twin online stochastic critics on ``(s, a)``
      (forward, 2 matmuls per layer; backward: weight grads of all layers, input grads of all but
      the first);
    * actor step (every ``policy_freq``-th meta-step, so weighted 1/policy_freq): stochastic actor
      on ``s`` (forward; backward weight grads all layers, input grads all but the first) + the
      critic posterior's mean net Q1 on ``(s, pi(s))`` (forward + input grads of every layer, its
      weights are under ``stop_gradient`` so no weight grads).

    Times ``batch`` examples and ``n_tasks`` tasks. Not counted: biases, activations, the random
    numbers, KL terms, Adam and target updates (all elementwise).
    """
    c_sizes = [obs_dim + act_dim, *hidden, 1]
    a_sizes = [obs_dim, *hidden, act_dim]
    fc, fa = _mlp_flop(c_sizes), _mlp_flop(a_sizes)
    fc1, fa1 = 2 * c_sizes[0] * c_sizes[1], 2 * a_sizes[0] * a_sizes[1]
    critic_targets = fa + 2 * fc
    critic_online = 2 * (2 * fc) + 2 * (2 * fc + 2 * (fc - fc1))  # 2 twins x (fwd + bwd), 2 matmuls/layer
    actor_pi = 2 * fa + (2 * fa + 2 * (fa - fa1))
    actor_q1 = fc + fc
    per_ex = critic_targets + critic_online + (actor_pi + actor_q1) / policy_freq
    scale = batch * n_tasks
    return {
        "gflop_per_step": per_ex * scale / 1e9,
        "gflop_critic_step": (critic_targets + critic_online) * scale / 1e9,
        "gflop_actor_step": (actor_pi + actor_q1) * scale / 1e9,
    }


# --------------------------------------------------------------------------------------------
# a pass-through PRNG: threefry underneath, but ``split`` of a *flagged* key returns the wrapped
# key itself, so ``critic_objective(one-task slice, key=wrap(k_i))`` uses exactly ``k_i`` as the
# task key, the key that the vmapped compiled objective gives task i (``split(key, n)[i]``).

_TF = jxr.threefry_prng_impl


def _pt_seed(seed):
    return jnp.concatenate([jnp.zeros((1,), jnp.uint32), _TF.seed(seed)])


def _pt_split(data, shape):
    flag, inner = data[0], data[1:]
    normal = _TF.split(inner, shape)
    normal = jnp.concatenate([jnp.zeros(normal.shape[:-1] + (1,), jnp.uint32), normal], axis=-1)
    through = jnp.broadcast_to(jnp.concatenate([jnp.zeros((1,), jnp.uint32), inner]), tuple(shape) + (3,))
    return jnp.where(flag == 1, through, normal)


def _pt_bits(data, bit_width, shape):
    return _TF.random_bits(data[1:], bit_width, shape)


def _pt_fold_in(data, x):
    return jnp.concatenate([jnp.zeros((1,), jnp.uint32), _TF.fold_in(data[1:], x)])


PASSTHROUGH = jxr.define_prng_impl(
    key_shape=(3,),
    seed=_pt_seed,
    split=_pt_split,
    random_bits=_pt_bits,
    fold_in=_pt_fold_in,
    name="threefry_passthrough",
)


def passthrough_key(raw_threefry_key):
    """A key whose ``split(., 1)[0]`` is ``raw_threefry_key`` (then behaves as threefry)."""
    return jax.random.wrap_key_data(jnp.concatenate([jnp.ones((1,), jnp.uint32), raw_threefry_key]), impl=PASSTHROUGH)


# --------------------------------------------------------------------------------------------
# the per-task Python loop


def _threefry_mode(partitionable: bool | None):
    return contextlib.nullcontext() if partitionable is None else jax.threefry_partitionable(partitionable)


def _take(tree, i):
    return jax.tree.map(lambda x: x[i : i + 1], tree)


def _cat(trees):
    return jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *trees)


def _split_opt(opt_state, i):
    """Task ``i``'s (``i`` int) or the prior's (``i=None``) part of an optax chain state over
    ``(posteriors, prior)``: Adam moments are split, step counters shared."""
    out = []
    for s in opt_state:
        if hasattr(s, "mu") and hasattr(s, "nu"):
            pick = (lambda t: t[1]) if i is None else (lambda t: _take(t[0], i))
            s = s._replace(mu=pick(s.mu), nu=pick(s.nu))
        out.append(s)
    return tuple(out)


def _join_opt(task_states, prior_state):
    out = []
    for k, s in enumerate(prior_state):
        if hasattr(s, "mu") and hasattr(s, "nu"):
            s = s._replace(
                mu=(_cat([t[k].mu for t in task_states]), s.mu), nu=(_cat([t[k].nu for t in task_states]), s.nu)
            )
        out.append(s)
    return tuple(out)


class LoopTrainer:
    """Per-task Python loop over jitted per-task functions, one Adam state per posterior and prior."""

    def __init__(
        self,
        td3: TD3BCConfig,
        cfg: pb.PBOMACConfig,
        n: int,
        m: int,
        max_action: float,
        threefry_partitionable: bool | None = None,
    ):
        self.cfg, self.n, self.pf = cfg, n, td3.policy_freq
        # None: JAX's global setting; True/False: run the loop's calls under that threefry mode (to
        # match a compiled update that sets it for itself)
        self.threefry_partitionable = threefry_partitionable
        coefs = pb.complexity_coefs(cfg, n, m)
        # One-task slice: mean(losses) is task i's loss; (1/n) * [loss_i + n c_task EKL_i] is task i's
        # share of J, and the meta term (learn_prior=False: 0 here) is added once, below.
        task_coefs = pb.Coefs(task=n * coefs.task, meta=0.0, log_term=0.0)
        self.actor_tx, self.critic_tx = td3bc.optimizers(td3)
        inv_n = 1.0 / n

        def critic_grad(post, prior, a_targ, c_targ, batch, raw_key):
            def f(post, prior):
                total, aux = pb.critic_objective(
                    post,
                    prior,
                    a_targ,
                    c_targ,
                    batch,
                    passthrough_key(raw_key),
                    0.0,
                    td3,
                    cfg,
                    task_coefs,
                    max_action,
                    learn_prior=False,
                )
                return inv_n * total, aux

            (_, aux), grads = jax.value_and_grad(f, argnums=(0, 1), has_aux=True)(post, prior)
            return grads, aux

        def actor_grad(post, prior, critic_post, batch, raw_key):
            def f(post, prior):
                total, aux = pb.actor_objective(
                    post,
                    prior,
                    critic_post,
                    batch,
                    passthrough_key(raw_key),
                    0.0,
                    td3,
                    cfg,
                    task_coefs,
                    max_action,
                    learn_prior=False,
                )
                return inv_n * total, aux

            (_, aux), grads = jax.value_and_grad(f, argnums=(0, 1), has_aux=True)(post, prior)
            return grads, aux

        def meta_grad(prior, beta):
            return jax.grad(
                lambda p: (
                    beta * coefs.meta * (kl_hyper(p.mean, p.log_var, cfg.kappa_prior, cfg.kappa_post) + coefs.log_term)
                )
            )(prior)

        def adam(tx):
            def update(grads, opt_state, params):
                updates, opt_state = tx.update(grads, opt_state, params)
                return optax.apply_updates(params, updates), opt_state

            return jax.jit(update)

        def cycle_inputs(key, data):
            # make_step_fn's key splits and batches (mirrored; the check fails if they drift), handed
            # out task by task: critic step j samples its batch with k_batch and passes k_loss to the
            # objective, which gives task i split(k_loss, n)[i]; the actor step uses the last batch.
            key, k_critic, k_actor = jax.random.split(key, 3)
            batches, critic_keys, loss_keys = [], [], []
            for k in jax.random.split(k_critic, self.pf):
                k_batch, k_loss = jax.random.split(k)
                b = td3bc.sample_batch(data, k_batch, td3.batch_size)
                batches.append([_take(b, i) for i in range(n)])
                critic_keys.append(list(jax.random.split(k_loss, n)))
                loss_keys.append(k_loss)
            actor_keys = list(jax.random.split(k_actor, n))
            return key, batches, critic_keys, actor_keys, loss_keys

        self.critic_grad, self.actor_grad = jax.jit(critic_grad), jax.jit(actor_grad)
        self.meta_grad = jax.jit(meta_grad)
        self.critic_adam, self.actor_adam = adam(self.critic_tx), adam(self.actor_tx)
        self.add = jax.jit(lambda a, b: jax.tree.map(jnp.add, a, b))
        self.soft = jax.jit(lambda t, o: jax.tree.map(lambda x, y: (1 - td3.tau) * x + td3.tau * y, t, o))
        self.cycle_inputs = jax.jit(cycle_inputs)

    # state conversion ---------------------------------------------------------------------
    def from_state(self, s: pb.AgentState) -> dict:
        n = self.n
        return {
            "actor_post": [_take(s.actor_post, i) for i in range(n)],
            "actor_prior": s.actor_prior,
            "actor_target": [_take(s.actor_target, i) for i in range(n)],
            "critic_post": [_take(s.critic_post, i) for i in range(n)],
            "critic_prior": s.critic_prior,
            "critic_target": [_take(s.critic_target, i) for i in range(n)],
            "actor_opt": [_split_opt(s.actor_opt, i) for i in range(n)],
            "actor_prior_opt": _split_opt(s.actor_opt, None),
            "critic_opt": [_split_opt(s.critic_opt, i) for i in range(n)],
            "critic_prior_opt": _split_opt(s.critic_opt, None),
            "step": int(s.step),
            "key": s.key,
        }

    def to_state(self, L: dict) -> pb.AgentState:
        return pb.AgentState(
            L["actor_prior"],
            _cat(L["actor_post"]),
            _cat(L["actor_target"]),
            L["critic_prior"],
            _cat(L["critic_post"]),
            _cat(L["critic_target"]),
            _join_opt(L["actor_opt"], L["actor_prior_opt"]),
            _join_opt(L["critic_opt"], L["critic_prior_opt"]),
            jnp.asarray(L["step"], jnp.int32),
            L["key"],
        )

    # one TD3 cycle = policy_freq meta-steps --------------------------------------------------
    def cycle(self, L: dict, data: td3bc.TaskArrays, record: dict | None = None) -> dict:
        with _threefry_mode(self.threefry_partitionable):
            return self._cycle(L, data, record)

    def _cycle(self, L: dict, data: td3bc.TaskArrays, record: dict | None) -> dict:
        n, cfg = self.n, self.cfg
        beta = jnp.float32(0.5 ** sum(L["step"] >= s for s in cfg.meta_schedule))
        L = dict(
            L,
            actor_post=list(L["actor_post"]),
            critic_post=list(L["critic_post"]),
            actor_target=list(L["actor_target"]),
            critic_target=list(L["critic_target"]),
            actor_opt=list(L["actor_opt"]),
            critic_opt=list(L["critic_opt"]),
        )
        L["key"], batches, critic_keys, actor_keys, _ = self.cycle_inputs(L["key"], data)
        for j in range(self.pf):
            prior_grad = self.meta_grad(L["critic_prior"], beta)
            post_grads = []
            for i in range(n):
                (g_post, g_prior), _ = self.critic_grad(
                    L["critic_post"][i],
                    L["critic_prior"],
                    L["actor_target"][i],
                    L["critic_target"][i],
                    batches[j][i],
                    critic_keys[j][i],
                )
                prior_grad = self.add(prior_grad, g_prior)
                L["critic_post"][i], L["critic_opt"][i] = self.critic_adam(
                    g_post, L["critic_opt"][i], L["critic_post"][i]
                )
                post_grads.append(g_post)
            L["critic_prior"], L["critic_prior_opt"] = self.critic_adam(
                prior_grad, L["critic_prior_opt"], L["critic_prior"]
            )
            if record is not None and j == 0:
                record["critic_grads"] = (_cat(post_grads), prior_grad)
        prior_grad = self.meta_grad(L["actor_prior"], beta)
        for i in range(n):
            (g_post, g_prior), _ = self.actor_grad(
                L["actor_post"][i], L["actor_prior"], L["critic_post"][i], batches[-1][i], actor_keys[i]
            )
            prior_grad = self.add(prior_grad, g_prior)
            L["actor_post"][i], L["actor_opt"][i] = self.actor_adam(g_post, L["actor_opt"][i], L["actor_post"][i])
        L["actor_prior"], L["actor_prior_opt"] = self.actor_adam(prior_grad, L["actor_prior_opt"], L["actor_prior"])
        for i in range(n):
            L["actor_target"][i] = self.soft(L["actor_target"][i], L["actor_post"][i].mean)
            L["critic_target"][i] = self.soft(L["critic_target"][i], L["critic_post"][i].mean)
        L["step"] += self.pf
        return L

    def run(self, L: dict, data, steps: int) -> dict:
        for _ in range(steps // self.pf):
            L = self.cycle(L, data)
        return L


# --------------------------------------------------------------------------------------------
# helpers


def synthetic_data(key, n: int, m: int) -> td3bc.TaskArrays:
    ko, ka, kr, kn, kd = jax.random.split(key, 5)
    return td3bc.TaskArrays(
        obs=jax.random.normal(ko, (n, m, OBS_DIM)),
        action=jnp.clip(jax.random.normal(ka, (n, m, ACT_DIM)), -MAX_ACTION, MAX_ACTION),
        reward=jax.random.normal(kr, (n, m)),
        next_obs=jax.random.normal(kn, (n, m, OBS_DIM)),
        done=(jax.random.uniform(kd, (n, m)) < 0.01).astype(jnp.float32),
        size=jnp.full((n,), m, jnp.int32),
    )


def _block(tree):
    jax.block_until_ready(jax.tree.leaves(tree))


def _max_diff(a, b) -> tuple[float, float]:
    """Max absolute difference and max |b| over the leaves of two pytrees."""
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb) and all(x.shape == y.shape for x, y in zip(la, lb))
    diff = max(float(jnp.max(jnp.abs(x.astype(jnp.float32) - y.astype(jnp.float32)))) for x, y in zip(la, lb))
    return diff, max(float(jnp.max(jnp.abs(y.astype(jnp.float32)))) for y in lb)


def check_loop_matches_compiled(tol: float = 1e-5) -> dict:
    """One TD3 cycle (2 meta-steps) from a trained state: the loop vs ``make_train_fn``, on a small size.

    Compares the first critic step's gradients (loop: per-task gradients, prior's accumulated; against
    ``jax.grad`` of the full objective), and after the cycle all parameters, targets and Adam states.
    The loop first runs under JAX's global threefry mode, then, if that does not match, under the other
    one (in case ``make_train_fn`` sets its own); the mode that matches is used for the timed loop.
    """
    td3, cfg = TD3BCConfig(hidden=(32, 32), batch_size=16), pb.PBOMACConfig()
    n, m = 3, 50
    data = synthetic_data(jax.random.PRNGKey(1, impl="threefry2x32"), n, m)
    state = pb.init_state(jax.random.PRNGKey(0, impl="threefry2x32"), td3, cfg, n, OBS_DIM, ACT_DIM)
    train = pb.make_train_fn(td3, cfg, n, m, MAX_ACTION, steps_per_call=td3.policy_freq)
    for _ in range(3):  # train a little: Adam moments != 0, targets != posteriors
        state, _ = train(state, data)
    ref, _ = train(state, data)

    def attempt(partitionable):
        loop = LoopTrainer(td3, cfg, n, m, MAX_ACTION, threefry_partitionable=partitionable)
        L0 = loop.from_state(state)
        assert _max_diff(loop.to_state(L0), state)[0] == 0.0, "state conversion is not lossless"
        record = {}
        got = loop.to_state(loop.cycle(L0, data, record))
        with _threefry_mode(partitionable):
            _, batches, _, _, loss_keys = loop.cycle_inputs(state.key, data)
            beta = pb.meta_factor(state.step, cfg.meta_schedule)
            full_grads = jax.jit(
                jax.grad(
                    lambda post, prior, batch, key: pb.critic_objective(
                        post,
                        prior,
                        state.actor_target,
                        state.critic_target,
                        batch,
                        key,
                        beta,
                        td3,
                        cfg,
                        pb.complexity_coefs(cfg, n, m),
                        MAX_ACTION,
                        True,
                    )[0],
                    argnums=(0, 1),
                )
            )(state.critic_post, state.critic_prior, _cat(batches[0]), loss_keys[0])
        report, failures = {}, []
        for name, a, b in [
            ("critic_grads", record["critic_grads"], full_grads),
            ("actor_post", got.actor_post, ref.actor_post),
            ("actor_prior", got.actor_prior, ref.actor_prior),
            ("critic_post", got.critic_post, ref.critic_post),
            ("critic_prior", got.critic_prior, ref.critic_prior),
            ("actor_target", got.actor_target, ref.actor_target),
            ("critic_target", got.critic_target, ref.critic_target),
            ("actor_opt", got.actor_opt, ref.actor_opt),
            ("critic_opt", got.critic_opt, ref.critic_opt),
        ]:
            diff, scale = _max_diff(a, b)
            report[name] = diff
            if diff > tol * max(1.0, scale):
                failures.append(f"{name}: max |diff| = {diff:.3g} > {tol * max(1.0, scale):.3g}")
        if int(got.step) != int(ref.step) or not bool(jnp.all(got.key == ref.key)):
            failures.append("step counter or carried key")
        return report, failures

    default = bool(jax.config.jax_threefry_partitionable)
    report, failures = attempt(None)
    mode = None
    if failures:
        other, other_failures = attempt(not default)
        if other_failures:
            raise AssertionError(
                "the loop and the compiled step differ (make_step_fn's key schedule or losses "
                "changed?): " + "; ".join(failures)
            )
        report, mode = other, not default
    return {
        "max_abs_diff": report,
        "tol": tol,
        "threefry_partitionable": default if mode is None else mode,
        "loop_threefry_mode": "global" if mode is None else mode,
        "size": {"n": n, "m": m, "hidden": list(td3.hidden), "batch_size": td3.batch_size},
    }


def matmul_gflops(size: int = 1024, reps: int = 20) -> float:
    a = jax.random.normal(jax.random.PRNGKey(0), (size, size), jnp.float32)
    b = jax.random.normal(jax.random.PRNGKey(1), (size, size), jnp.float32)
    f = jax.jit(lambda a, b: a @ b)
    f(a, b).block_until_ready()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        f(a, b).block_until_ready()
        times.append(time.perf_counter() - t)
    return 2 * size**3 / statistics.median(times) / 1e9


def _even(x: float, lo: int = 2, hi: int = 256) -> int:
    return int(min(hi, max(lo, 2 * round(x / 2))))


def bench_size(name: str, hidden, target_s: float, reps: int, log, loop_threefry=None) -> dict:
    """Interleaved reps of one compiled call (K meta-steps) and ``loop_steps`` loop meta-steps, each
    sized to take about ``target_s`` seconds (K from the FLOP count at ~30 GFLOP/s, fixed before
    compiling; ``loop_steps`` from a timed warm loop cycle)."""
    td3, cfg = TD3BCConfig(hidden=tuple(hidden), batch_size=BATCH), pb.PBOMACConfig()
    n, m = N_TASKS, M_PER_TASK
    flops = flop_per_step(td3.hidden, n, BATCH, OBS_DIM, ACT_DIM, td3.policy_freq)
    K = _even(target_s * 30.0 / flops["gflop_per_step"], lo=4)
    data = synthetic_data(jax.random.PRNGKey(1, impl="threefry2x32"), n, m)
    state0 = pb.init_state(jax.random.PRNGKey(0, impl="threefry2x32"), td3, cfg, n, OBS_DIM, ACT_DIM)

    train = pb.make_train_fn(td3, cfg, n, m, MAX_ACTION, steps_per_call=K)
    t = time.perf_counter()
    state, _ = train(state0, data)  # compiles (called as training calls it) + one execution
    _block(state)
    compile_s = time.perf_counter() - t
    state, _ = train(state, data)
    _block(state)

    loop = LoopTrainer(td3, cfg, n, m, MAX_ACTION, threefry_partitionable=loop_threefry)
    t = time.perf_counter()
    L = loop.run(loop.from_state(state0), data, td3.policy_freq)  # compiles the per-task functions
    _block(L)
    loop_warmup_s = time.perf_counter() - t
    t = time.perf_counter()
    L = loop.run(L, data, td3.policy_freq)
    _block(L)
    loop_steps = _even(target_s * td3.policy_freq / (time.perf_counter() - t))

    comp_rates, loop_rates = [], []
    for r in range(reps):
        t = time.perf_counter()
        state, _ = train(state, data)
        _block(state)
        comp_rates.append(K / (time.perf_counter() - t))
        t = time.perf_counter()
        L = loop.run(L, data, loop_steps)
        _block(L)
        loop_rates.append(loop_steps / (time.perf_counter() - t))
        log(f"  {name} rep {r + 1}/{reps}: compiled {comp_rates[-1]:.2f} steps/s, loop {loop_rates[-1]:.2f} steps/s")

    compiled = statistics.median(comp_rates)
    return {
        "name": name,
        "hidden": list(td3.hidden),
        "n_tasks": n,
        "batch_size": BATCH,
        "m": m,
        "obs_dim": OBS_DIM,
        "act_dim": ACT_DIM,
        "compiled_steps_per_s": compiled,
        "loop_steps_per_s": statistics.median(loop_rates),
        "ratio": statistics.median(c / loop for c, loop in zip(comp_rates, loop_rates)),
        "gflop_per_step": flops["gflop_per_step"],
        "achieved_gflops": flops["gflop_per_step"] * compiled,
        # best rep of each (least disturbed by other jobs on a shared machine)
        "compiled_steps_per_s_best": max(comp_rates),
        "loop_steps_per_s_best": max(loop_rates),
        "ratio_best": max(comp_rates) / max(loop_rates),
        "gflop_critic_step": flops["gflop_critic_step"],
        "gflop_actor_step": flops["gflop_actor_step"],
        "steps_per_call": K,
        "loop_steps_per_rep": loop_steps,
        "reps": reps,
        "compiled_reps_steps_per_s": comp_rates,
        "loop_reps_steps_per_s": loop_rates,
        "compile_and_first_call_s": compile_s,
        "loop_warmup_s": loop_warmup_s,
    }


# --------------------------------------------------------------------------------------------
# side by side: the authors' code, and the peak memory of a real run


def default_authors_bench() -> Path:
    """The shared harness: ``$PBOMAC_AUTHORS_BENCH``, else ``../shared/tools/authors-bench`` beside
    the repository."""
    env = os.environ.get("PBOMAC_AUTHORS_BENCH")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "tools" / "authors-bench"


# A child forked from this (large) process would report this process's peak as its own
# (``ru_maxrss`` survives fork and exec on Linux), so children run under a small wrapper process
# that reports its own child's peak: a fresh interpreter's few MB, not ours.
_MEASURED = (
    "import resource, subprocess, sys; r = subprocess.run(sys.argv[1:]); "
    "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr); sys.exit(r.returncode)"
)


def run_measured(cmd: list[str]) -> tuple[str, float]:
    """Run ``cmd`` under the wrapper: ``(its stdout, its peak resident memory in MB)``."""
    out = subprocess.run([sys.executable, "-c", _MEASURED, *cmd], capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{out.stderr[-2000:]}")
    return out.stdout, int(out.stderr.strip().splitlines()[-1]) / 1024  # KiB on Linux


def authors_python(bench: Path, log) -> str:
    """The harness venv's python, built by its ``setup.sh`` when missing (CPU torch from the registry)."""
    venv = Path(os.environ.get("AUTHORS_BENCH_VENV", Path.home() / ".cache" / "authors-bench-venv"))
    if not (bench / "time_authors.py").is_file():
        raise SystemExit(f"--authors: no harness at {bench} (set PBOMAC_AUTHORS_BENCH to its folder)")
    if not (venv / "bin" / "python").exists() or not (venv / "authors-bench-freeze.txt").exists():
        log(f"building the authors' bench venv with {bench / 'setup.sh'} (first use)")
        subprocess.run(["bash", str(bench / "setup.sh")], check=True, stdout=sys.stderr)
    return str(venv / "bin" / "python")


def time_authors(python: str, bench: Path, hidden, iters: int, warmup: int, log) -> dict:
    """Meta-steps/s of the authors' code at ``hidden``, with 1 and with 2 torch threads (their config:
    10 tasks, batch 256); ``steps_per_s`` is the faster."""
    runs = {}
    for threads in (1, 2):
        stdout, peak = run_measured(
            [python, str(bench / "time_authors.py"), "--hidden", ",".join(map(str, hidden))]
            + ["--threads", str(threads), "--iters", str(iters), "--warmup", str(warmup)]
        )
        runs[threads] = {**json.loads(stdout.strip().splitlines()[-1]), "peak_rss_mb": peak}
        log(f"  authors {tuple(hidden)} {threads} thread(s): {runs[threads]['steps_per_s']:.2f} steps/s")
    best = max(runs.values(), key=lambda r: r["steps_per_s"])
    return {
        "steps_per_s": best["steps_per_s"],
        "threads": best["threads"],
        "peak_rss_mb": max(r["peak_rss_mb"] for r in runs.values()),
        "runs": list(runs.values()),
    }


def train_peak_rss_mb(hidden, steps: int, log) -> float:
    """Peak resident memory (MB) of ``pbomac train`` on Point-Robot-Wind at ``hidden`` for ``steps``
    meta-steps, in a child process under :func:`run_measured`."""
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, "-m", "pbomac.cli", "train", "--env", "point-robot-wind", "--out", out]
        cmd += ["--hidden", ",".join(map(str, hidden)), "--steps", str(steps), "--eval-every", str(steps)]
        _, peak = run_measured(cmd + ["--no-progress"])
    log(f"  pbomac train {tuple(hidden)} {steps} steps: peak RSS {peak:.0f} MB")
    return peak


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _default_cache_dir() -> str:
    return os.path.join(os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "pbomac", "jax")


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="JSON file to write")
    p.add_argument("--quick", action="store_true", help="smoke test: fewer steps and repetitions")
    p.add_argument(
        "--cache-dir",
        default=os.environ.get("PBOMAC_JAX_CACHE", _default_cache_dir()),
        help="JAX persistent compilation cache (compile time is excluded from the rates anyway; "
        "the cache only makes repeated runs start faster); default $PBOMAC_JAX_CACHE or the "
        "CLI's %(default)s",
    )
    p.add_argument(
        "--no-cache",
        action="store_true",
        help="do not use the persistent compilation cache (also: PBOMAC_NO_COMPILE_CACHE=1)",
    )
    p.add_argument(
        "--authors",
        nargs="?",
        const=str(default_authors_bench()),
        default=None,
        metavar="HARNESS",
        help="also time the authors' PyTorch code at each size (the shared harness folder; default %(const)s)",
    )
    p.add_argument(
        "--memory", action="store_true", help="peak resident memory of `pbomac train` at each size (child process)"
    )
    args = p.parse_args(argv)
    args.no_cache = args.no_cache or bool(os.environ.get("PBOMAC_NO_COMPILE_CACHE"))
    if not args.no_cache:
        jax.config.update("jax_compilation_cache_dir", args.cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    check = check_loop_matches_compiled()
    log(f"check: loop == compiled step (max |diff| {max(check['max_abs_diff'].values()):.2g})")
    # (name, hidden, seconds per timed call, reps)
    plan = [("cpu_default", TD3BCConfig().hidden, 1.5, 6), ("paper", PAPER_HIDDEN, 2.0, 5)]
    if args.quick:
        plan = [(nm, h, 0.3, 1) for nm, h, *_ in plan]
    gflops_mm = [matmul_gflops(reps=5 if args.quick else 20)]
    sizes = []
    for name, hidden, target_s, reps in plan:
        sizes.append(
            bench_size(
                name,
                hidden,
                target_s,
                reps,
                log,
                loop_threefry=None if check["loop_threefry_mode"] == "global" else check["loop_threefry_mode"],
            )
        )
        gflops_mm.append(matmul_gflops(reps=5 if args.quick else 20))
    if args.authors:
        bench = Path(args.authors)
        python = authors_python(bench, log)
        for size in sizes:
            iters, warmup = (20, 4) if args.quick else ((200, 20) if len(size["hidden"]) > 2 else (600, 40))
            a = time_authors(python, bench, size["hidden"], iters, warmup, log)
            size.update(
                authors_steps_per_s=a["steps_per_s"],
                vs_authors=size["compiled_steps_per_s"] / a["steps_per_s"],
                authors_peak_rss_mb=a["peak_rss_mb"],
                authors=a,
            )
    if args.memory:
        for size in sizes:
            size["train_peak_rss_mb"] = train_peak_rss_mb(size["hidden"], 20 if args.quick else 250, log)

    dev = jax.devices()[0]
    result = {
        "benchmark": "pbomac meta-training throughput (meta-steps/s)",
        "quick": args.quick,
        "timestamp": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "jax_version": jax.__version__,
        "backend": jax.default_backend(),
        "device_kind": dev.device_kind,
        "cpu_model": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "prng_impl": str(jax.config.jax_default_prng_impl),
        "threefry_partitionable": bool(jax.config.jax_threefry_partitionable),
        "compilation_cache": None if args.no_cache else args.cache_dir,
        "matmul_gflops": statistics.median(gflops_mm),
        "matmul_gflops_samples": gflops_mm,
        "matmul_shape": [1024, 1024, 1024],
        "methods": {
            "compiled": "make_train_fn(td3, cfg, n, m, max_action=1.0, steps_per_call=K): one jitted "
            "lax.scan call of K meta-steps, all tasks vmapped",
            "loop": "per meta-step a Python loop over tasks of jitted per-task gradient functions "
            "(critic_objective/actor_objective on one-task slices), prior gradient "
            "accumulated over tasks + meta-complexity gradient, optax Adam per posterior "
            "and for the prior, per-task soft target updates",
        },
        "correctness_check": check,
        "benchmark_peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "sizes": sizes,
        "wall_s": time.perf_counter() - t0,
    }
    write_json(args.out, result)

    print(
        f"\ndevice {dev.device_kind} ({result['cpu_model']}, {os.cpu_count()} cores), jax {jax.__version__}, "
        f"f32 matmul 1024^3: {result['matmul_gflops']:.1f} GFLOP/s"
    )
    hdr = (
        f"{'size':<12} {'hidden':<16} {'compiled/s':>10} {'loop/s':>8} {'ratio':>6} {'GFLOP/step':>10} "
        f"{'GFLOP/s':>8} {'%matmul':>7} {'authors/s':>9} {'vs auth':>7} {'RSS MB':>6} {'auth MB':>7}"
    )
    print(hdr)
    print("-" * len(hdr))

    def cell(s, key, fmt):
        return format(s[key], fmt) if key in s else "-"

    for s in sizes:
        print(
            f"{s['name']:<12} {str(tuple(s['hidden'])):<16} {s['compiled_steps_per_s']:>10.2f} "
            f"{s['loop_steps_per_s']:>8.2f} {s['ratio']:>6.2f} {s['gflop_per_step']:>10.2f} "
            f"{s['achieved_gflops']:>8.1f} {100 * s['achieved_gflops'] / result['matmul_gflops']:>6.0f}% "
            f"{cell(s, 'authors_steps_per_s', '.2f'):>9} {cell(s, 'vs_authors', '.1f'):>7} "
            f"{cell(s, 'train_peak_rss_mb', '.0f'):>6} {cell(s, 'authors_peak_rss_mb', '.0f'):>7}"
        )
    print(f"wrote {args.out} ({result['wall_s']:.0f} s)")
    return result


if __name__ == "__main__":
    main()
