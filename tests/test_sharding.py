"""Sharding the batch over devices: the same members give the same results, and gradients with
respect to the gains they share, on 1 and on 4 host devices (batch sizes that do not divide the
device count are padded and trimmed), and the host device count is only set when the user has
not set XLA_FLAGS and JAX is not yet initialised."""

import json
import os
import subprocess
import sys
import textwrap
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import sharding

DT, N_STEPS, SAVE = 0.02, 60, 20
# Same float64 arithmetic per member; only the partitioning differs.
# If the split program fuses differently: round-off ~1e-16 per step, times 60 steps and the
# stable loop's amplification (gains ~1e2): 1e-12.
RTOL, ATOL = 1e-12, 1e-12

# Runs in a fresh interpreter so XLA_FLAGS is read before JAX initialises.
SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    import auvjax as A

    n, out = int(sys.argv[1]), sys.argv[2]
    system = A.make_system(A.odin(), A.paper_controller())
    rng = np.random.default_rng(0)
    eta0 = np.concatenate([rng.uniform(0, 12, (n, 3)), rng.uniform(-0.5, 0.5, (n, 3))], axis=1)
    sim = A.Sim(save_every={save})
    traj, summ = A.rollout_batch(
        system, A.initial_states(system, eta0), {dt}, {steps}, shard=True, sim=sim)
    x0 = A.initial_states(system, eta0)
    # gradients with respect to gains shared by every member (their cotangent is summed over
    # the devices), Euler steps to keep the compile short
    from auvjax.experiments import bench
    def cost(log_gains):
        euler = A.Sim(method="euler", save_every={save}, checkpoint=True)
        _, s = A.rollout_batch(bench.with_gains(system, log_gains), x0, {dt}, {steps},
                               store=False, monitors=(bench.COST_MONITOR,), shard=True, sim=euler)
        return jax.numpy.mean(s.monitors[0])
    p0 = bench.paper_log_gains(system)
    g_rev = jax.grad(cost)(p0)
    # forward mode, against which the reverse gradient is checked, on one device only (a
    # tangent is not summed over devices, and the four-device run need not compile it too)
    g_fwd = {{"g_fwd": jax.jacfwd(cost)(p0)}} if jax.device_count() == 1 else {{}}
    # one system per member (the vmapped path), members with different gains
    systems = A.batch.stack_systems(
        [bench.with_gains(system, p0 + 0.05 * k) for k in range(n)])
    _, summ_b = A.rollout_batch(systems, x0, {dt}, {steps}, store=False, batched_system=True,
                                shard=True, sim=A.Sim(method="euler"))
    np.savez(out, eta=traj.eta, tau=traj.tau, v=traj.v, final=summ.final.eta,
             diverged=summ.diverged, v_inc=summ.v_max_increase, g_rev=g_rev,
             final_b=summ_b.final.eta, **g_fwd)
    try:
        A.sharding.shard_batch(jax.numpy.ones((jax.device_count() + 1, 2)))
        rejects = False
    except ValueError as e:
        rejects = "multiple" in str(e)
    # the same batch kept on one device, in the same process: the split changes nothing
    traj_u, summ_u = A.rollout_batch(system, x0, {dt}, {steps}, shard=False, sim=sim)
    unsplit = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
                  for a, b in ((traj.eta, traj_u.eta), (summ.final.eta, summ_u.final.eta)))
    # shard_batch puts the leading axis across the devices, rows in order
    y = A.sharding.shard_batch(jax.numpy.arange(6.0 * jax.device_count()).reshape(-1, 3))
    rows = sorted(s.data.shape[0] for s in y.addressable_shards)
    by_start = sorted(y.addressable_shards, key=lambda s: s.index[0].start or 0)
    first = [float(s.data[0, 0]) for s in by_start]
    print(json.dumps({{"devices": jax.device_count(), "rejects": rejects,
                      "spec": str(getattr(summ.final.eta.sharding, "spec", None)),
                      "out_devices": len(summ.final.eta.sharding.device_set),
                      "unsplit_devices": len(summ_u.final.eta.sharding.device_set),
                      "unsplit_diff": unsplit, "shard_rows": rows, "shard_first": first}}))
    """
).format(dt=DT, steps=N_STEPS, save=SAVE)


def _run(tmp_path, n, n_devices):
    out = tmp_path / f"batch_{n_devices}.npz"
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n_devices}")
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(n), str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    return info, dict(np.load(out))


@pytest.mark.slow
@pytest.mark.parametrize("n", [10])  # 10 members over 4 devices: padded to 12, trimmed back
def test_one_and_four_host_devices_agree(tmp_path, n):
    info1, one = _run(tmp_path, n, 1)
    info4, four = _run(tmp_path, n, 4)
    assert info1["devices"] == 1 and info4["devices"] == 4
    assert info4["rejects"]  # an unpadded size that does not divide 4 is refused
    # on 4 devices the batch really was split (the output lives on all of them), and the same
    # batch kept on one device in the same process agrees with it
    assert info4["out_devices"] == 4 and info4["unsplit_devices"] == 1
    # the same bound: one program partitioned or not, round-off over 60 steps
    assert info4["unsplit_diff"] <= ATOL
    assert info4["shard_rows"] == [2, 2, 2, 2] and info4["shard_first"] == [0.0, 6.0, 12.0, 18.0]
    assert set(one) - set(four) == {"g_fwd"}
    for key in four:
        assert one[key].shape == four[key].shape, key
        assert one[key].shape[0] == (5 if key.startswith("g_") else n), key
        np.testing.assert_allclose(four[key], one[key], rtol=RTOL, atol=ATOL, err_msg=key)
    # the members really differ, so a wrong permutation or padding would be caught
    assert np.ptp(one["final"][:, 0]) > 1e-3
    assert np.max(np.abs(one["final_b"] - one["final"])) > 1e-6  # the gains do matter
    # a real gradient, the same in both modes (a cotangent summed once per device, or not at
    # all, would differ by the device count)
    assert np.all(np.isfinite(one["g_rev"])) and np.max(np.abs(one["g_rev"])) > 1e-6
    # one derivative summed in two orders: round-off eps times the terms summed (members x
    # 60 steps x the loop's gains ~1e2 to 1e3) and their cancellation: rtol 1e-10
    np.testing.assert_allclose(one["g_fwd"], one["g_rev"], rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize(("n", "n_dev", "expected"), [(10, 4, 12), (8, 4, 8), (1, 2, 2), (5, 1, 5)])
def test_padded_size(n, n_dev, expected):
    assert sharding.padded_size(n, n_dev) == expected


def test_pad_copies_last_member_and_trim_restores():
    tree = {"a": jnp.arange(6.0).reshape(3, 2), "b": jnp.arange(3), "c": None}
    padded = sharding.pad_batch(tree, 5)
    # bit-identical: padding and trimming copy values
    assert padded["a"].shape == (5, 2) and padded["c"] is None
    np.testing.assert_array_equal(np.asarray(padded["a"][3:]), np.asarray([[4.0, 5.0]] * 2))
    np.testing.assert_array_equal(np.asarray(padded["b"]), [0, 1, 2, 2, 2])
    back = sharding.trim_batch(padded, 3)
    for key in ("a", "b"):
        np.testing.assert_array_equal(np.asarray(back[key]), np.asarray(tree[key]))


def test_auto_sharding_policy():
    cpus = [types.SimpleNamespace(platform="cpu")] * 2
    gpus = [types.SimpleNamespace(platform="gpu")] * 2
    small, large = sharding.MIN_MEMBERS_PER_HOST_DEVICE, 2 * sharding.MIN_MEMBERS_PER_HOST_DEVICE
    assert not sharding.use_mesh("auto", small, cpus) and sharding.use_mesh("auto", large, cpus)
    assert sharding.use_mesh(True, small, cpus) and not sharding.use_mesh(False, large, cpus)
    assert sharding.use_mesh("auto", 2, gpus) and not sharding.use_mesh(True, large, cpus[:1])
    with pytest.raises(ValueError, match="shard"):
        sharding.use_mesh("yes", 10, cpus)


CONFIGURE = textwrap.dedent(
    """
    import json, os, sys
    from auvjax import sharding
    sharding.configure_vector_width()  # a flag of ours: the host devices are still added
    before = os.environ.get("XLA_FLAGS")
    got = sharding.configure_host_devices()
    import jax
    n = jax.device_count()
    again = sharding.configure_host_devices()  # backend is up now: no effect
    print(json.dumps({"got": got, "devices": n, "before": before, "again": again,
                      "cores": sharding.cpu_count()}))
    """
)


@pytest.mark.parametrize("user_flags", [None, "--xla_force_host_platform_device_count=3"])
def test_configure_host_devices(user_flags):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["JAX_PLATFORMS"] = "cpu"
    if user_flags is not None:
        env["XLA_FLAGS"] = user_flags
    proc = subprocess.run(
        [sys.executable, "-c", CONFIGURE], env=env, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    assert info["again"] is None
    if user_flags is not None:  # the user's flags win
        assert info["got"] is None and info["devices"] == 3
    elif info["cores"] > 1:
        assert info["got"] == info["cores"] == info["devices"]
    else:
        assert info["got"] is None and info["devices"] == 1


def test_a_flag_added_at_import_is_not_the_users(monkeypatch):
    """The vector width asked for at import (AVX-512 CPUs only, so a CPU without it never takes
    this path in ``test_configure_host_devices``) does not count as the user's XLA_FLAGS, which
    would leave the commands one host device."""
    monkeypatch.setenv("XLA_FLAGS", "--xla_user_flag=1")
    monkeypatch.setattr(sharding, "_ADDED", [])
    sharding._add_flag("--xla_cpu_prefer_vector_width=512")
    assert os.environ["XLA_FLAGS"].split() == [
        "--xla_user_flag=1",
        "--xla_cpu_prefer_vector_width=512",
    ]
    assert sharding._user_flags() == "--xla_user_flag=1"


def test_configure_rejects_a_bad_count(monkeypatch):
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.setattr(sharding, "backend_initialised", lambda: False)
    with pytest.raises(ValueError, match="devices"):
        sharding.configure_host_devices(0)
    assert "XLA_FLAGS" not in os.environ


def test_describe_devices():
    info = sharding.describe_devices()
    assert info["count"] == jax.local_device_count() >= 1
    assert info["kind"] and info["platform"] == jax.devices()[0].platform


def test_cpu_vector_width_reads_the_flags():
    assert (
        sharding.cpu_vector_width("processor: 0\nflags\t\t: fpu sse2 avx2 avx512f avx512bw\n")
        == 512
    )
    assert sharding.cpu_vector_width("flags : fpu sse2 avx2 avx512_bf16\n") is None
    assert sharding.cpu_vector_width("model name: something\n") is None


WIDTH = textwrap.dedent(
    """
    import json, os
    import auvjax
    print(json.dumps({"flags": os.environ.get("XLA_FLAGS"),
                      "width": auvjax.sharding.cpu_vector_width()}))
    """
)


@pytest.mark.parametrize("user_flags", [None, "--xla_cpu_prefer_vector_width=256"])
def test_import_asks_for_the_cpus_vector_width_unless_the_user_chose(user_flags):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    if user_flags is not None:
        env["XLA_FLAGS"] = user_flags
    proc = subprocess.run(
        [sys.executable, "-c", WIDTH], env=env, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    if user_flags is not None:
        assert info["flags"] == user_flags
    elif info["width"] is None:
        assert info["flags"] is None
    else:
        assert info["flags"] == f"--xla_cpu_prefer_vector_width={info['width']}"
