"""The persistent compilation cache that ``import jflex`` turns on (jflex/_cache.py): where it goes, how it is
turned off, and that a user's own JAX cache setting is kept. Each case is a fresh process, since the cache is
configured at import."""

import os
import subprocess
import sys

import pytest

_PROBE = ("import jax, jflex; print(jflex.compilation_cache_dir()); "
          "jax.jit(lambda x: x * 2.0 + 1.0)(3.0).block_until_ready()")


def _run(env_changes):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_COMPILATION_CACHE", "JFLEX_CACHE"))}
    env.update(env_changes)
    out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip().splitlines()[-1]


def test_default_directory_is_the_users_cache_and_receives_the_compiled_program(tmp_path):
    # XDG_CACHE_HOME is where the XDG base-directory rules put per-user caches: jflex's default is under it.
    reported = _run({"XDG_CACHE_HOME": str(tmp_path), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"})
    expected = tmp_path / "jflex" / "jax"
    assert reported == str(expected)
    assert any(expected.iterdir()), "the jitted program was not written to the cache"


@pytest.mark.parametrize("value", ["off", "0", ""])
def test_jflex_cache_dir_off_turns_it_off(tmp_path, value):
    assert _run({"XDG_CACHE_HOME": str(tmp_path), "JFLEX_CACHE_DIR": value}) == "None"
    assert not (tmp_path / "jflex").exists()


def test_jflex_cache_dir_moves_it_and_a_users_jax_setting_wins(tmp_path):
    mine = tmp_path / "mine"
    assert _run({"JFLEX_CACHE_DIR": str(mine), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}) == str(mine)
    assert any(mine.iterdir())
    theirs = tmp_path / "theirs"
    assert _run({"JFLEX_CACHE_DIR": str(mine), "JAX_COMPILATION_CACHE_DIR": str(theirs)}) == str(theirs)
