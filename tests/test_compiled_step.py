"""The compiled PBOMAC meta-step (``make_train_fn``: tasks stacked and vmapped, one ``lax.scan``)
against a per-task Python reference loop written here from the equations (docs/theory.md §2, §4.2, §5):

- per task ``i`` the TD3+BC critic loss with local-reparameterisation draws of the twin critic
  posterior ``Q_i``, targets ``y = r + gamma (1 - d) min Q_targ(s', a')`` with clipped target-policy
  noise, and the TD3+BC actor loss ``-alpha / mean|Q1| * mean Q1(s, pi(s)) + mean (pi(s) - a)^2``;
- the objective ``(1/n) sum_i loss_i + X*(S)/(c n m) sum_i E_{P~HQ} KL(Q_i||P)
  + beta_t (X*(S)/(c n m) + X*(D)/n) (KL(HQ||HP) + ln 2/delta)``, its gradient per task for
  ``Q_i`` and accumulated over the tasks for the prior;
- Adam (bias-corrected moments, staircase ``lr 0.1^floor(t / decay)``) for each posterior and
  the prior, and the soft target updates task by task.

The reference replays the compiled step's key schedule (which key draws which batch and noise),
so both see the same random numbers and must agree to float32 rounding.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pbomac.algos import pbomac as pb
from pbomac.algos import td3bc
from pbomac.algos.td3bc import TD3BCConfig
from pbomac.nets.gaussian import standard_normal

OBS, ACT, MAX_A = 2, 2, 1.0
N, M_PAD, SIZES, B = 3, 40, (40, 31, 25), 8
# small decay_step and meta_schedule: the lr schedule and beta_t both change within the run;
# independent posteriors: the task-complexity gradients are far from zero from the first step
TD3 = TD3BCConfig(hidden=(16, 16), batch_size=B, decay_step=4, lr=1e-3)
CFG = pb.PBOMACConfig(meta_schedule=(2, 6), posterior_init="independent")
ADAM_B1, ADAM_B2, ADAM_EPS = 0.9, 0.999, 1e-8


@jax.jit
def synthetic_data(key) -> td3bc.TaskArrays:
    """Three tasks of different lengths, padded with NaN (a padded row in a batch shows up)."""
    ko, ka, kr, kn, kd = jax.random.split(key, 5)
    real = np.arange(M_PAD)[None, :] < np.array(SIZES)[:, None]
    pad = lambda x: jnp.where(real.reshape(real.shape + (1,) * (x.ndim - 2)), x, jnp.nan)  # noqa: E731
    return td3bc.TaskArrays(
        obs=pad(jax.random.normal(ko, (N, M_PAD, OBS))),
        action=pad(jnp.clip(jax.random.normal(ka, (N, M_PAD, ACT)), -MAX_A, MAX_A)),
        reward=pad(jax.random.normal(kr, (N, M_PAD))),
        next_obs=pad(jax.random.normal(kn, (N, M_PAD, OBS))),
        done=pad((jax.random.uniform(kd, (N, M_PAD)) < 0.1).astype(jnp.float32)),
        size=jnp.asarray(SIZES, jnp.int32),
    )


# --------------------------------------------------------------------------------------------
# the reference, from the equations


def leaves(tree):
    return jax.tree.leaves(tree)


def take(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def stack(trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def sampled_mlp(mean, log_var, x, key, out_act=None):
    """ReLU MLP through the local reparameterisation trick: per layer
    ``x W + b + eps sqrt(x^2 exp(lW) + exp(lb))``, one key per layer; ``eps`` from the library's
    noise draw ``standard_normal`` (two draws per threefry hash; its distribution: ``test_nets.py``)."""
    keys = jax.random.split(key, len(mean))
    for j, (m, lv, k) in enumerate(zip(mean, log_var, keys, strict=True)):
        mu = x @ m["w"] + m["b"]
        x = mu + jnp.sqrt((x * x) @ jnp.exp(lv["w"]) + jnp.exp(lv["b"])) * standard_normal(k, mu.shape)
        x = jax.nn.relu(x) if j < len(mean) - 1 else x
    return x if out_act is None else out_act(x)


def mean_mlp(mean, x, out_act=None):
    for j, m in enumerate(mean):
        x = x @ m["w"] + m["b"]
        x = jax.nn.relu(x) if j < len(mean) - 1 else x
    return x if out_act is None else out_act(x)


def expected_kl(post, prior, kq):
    """``E_{P~HQ} KL(Q||P)``: ``1/2 sum [lP - lQ - 1 + (e^lQ + (muQ - muP)^2 + kq^2) e^(-lP + kq^2/2)]``."""
    total = 0.0
    for mq, lq, mp, lp in zip(
        leaves(post.mean), leaves(post.log_var), leaves(prior.mean), leaves(prior.log_var), strict=True
    ):
        total += 0.5 * jnp.sum(lp - lq - 1 + (jnp.exp(lq) + (mq - mp) ** 2 + kq**2) * jnp.exp(-lp + kq**2 / 2))
    return total


def kl_hyper(prior, kp, kq):
    """``KL(N(theta, kq^2 I) || N(0, kp^2 I))``, ``theta`` the prior's means and log-variances."""
    theta = leaves(prior.mean) + leaves(prior.log_var)
    d = sum(x.size for x in theta)
    return sum(jnp.sum(x**2) for x in theta) / (2 * kp**2) + d * (kq**2 / (2 * kp**2) + math.log(kp / kq) - 0.5)


def critic_task_loss(post, a_targ, c_targ, batch, key):
    """Task ``i``'s twin-critic TD3 loss on its batch (``post``, targets: task ``i``'s)."""
    obs, action, reward, next_obs, done = batch
    k_noise, k_q = jax.random.split(key)
    c = TD3.noise_clip * MAX_A
    noise = jnp.clip(TD3.policy_noise * MAX_A * jax.random.normal(k_noise, action.shape), -c, c)
    next_a = jnp.clip(MAX_A * mean_mlp(a_targ, next_obs, jnp.tanh) + noise, -MAX_A, MAX_A)
    x_next = jnp.concatenate([next_obs, next_a], -1)
    q_next = [mean_mlp(take(c_targ, t), x_next)[:, 0] for t in range(2)]
    y = jax.lax.stop_gradient(reward + TD3.gamma * (1 - done) * jnp.minimum(*q_next))
    x = jnp.concatenate([obs, action], -1)
    k_twins = jax.random.split(k_q, 2)
    q = [sampled_mlp(take(post.mean, t), take(post.log_var, t), x, k_twins[t])[:, 0] for t in range(2)]
    return jnp.mean((q[0] - y) ** 2) + jnp.mean((q[1] - y) ** 2)


def actor_task_loss(post, critic_mean, batch, key):
    obs, action = batch[0], batch[1]
    pi = MAX_A * sampled_mlp(post.mean, post.log_var, obs, key, jnp.tanh)
    q1 = mean_mlp(take(jax.lax.stop_gradient(critic_mean), 0), jnp.concatenate([obs, pi], -1))[:, 0]
    lam = TD3.alpha / jax.lax.stop_gradient(jnp.mean(jnp.abs(q1)))
    return -lam * jnp.mean(q1) + jnp.mean((pi - action) ** 2)


class Adam:
    """Adam over several parameter groups sharing one step count ``t``: ``mu <- b1 mu + (1 - b1) g``,
    ``nu <- b2 nu + (1 - b2) g^2``, ``p <- p - lr_t mu/(1 - b1^(t+1)) / (sqrt(nu/(1 - b2^(t+1))) + eps)``,
    ``lr_t = lr 0.1^floor(t / decay)``."""

    def __init__(self, groups: dict, decay: int):
        zeros = lambda g: jax.tree.map(jnp.zeros_like, g)  # noqa: E731
        self.mu = {k: zeros(g) for k, g in groups.items()}
        self.nu = {k: zeros(g) for k, g in groups.items()}
        self.t, self.decay = 0, decay

    @staticmethod
    @jax.jit
    def _update(params, grads, mu, nu, lr, c1, c2):
        mu = jax.tree.map(lambda m, g: ADAM_B1 * m + (1 - ADAM_B1) * g, mu, grads)
        nu = jax.tree.map(lambda v, g: ADAM_B2 * v + (1 - ADAM_B2) * g * g, nu, grads)
        return jax.tree.map(lambda p, m, v: p - lr * (m / c1) / (jnp.sqrt(v / c2) + ADAM_EPS), params, mu, nu), mu, nu

    def step(self, params: dict, grads: dict) -> dict:
        lr = TD3.lr * 0.1 ** (self.t // self.decay)
        c1, c2 = 1 - ADAM_B1 ** (self.t + 1), 1 - ADAM_B2 ** (self.t + 1)
        out = {}
        for k in params:
            out[k], self.mu[k], self.nu[k] = self._update(params[k], grads[k], self.mu[k], self.nu[k], lr, c1, c2)
        self.t += 1
        return out


class ReferenceLoop:
    """The authors' structure: per meta-step a Python loop over tasks, one gradient per task."""

    def __init__(self, state: td3bc.TD3State, m: int):
        self.task_coef = CFG.x_star_s / (CFG.lambda_ratio * N * m)
        self.meta_coef = CFG.x_star_s / (CFG.lambda_ratio * N * m) + CFG.x_star_d / N
        self.log_term = math.log(2 / CFG.delta)
        self.p = {
            "actor_prior": state.actor.prior,
            "critic_prior": state.critic.prior,
            **{f"actor_{i}": take(state.actor.post, i) for i in range(N)},
            **{f"critic_{i}": take(state.critic.post, i) for i in range(N)},
        }
        self.targets = {f"actor_{i}": take(state.actor_target, i) for i in range(N)}
        self.targets |= {f"critic_{i}": take(state.critic_target, i) for i in range(N)}
        self.critic_adam = Adam({k: v for k, v in self.p.items() if k.startswith("critic")}, TD3.decay_step)
        self.actor_adam = Adam(
            {k: v for k, v in self.p.items() if k.startswith("actor")}, max(1, TD3.decay_step // TD3.policy_freq)
        )
        self.step, self.key = 0, state.key
        kp, kq = CFG.kappa_prior, CFG.kappa_post

        def task_share(loss_fn):
            # task i's share of J: (1/n) loss_i + task_coef E KL(Q_i||P)
            def f(post, prior, *args):
                loss = loss_fn(post, *args)
                ekl = expected_kl(post, prior, kq)
                return loss / N + self.task_coef * ekl, (loss, ekl)

            return jax.jit(jax.grad(f, argnums=(0, 1), has_aux=True))

        self.critic_grad = task_share(critic_task_loss)
        self.actor_grad = task_share(actor_task_loss)
        self.meta = jax.jit(
            jax.value_and_grad(lambda prior, beta: beta * self.meta_coef * (kl_hyper(prior, kp, kq) + self.log_term))
        )
        self.soft = jax.jit(lambda t, o: jax.tree.map(lambda x, y: (1 - TD3.tau) * x + TD3.tau * y, t, o))

    @staticmethod
    @jax.jit
    def batch(data, key):
        """``batch_size`` rows of each task's real rows: ``min(floor(u size_i), size_i - 1)``, ``u ~ U(0, 1)``."""
        u = jax.random.uniform(key, (N, B))
        out = []
        for i in range(N):
            idx = jnp.minimum((u[i] * SIZES[i]).astype(jnp.int32), SIZES[i] - 1)
            out.append(tuple(x[i][idx] for x in (data.obs, data.action, data.reward, data.next_obs, data.done)))
        return out

    def cycle(self, data) -> dict:
        """``policy_freq`` critic steps, one actor step, the soft target updates."""
        p = self.p
        beta = 0.5 ** sum(self.step >= s for s in CFG.meta_schedule)
        self.key, k_critic, k_actor = jax.random.split(self.key, 3)
        for k in jax.random.split(k_critic, TD3.policy_freq):
            k_batch, k_loss = jax.random.split(k)
            batches, task_keys = self.batch(data, k_batch), jax.random.split(k_loss, N)
            meta, g_prior = self.meta(p["critic_prior"], beta)
            grads, losses, ekls = {}, [], []
            for i in range(N):
                (g_post, g_p), (loss, ekl) = self.critic_grad(
                    p[f"critic_{i}"],
                    p["critic_prior"],
                    self.targets[f"actor_{i}"],
                    self.targets[f"critic_{i}"],
                    batches[i],
                    task_keys[i],
                )
                grads[f"critic_{i}"] = g_post
                g_prior = jax.tree.map(jnp.add, g_prior, g_p)
                losses.append(loss), ekls.append(ekl)
            grads["critic_prior"] = g_prior
            p |= self.critic_adam.step({k: p[k] for k in grads}, grads)
            critic = {
                "critic_loss": np.mean(losses),
                "critic_task_kl_term": self.task_coef * np.sum(ekls),
                "critic_meta_kl_term": meta,
            }
        meta, g_prior = self.meta(p["actor_prior"], beta)
        grads, losses, ekls = {}, [], []
        for i, k in enumerate(jax.random.split(k_actor, N)):
            (g_post, g_p), (loss, ekl) = self.actor_grad(
                p[f"actor_{i}"], p["actor_prior"], p[f"critic_{i}"].mean, batches[i], k
            )
            grads[f"actor_{i}"] = g_post
            g_prior = jax.tree.map(jnp.add, g_prior, g_p)
            losses.append(loss), ekls.append(ekl)
        grads["actor_prior"] = g_prior
        p |= self.actor_adam.step({k: p[k] for k in grads}, grads)
        for name in self.targets:
            self.targets[name] = self.soft(self.targets[name], p[name].mean)
        self.step += TD3.policy_freq
        return {
            **critic,
            "actor_loss": np.mean(losses),
            "actor_task_kl_term": self.task_coef * np.sum(ekls),
            "actor_meta_kl_term": meta,
            "beta": beta,
        }


# --------------------------------------------------------------------------------------------
# the comparison


def assert_close(name, got, want, tol=1e-5):
    got, want = leaves(got), leaves(want)
    assert len(got) == len(want), name
    for a, b in zip(got, want, strict=True):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        assert a.shape == b.shape, name
        scale = max(1.0, float(np.max(np.abs(b))))
        assert np.max(np.abs(a - b)) <= tol * scale, f"{name}: max |diff| {np.max(np.abs(a - b)):.3g}"


def adam_moments(opt_state):
    (adam,) = [s for s in opt_state if hasattr(s, "mu")]
    return adam.mu, adam.nu


def test_compiled_meta_steps_equal_a_per_task_loop():
    data = synthetic_data(jax.random.PRNGKey(1))
    state = jax.jit(pb.init_state, static_argnums=(1, 2, 3, 4, 5))(jax.random.PRNGKey(0), TD3, CFG, N, OBS, ACT)
    m = min(SIZES)
    ref = ReferenceLoop(state, m)
    steps_per_call, calls = 4, 2
    train = pb.make_train_fn(TD3, CFG, N, m, MAX_A, steps_per_call=steps_per_call)
    for call in range(calls):
        state, metrics = train(state, data)
        cycles = [ref.cycle(data) for _ in range(steps_per_call // TD3.policy_freq)]
        assert int(state.step) == ref.step == (call + 1) * steps_per_call
        assert np.array_equal(np.asarray(state.key), np.asarray(ref.key))
        for k in cycles[0]:  # the call's metrics: means over its cycles (critic: each cycle's last step)
            assert float(metrics[k]) == pytest.approx(np.mean([float(c[k]) for c in cycles]), rel=1e-5, abs=1e-6), k
        p = ref.p
        posts = {kind: stack([p[f"{kind}_{i}"] for i in range(N)]) for kind in ("actor", "critic")}
        assert_close("actor.prior", state.actor.prior, p["actor_prior"])
        assert_close("critic.prior", state.critic.prior, p["critic_prior"])
        assert_close("actor.post", state.actor.post, posts["actor"])
        assert_close("critic.post", state.critic.post, posts["critic"])
        for kind in ("actor", "critic"):
            assert_close(
                f"{kind}_target",
                getattr(state, f"{kind}_target"),
                stack([ref.targets[f"{kind}_{i}"] for i in range(N)]),
            )
            adam = getattr(ref, f"{kind}_adam")
            mu, nu = adam_moments(getattr(state, f"{kind}_opt"))
            for name, got, want in (("mu", mu, adam.mu), ("nu", nu, adam.nu)):
                assert_close(f"{kind} Adam {name} (prior)", got.prior, want[f"{kind}_prior"])
                assert_close(
                    f"{kind} Adam {name} (posteriors)", got.post, stack([want[f"{kind}_{i}"] for i in range(N)])
                )
    # the run went through both lr decays and the beta_t halvings, with non-trivial KL terms
    assert ref.critic_adam.t == 8 and ref.actor_adam.t == 4 and cycles[-1]["beta"] == 0.25
    assert float(metrics["critic_task_kl_term"]) > 1e-3 and float(metrics["actor_task_kl_term"]) > 1e-3
