"""Writes this folder's version-2 checkpoints with the code before issue 31 ("state by name"):

    git worktree add /tmp/before ff60894
    PYTHONPATH=/tmp/before/src python tests/data/checkpoints_v2/make.py

PBOMAC's ``AgentState`` and FOCAL's ``FocalState`` after 4 meta-steps on random tasks, and beside
each (``*_expected.npz``) the data, the policies' actions and the actions after 2 more meta-steps
from the checkpoint: ``tests/test_checkpoint_layouts.py`` loads the checkpoints into today's states
and compares.
"""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from pbomac.algos import focal, td3bc
from pbomac.algos import pbomac as pb
from pbomac.checkpoint import save_checkpoint

HERE = Path(__file__).resolve().parent
TD3 = td3bc.TD3BCConfig(hidden=(4,), batch_size=8)
PB = pb.PBOMACConfig(meta_schedule=(2,))
FOCAL = focal.FocalConfig(latent_dim=2, encoder_hidden=(4,), context_size=4, adapt_context=8)
N, M, OBS, ACT = 2, 16, 2, 2


def tasks():
    rng = np.random.default_rng(0)
    f = lambda *shape: jnp.asarray(rng.standard_normal((N, M, *shape)), jnp.float32)  # noqa: E731
    action = jnp.clip(f(ACT), -1, 1)
    return td3bc.TaskArrays(f(OBS), action, f(1)[..., 0], f(OBS), jnp.zeros((N, M)), jnp.full((N,), M))


def main():
    data = tasks()
    obs = data.obs[:, :5]
    fields = {"obs": data.obs, "action": data.action, "reward": data.reward, "next_obs": data.next_obs}

    train = pb.make_train_fn(TD3, PB, N, M, 1.0, steps_per_call=2)
    state = pb.init_state(jax.random.PRNGKey(0), TD3, PB, N, OBS, ACT)
    for _ in range(2):
        state, _ = train(state, data)
    save_checkpoint(HERE / "pbomac.npz", state, {"step": 4})

    def acts(s):
        post = jax.vmap(lambda p, o: td3bc.actor(p, o, 1.0))(s.actor_post.mean, obs)
        return post, td3bc.actor(s.actor_prior.mean, obs, 1.0)

    later, _ = train(state, data)
    np.savez(HERE / "pbomac_expected.npz", **fields, post=acts(state)[0], prior=acts(state)[1], later=acts(later)[0])

    train = focal.make_train_fn(FOCAL, TD3, N, 1.0, steps_per_call=2)
    state = focal.init_state(jax.random.PRNGKey(0), FOCAL, TD3, OBS, ACT)
    for _ in range(2):
        state, _ = train(state, data)
    save_checkpoint(HERE / "focal.npz", state, {"step": 4})
    encode = focal.make_encode_fn(FOCAL)

    def focal_acts(s):
        z = encode(s, data, jax.random.PRNGKey(1))
        return z, jax.vmap(lambda o, zz: focal.actor_forward(s.actor, o, zz, 1.0))(obs, z)

    later, _ = train(state, data)
    z, a = focal_acts(state)
    np.savez(HERE / "focal_expected.npz", **fields, z=z, actions=a, later=focal_acts(later)[1])


if __name__ == "__main__":
    main()
