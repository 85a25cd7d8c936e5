"""Resumable output verifies itself, and the command line fails before computing.

A chunk of `jflex.batch.run_chunked` is loaded only if it is readable and carries this run's
fingerprint, index range, row count, chunk size and a checksum of its contents; otherwise it is
recomputed with a warning that names the file. The reference for every case is the result of an
uninterrupted run (the kernel is exact arithmetic, so "recomputed" means "bitwise equal").
"""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from jflex.batch import run_chunked
from jflex.report import main


def _kernel(x, s):
    return {"y": x["a"] * s + x["b"], "z": x["a"] ** 2}


BATCH = {"a": np.arange(10.0), "b": np.linspace(0.0, 1.0, 10)}
EXPECTED_Y = BATCH["a"] * 2.0 + BATCH["b"]


def _run(out_dir, chunk_size=4, batch=BATCH):
    return run_chunked(_kernel, batch, str(out_dir), static=2.0, chunk_size=chunk_size, tag="t")


@pytest.fixture
def finished(tmp_path):
    out, computed = _run(tmp_path)
    assert computed == 3  # 10 elements in chunks of 4
    np.testing.assert_array_equal(out["y"], EXPECTED_Y)
    return tmp_path


def _chunk(folder, i):
    return folder / f"t_chunk{i:05d}.npz"


def _rerun_recomputes(folder, n_expected, match):
    with pytest.warns(RuntimeWarning, match=match) as record:
        out, computed = _run(folder)
    assert computed == n_expected
    np.testing.assert_array_equal(out["y"], EXPECTED_Y)
    np.testing.assert_array_equal(out["z"], BATCH["a"] ** 2)
    assert any(str(_chunk(folder, 0).parent) in str(w.message) for w in record), "the warning names the file"


def test_clean_rerun_loads_every_chunk(finished):
    out, computed = _run(finished)
    assert computed == 0
    np.testing.assert_array_equal(out["y"], EXPECTED_Y)


def test_chunk_copied_over_another_is_recomputed(finished):
    shutil.copy(_chunk(finished, 0), _chunk(finished, 1))
    _rerun_recomputes(finished, 1, "index")


@pytest.mark.parametrize("damage", ["truncated", "zero-byte", "garbage"])
def test_unreadable_chunk_is_recomputed(finished, damage):
    path = _chunk(finished, 2)
    data = path.read_bytes()
    path.write_bytes({"truncated": data[: len(data) // 2], "zero-byte": b"", "garbage": os.urandom(300)}[damage])
    _rerun_recomputes(finished, 1, "unreadable")


def test_chunk_filled_with_nan_is_recomputed(finished):
    # Same file structure and metadata, other numbers: only the checksum can tell.
    path = _chunk(finished, 1)
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["y"] = np.full_like(arrays["y"], np.nan)
    np.savez(path, **arrays)
    _rerun_recomputes(finished, 1, "checksum")


def test_broken_manifest_is_rewritten(finished):
    (finished / "t_manifest.json").write_text("{not json")
    with pytest.warns(RuntimeWarning, match="manifest.json is unreadable"):
        out, computed = _run(finished)
    assert computed == 0  # the chunks verified themselves
    np.testing.assert_array_equal(out["y"], EXPECTED_Y)
    assert json.loads((finished / "t_manifest.json").read_text())["n_chunks"] == 3


def test_deleted_manifest_and_another_chunk_size_never_mix(finished):
    # Chunks of size 4 on disk, rerun with size 3: chunk 0 of the new run is [0, 3), not [0, 4).
    os.remove(finished / "t_manifest.json")
    with pytest.warns(RuntimeWarning, match="fingerprint"):
        out, computed = _run(finished, chunk_size=3)
    assert computed == 4  # every chunk of the new layout recomputed, none of the old ones loaded
    np.testing.assert_array_equal(out["y"], EXPECTED_Y)


def test_other_inputs_in_the_same_folder_are_refused(finished):
    with pytest.raises(ValueError, match="chunks of another run"):
        _run(finished, batch={"a": BATCH["a"] + 1, "b": BATCH["b"]})


# --------------------------------------------------------------------------- the CLI fails fast


def test_cli_refuses_an_existing_file_as_output(tmp_path, capsys):
    target = tmp_path / "a_file"
    target.write_text("x")
    with pytest.raises(SystemExit) as exc:
        main(["reproduce", "--out", str(target)])
    assert exc.value.code == 2
    assert "is an existing file" in capsys.readouterr().err


def test_cli_refuses_an_output_under_a_file(tmp_path, capsys):
    # Works as root too: no folder can be created below a regular file.
    (tmp_path / "f").write_text("x")
    with pytest.raises(SystemExit) as exc:
        main(["sweep", "--out", str(tmp_path / "f" / "sub")])
    assert exc.value.code == 2
    assert "cannot be written" in capsys.readouterr().err


def test_cli_refuses_an_even_q2_count_before_computing(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["sweep", "--out", str(tmp_path), "--n-q2", "360"])
    assert exc.value.code == 2
    assert "--n-q2 must be odd" in capsys.readouterr().err


def test_python_dash_m_jflex_runs_the_command():
    done = subprocess.run([sys.executable, "-m", "jflex", "--help"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "reproduce" in done.stdout and "sweep" in done.stdout
