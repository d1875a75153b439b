"""The per-task reference loop of the PBOMAC meta-step, and the check that the compiled step equals it.

The compiled update (:func:`pbomac.algos.pbomac.make_train_fn`) runs all tasks at once: posteriors
stacked on a task axis, losses vmapped, one ``lax.scan``. :class:`LoopTrainer` is the same computation
written the way the authors' PyTorch code works: every meta-step a Python loop over the tasks, each
calling a jitted per-task gradient function (``critic_objective`` / ``actor_objective`` on a one-task
slice, the task-complexity coefficient rescaled so that its gradient is exactly the full objective's),
the prior's gradient accumulated over tasks plus the meta-complexity term's, optax Adam for each
posterior and for the prior, soft target updates task by task.

:func:`check_loop_matches_compiled` runs one TD3 cycle of both from a trained state and compares
gradients, parameters, targets and Adam states to a tolerance (1e-5; in practice ~1e-7): the loop
replays the compiled step's key splits and batches, and a pass-through PRNG implementation (threefry
underneath) makes the one-task ``critic_objective`` draw the very noise of the vmapped one. Used by
``benchmarks/throughput.py`` (before timing) and by ``tests/test_step_reference.py``.
"""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path

import jax
import jax.extend.random as jxr
import jax.numpy as jnp
import optax

from pbomac.algos import pbomac as pb
from pbomac.algos import td3bc
from pbomac.algos.td3bc import TD3BCConfig
from pbomac.bounds.pac_bayes import kl_hyper

sys.path.insert(0, str(Path(__file__).resolve().parent))  # measure.py, also when imported from tests/
from measure import random_tasks  # noqa: E402

OBS_DIM, ACT_DIM = 2, 2
MAX_ACTION = 1.0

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
    a :class:`~pbomac.algos.pbomac.Hierarchy`: Adam moments are split, step counters shared."""
    out = []
    for s in opt_state:
        if hasattr(s, "mu") and hasattr(s, "nu"):
            pick = (lambda t: t.prior) if i is None else (lambda t: _take(t.post, i))
            s = s._replace(mu=pick(s.mu), nu=pick(s.nu))
        out.append(s)
    return tuple(out)


def _join_opt(task_states, prior_state):
    out = []
    for k, s in enumerate(prior_state):
        if hasattr(s, "mu") and hasattr(s, "nu"):
            s = s._replace(
                mu=pb.Hierarchy(post=_cat([t[k].mu for t in task_states]), prior=s.mu),
                nu=pb.Hierarchy(post=_cat([t[k].nu for t in task_states]), prior=s.nu),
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

        def task_grad(objective):
            """Gradients (posterior, prior) of task i's share of ``J``: ``objective(post, prior,
            *inputs, key, beta=0, ...) / n`` for a one-task slice, the key passed through."""

            def grad(post, prior, raw_key, **inputs):
                def f(post, prior):
                    total, aux = objective(
                        pb.Hierarchy(post=post, prior=prior),
                        key=passthrough_key(raw_key),
                        beta=0.0,
                        td3=td3,
                        cfg=cfg,
                        coefs=task_coefs,
                        max_action=max_action,
                        learn_prior=False,
                        **inputs,
                    )
                    return inv_n * total, aux

                (_, aux), grads = jax.value_and_grad(f, argnums=(0, 1), has_aux=True)(post, prior)
                return grads, aux

            return grad

        # critic: (post, prior, key, actor_target=, critic_target=, batch=); actor: (..., critic_post=, batch=)
        critic_grad, actor_grad = task_grad(pb.critic_objective), task_grad(pb.actor_objective)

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
    def from_state(self, s: td3bc.TD3State) -> dict:
        n = self.n
        return {
            "actor_post": [_take(s.actor.post, i) for i in range(n)],
            "actor_prior": s.actor.prior,
            "actor_target": [_take(s.actor_target, i) for i in range(n)],
            "critic_post": [_take(s.critic.post, i) for i in range(n)],
            "critic_prior": s.critic.prior,
            "critic_target": [_take(s.critic_target, i) for i in range(n)],
            "actor_opt": [_split_opt(s.actor_opt, i) for i in range(n)],
            "actor_prior_opt": _split_opt(s.actor_opt, None),
            "critic_opt": [_split_opt(s.critic_opt, i) for i in range(n)],
            "critic_prior_opt": _split_opt(s.critic_opt, None),
            "step": int(s.step),
            "key": s.key,
        }

    def to_state(self, L: dict) -> td3bc.TD3State:
        return td3bc.TD3State(
            actor=pb.Hierarchy(post=_cat(L["actor_post"]), prior=L["actor_prior"]),
            critic=pb.Hierarchy(post=_cat(L["critic_post"]), prior=L["critic_prior"]),
            actor_target=_cat(L["actor_target"]),
            critic_target=_cat(L["critic_target"]),
            actor_opt=_join_opt(L["actor_opt"], L["actor_prior_opt"]),
            critic_opt=_join_opt(L["critic_opt"], L["critic_prior_opt"]),
            step=jnp.asarray(L["step"], jnp.int32),
            key=L["key"],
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
                    critic_keys[j][i],
                    actor_target=L["actor_target"][i],
                    critic_target=L["critic_target"][i],
                    batch=batches[j][i],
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
                L["actor_post"][i],
                L["actor_prior"],
                actor_keys[i],
                critic_post=L["critic_post"][i],
                batch=batches[-1][i],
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
    """``n`` random tasks of ``m`` transitions at this file's dimensions (:func:`measure.random_tasks`)."""
    return random_tasks(key, n, m, OBS_DIM, ACT_DIM, MAX_ACTION)


def _max_diff(a, b) -> tuple[float, float]:
    """Max absolute difference and max |b| over the leaves of two pytrees."""
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert len(la) == len(lb) and all(x.shape == y.shape for x, y in zip(la, lb, strict=True))
    diff = max(
        float(jnp.max(jnp.abs(x.astype(jnp.float32) - y.astype(jnp.float32)))) for x, y in zip(la, lb, strict=True)
    )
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
                        pb.Hierarchy(post=post, prior=prior),
                        actor_target=state.actor_target,
                        critic_target=state.critic_target,
                        batch=batch,
                        key=key,
                        beta=beta,
                        td3=td3,
                        cfg=cfg,
                        coefs=pb.complexity_coefs(cfg, n, m),
                        max_action=MAX_ACTION,
                        learn_prior=True,
                    )[0],
                    argnums=(0, 1),
                )
            )(state.critic.post, state.critic.prior, _cat(batches[0]), loss_keys[0])
        report, failures = {}, []
        for name, a, b in [
            ("critic_grads", record["critic_grads"], full_grads),
            ("actor_post", got.actor.post, ref.actor.post),
            ("actor_prior", got.actor.prior, ref.actor.prior),
            ("critic_post", got.critic.post, ref.critic.post),
            ("critic_prior", got.critic.prior, ref.critic.prior),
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
