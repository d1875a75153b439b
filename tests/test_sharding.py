"""Tasks split over devices (pbomac.sharding): the same numbers as on one device.

The device count is fixed when JAX starts, so each check runs in a child process that asks for
two CPU devices (as the CLI does on a two-core machine)."""

import json
import subprocess
import sys
import textwrap

import numpy as np


def _child(code: str, devices: int = 2) -> dict:
    script = f"import jax\njax.config.update('jax_num_cpu_devices', {devices})\n" + textwrap.dedent(code)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_configure_cpu_devices_takes_effect_only_before_jax_starts():
    out = _child(
        """
        import json, jax, jax.numpy as jnp
        from pbomac.sharding import configure_cpu_devices, task_mesh
        jnp.zeros(1).block_until_ready()
        late = configure_cpu_devices(3)
        print(json.dumps({"late": late, "devices": len(jax.devices()),
                          "mesh10": task_mesh(10).devices.size, "mesh3": task_mesh(3)}))
        """
    )
    # too late once a computation ran; 10 tasks split over both devices, 3 cannot be split evenly
    assert out == {"late": False, "devices": 2, "mesh10": 2, "mesh3": None}


def test_sac_agents_padded_and_split_over_two_devices_update_as_on_one():
    out = _child(
        """
        import json, jax, numpy as np
        from pbomac.data import sac
        from pbomac.data.sac_experts import _Replay, _Spread
        cfg = sac.SACConfig(hidden=(32, 32), batch_size=32, updates_per_call=10)
        state = sac.init(jax.random.PRNGKey(0), 3, 4, 2, cfg)
        replay = _Replay(3, 100, 4, 2)
        rng = np.random.default_rng(0)
        replay.add(obs=rng.normal(size=(3, 100, 4)), action=rng.uniform(-1, 1, (3, 100, 2)),
                   reward=rng.normal(size=(3, 100)), next_obs=rng.normal(size=(3, 100, 4)),
                   done=np.zeros((3, 100)))
        spread = _Spread.over_devices(3, cfg.hidden)
        wide = _Spread.over_devices(3, (256, 256))  # XLA already spreads its GEMMs over the cores
        one, two = np.random.default_rng(1), np.random.default_rng(1)
        single, _ = sac.update(state, replay.sample(one, 10, 32), jax.random.PRNGKey(2))
        placed = spread.place(state)
        split, _ = sac.update(placed, replay.sample(two, 10, 32, spread.n_padded), jax.random.PRNGKey(2))
        split = spread.gather(split)
        diff = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
                   for a, b in zip(jax.tree.leaves(single), jax.tree.leaves(split)))
        print(json.dumps({"padded": spread.n_padded, "devices": spread.devices, "wide": wide.devices,
                          "placed_on": len(jax.tree.leaves(placed)[0].sharding.device_set),
                          "real_tasks": int(split.step.shape[0]), "max_diff": diff}))
        """
    )
    assert out["padded"] == 4 and out["devices"] == 2 and out["placed_on"] == 2 and out["real_tasks"] == 3
    assert out["wide"] == 1
    assert out["max_diff"] < 1e-5


def test_a_collection_split_over_two_devices_gives_the_one_device_dataset(tmp_path):
    devices = 2
    code = """
        import json, sys, numpy as np
        from pbomac.data import sac
        from pbomac.data.collect import collect
        from pbomac.envs import get_family
        family = get_family("point-robot-wind")
        cfg = sac.SACConfig(hidden=(32, 32), batch_size=32, updates_per_call=10)
        data, report = collect(family, sys.argv[1], env_steps=120, warmup_steps=40, n_trajectories=2,
                               tasks=[0, 1, 2], config=cfg, progress=False)
        np.save(sys.argv[1] + "/actions.npy", np.stack([data.tasks[k].action for k in (0, 1, 2)]))
        print(json.dumps({"devices": report["devices"], "steps": report["gradient_steps_per_task"]}))
        """
    runs = {}
    for n in (1, devices):
        folder = tmp_path / f"d{n}"
        script = f"import jax\njax.config.update('jax_num_cpu_devices', {n})\n" + textwrap.dedent(code)
        proc = subprocess.run([sys.executable, "-c", script, str(folder)], capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr[-3000:]
        runs[n] = json.loads(proc.stdout.strip().splitlines()[-1])
    assert runs[1]["devices"] == 1 and runs[devices]["devices"] == devices
    assert runs[1]["steps"] == runs[devices]["steps"] == 80  # 80 gradient steps after the 40-step warm-up

    one, split = np.load(tmp_path / "d1" / "actions.npy"), np.load(tmp_path / f"d{devices}" / "actions.npy")
    # the recorded experts act alike: the same keys and batches, weights equal to float rounding
    np.testing.assert_allclose(split, one, atol=1e-4)


def test_splitting_device_arrays_compiles_no_program():
    """Arrays on one device go to the mesh through the host (a plain copy); handing them to
    ``jax.device_put`` as they are compiled a small program per leaf (0.67 s for a (64, 64) state)."""
    out = _child(
        """
        import json, jax, jax.numpy as jnp, numpy as np
        from pbomac.sharding import shard_tasks
        tree = {"w": jnp.arange(24.0).reshape(4, 6) * 1.5, "b": jnp.ones(3) - 0.25, "n": 7,
                "key": jax.random.key(1), "host": np.arange(4.0)}
        jax.block_until_ready(tree)
        compiles = []
        def listener(event, duration, **kw):
            if event == "/jax/core/compile/backend_compile_duration":
                compiles.append(event)
        jax.monitoring.register_event_duration_secs_listener(listener)
        split = shard_tasks(tree, 4)
        jax.block_until_ready(split)
        n_compiles = len(compiles)
        devices = {k: len(v.sharding.device_set) for k, v in split.items() if hasattr(v, "sharding")}
        same = all(np.array_equal(np.asarray(split[k]), np.asarray(tree[k])) for k in ("w", "b", "host"))
        key_same = bool((jax.random.key_data(split["key"]) == jax.random.key_data(tree["key"])).all())
        print(json.dumps({"compiles": n_compiles, "devices": devices, "same": same, "key_same": key_same,
                          "n": split["n"]}))
        """
    )
    assert out["compiles"] == 0
    assert out["devices"] == {"w": 2, "b": 2, "key": 2, "host": 2}
    assert out["same"] and out["key_same"] and out["n"] == 7
