"""Sharded batch evaluation and resumable chunked runs (jflex.batch)."""

import os
import subprocess
import sys
import textwrap

import jax.numpy as jnp
import numpy as np
import pytest

from jflex.batch import batch_map, batch_size_of, run_chunked


def _kernel(x, scale):
    return {"y": scale * jnp.sin(x["a"]) + x["b"].sum(), "n": jnp.linalg.norm(x["b"])}


def test_batch_map_equals_loop():
    a = np.linspace(0, 1, 7)
    b = np.arange(21.0).reshape(7, 3)
    out = batch_map(_kernel, {"a": a, "b": b}, static=2.0)
    np.testing.assert_allclose(out["y"], 2.0 * np.sin(a) + b.sum(axis=1), rtol=1e-14)
    np.testing.assert_allclose(out["n"], np.linalg.norm(b, axis=1), rtol=1e-14)


def test_batch_size_mismatch():
    with pytest.raises(ValueError, match="mismatched leading dimensions"):
        batch_size_of({"a": np.zeros(3), "b": np.zeros(4)})


def test_run_chunked_resumes(tmp_path):
    a = np.linspace(0, 1, 10)
    b = np.ones((10, 3))
    calls = []
    out, computed = run_chunked(_kernel, {"a": a, "b": b}, str(tmp_path), static=1.0, chunk_size=4, tag="t")
    assert computed == 3
    np.testing.assert_allclose(out["y"], np.sin(a) + 3.0, rtol=1e-14)
    # An interrupted run: delete the last chunk; the rerun computes only that chunk.
    os.remove(tmp_path / "t_chunk00002.npz")
    out2, computed2 = run_chunked(
        _kernel, {"a": a, "b": b}, str(tmp_path), static=1.0, chunk_size=4, tag="t",
        progress=lambda i, n: calls.append((i, n)),
    )
    assert computed2 == 1
    assert calls[-1] == (3, 3)
    np.testing.assert_array_equal(out2["y"], out["y"])
    # Different inputs in the same folder: refused, not mixed.
    with pytest.raises(ValueError, match="chunks of another run"):
        run_chunked(_kernel, {"a": a + 1, "b": b}, str(tmp_path), static=1.0, chunk_size=4, tag="t")


def test_sharded_over_two_cpu_devices_equals_unsharded():
    # Two host devices (XLA_FLAGS must be set before JAX starts, hence a subprocess): the sharded
    # result equals the single-device one.
    script = textwrap.dedent(
        """
        import jax, numpy as np, jax.numpy as jnp
        import jflex
        from jflex.batch import batch_map
        assert len(jax.devices()) == 2, jax.devices()
        f = lambda q2: {"w": jnp.sort(jnp.linalg.eigvals(jflex.fast_subsystem(model, q2).A).imag)}
        model = jflex.arm_model(jflex.ArmParams())
        q2 = np.linspace(-np.pi, np.pi, 9)
        both = batch_map(f, q2)["w"]
        one = batch_map(f, q2, devices=jax.devices()[:1])["w"]
        print(np.max(np.abs(both - one)))
        """
    )
    env = dict(os.environ)
    # The device-count flag goes first: XLA stops parsing XLA_FLAGS at a token without dashes.
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2 " + env.get("XLA_FLAGS", "")
    res = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert float(res.stdout.strip().splitlines()[-1]) < 1e-10
