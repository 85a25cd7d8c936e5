"""Result files survive two writers and failed writes (`jflex.batch.atomic_write`, used by every writer of jflex:
`jflex.report.write_csv`, the figures, report.json / .md, the chunks and the manifest of `jflex.batch.run_chunked`);
a folder is written by one run at a time (`jflex.batch.folder_lock`); a failed write ends the command with the file
named and a non-zero exit code; a rerun with other options is refused before any computation."""

import contextlib
import errno
import io
import json
import multiprocessing
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

import jflex
from jflex.batch import LOCK_NAME, FolderInUseError, atomic_write, folder_lock, run_chunked
from jflex.report import main, write_csv

ROWS = 2000  # a file of about 40 kB, written in many blocks: a torn write would show


def _writer(path, tag, n, errors):
    try:
        for _ in range(n):
            write_csv(path, [{"writer": tag, "row": i} for i in range(ROWS)])
    except Exception as exc:  # noqa: BLE001 - reported to the parent
        errors.put(f"{tag}: {type(exc).__name__}: {exc}")


def test_two_processes_writing_one_file_never_collide_and_a_reader_never_sees_a_partial_file(tmp_path):
    # Two processes rewrite the same CSV 30 times each while this process reads it: no writer fails (with a
    # fixed temporary name they raced: FileNotFoundError), and every read is one writer's whole file.
    path = str(tmp_path / "table.csv")
    write_csv(path, [{"writer": "start", "row": i} for i in range(ROWS)])
    ctx = multiprocessing.get_context("spawn")
    errors = ctx.Queue()
    procs = [ctx.Process(target=_writer, args=(path, tag, 30, errors)) for tag in ("a", "b")]
    for p in procs:
        p.start()
    reads = 0
    while any(p.is_alive() for p in procs) and reads < 5000:
        with open(path) as f:
            lines = f.read().splitlines()
        assert lines[0] == "writer,row" and len(lines) == ROWS + 1, (reads, len(lines))
        assert len({line.split(",")[0] for line in lines[1:]}) == 1, "a mixed file"
        reads += 1
    for p in procs:
        p.join(120)
        assert p.exitcode == 0
    assert errors.empty(), errors.get()
    assert reads > 0
    assert sorted(os.listdir(tmp_path)) == ["table.csv"]  # no temporary file left behind


def test_a_failed_write_leaves_the_old_file_and_no_temporary_file(tmp_path):
    path = tmp_path / "result.json"
    path.write_text("old")
    with pytest.raises(RuntimeError, match="interrupted"):
        with atomic_write(path) as f:
            f.write("new, half written")
            raise RuntimeError("interrupted")
    assert path.read_text() == "old"
    assert os.listdir(tmp_path) == ["result.json"]


def test_an_unwritable_target_is_named(tmp_path):
    missing = tmp_path / "no_such_folder" / "table.csv"
    with pytest.raises(OSError, match="no_such_folder"):
        write_csv(missing, [{"a": 1}])
    with pytest.raises(ValueError, match="mode"):
        with atomic_write(tmp_path / "x", "a"):
            pass


def test_a_figure_to_an_unwritable_folder_is_named_and_closed(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jflex.report import save_figure

    fig = plt.figure()
    with pytest.raises(OSError, match="no_such_folder"):
        save_figure(fig, tmp_path / "no_such_folder" / "f.png")
    assert not plt.fignum_exists(fig.number)
    fig = plt.figure()
    assert save_figure(fig, tmp_path / "f.png") == "f.png"
    assert (tmp_path / "f.png").read_bytes()[:4] == b"\x89PNG"


# --------------------------------------------------------------------------- one run per folder (folder_lock)



def _tiny(x, s):
    return {"y": 2.0 * x + s}


def _hold_folder(folder, started, go, results):
    """A run (another process) that holds ``folder`` until ``go`` is set: its progress callback waits."""
    def progress(done, total):
        started.set()
        go.wait(120)

    out, computed = run_chunked(_tiny, np.arange(4.0), folder, static=1.0, chunk_size=2, tag="t", progress=progress)
    results.put((out["y"].tolist(), computed, os.getpid()))


def test_a_second_run_into_a_folder_in_use_is_refused_with_the_owner_named(tmp_path, capsys):
    # Process A runs run_chunked into the folder and stops inside its run (its progress callback waits); this
    # process, B, is then refused both through the library and through the CLI, before B computes or writes
    # anything, with A's pid and host in the message. Once A has finished, B's run goes ahead and loads A's 2
    # chunks (0 computed): the two runs were serialised, never mixed.
    folder = str(tmp_path / "out")
    ctx = multiprocessing.get_context("spawn")
    started, go, results = ctx.Event(), ctx.Event(), ctx.Queue()
    a = ctx.Process(target=_hold_folder, args=(folder, started, go, results))
    a.start()
    try:
        assert started.wait(120), "process A did not start its run"
        holder = json.loads(open(os.path.join(folder, LOCK_NAME)).read())
        assert holder["pid"] == a.pid and holder["host"] == socket.gethostname()
        before = sorted(os.listdir(folder))
        with pytest.raises(FolderInUseError, match=f"pid {a.pid} on {socket.gethostname()}"):
            run_chunked(_tiny, np.arange(4.0), folder, static=1.0, chunk_size=2, tag="t")
        with pytest.raises(SystemExit) as exc:
            main(["sweep", "--out", folder, "--n-q2", "9", "--design", "full_state", "--no-progress"])
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert f"pid {a.pid}" in err and "being written by another jflex run" in err and LOCK_NAME in err
        assert sorted(os.listdir(folder)) == before  # B wrote nothing (no run record, no chunks)
    finally:
        go.set()
        a.join(120)
    assert a.exitcode == 0
    y, computed, _ = results.get(timeout=10)
    assert y == [1.0, 3.0, 5.0, 7.0] and computed == 2
    out, computed = run_chunked(_tiny, np.arange(4.0), folder, static=1.0, chunk_size=2, tag="t")
    assert out["y"].tolist() == y and computed == 0
    assert not os.path.exists(os.path.join(folder, LOCK_NAME))  # released at the end of each run


def _lock_of(folder, **fields):
    os.makedirs(folder, exist_ok=True)
    info = {"pid": 1, "host": socket.gethostname(), "started": "then", "command": "old run", "token": "x"} | fields
    with open(os.path.join(folder, LOCK_NAME), "w") as f:
        json.dump(info, f)


def test_a_stale_lock_is_taken_over_and_a_live_or_foreign_one_refuses(tmp_path):
    # A lock whose pid is dead on this host (a process that has exited) is taken over with a warning naming it;
    # a lock of a live process here (this test's parent) or of another host (its pid cannot be checked) refuses.
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True,
                          timeout=60)
    dead = int(done.stdout)
    stale = str(tmp_path / "stale")
    _lock_of(stale, pid=dead)
    with pytest.warns(RuntimeWarning, match=f"took over the stale lock .*pid {dead}"):
        out, computed = run_chunked(_tiny, np.arange(4.0), stale, static=1.0, chunk_size=2, tag="t")
    assert computed == 2 and out["y"].tolist() == [1.0, 3.0, 5.0, 7.0]
    assert not os.path.exists(os.path.join(stale, LOCK_NAME))
    for name, fields in (("live", {"pid": os.getppid()}), ("foreign", {"pid": dead, "host": "elsewhere.example"})):
        folder = str(tmp_path / name)
        _lock_of(folder, **fields)
        owner = f"pid {fields['pid']} on {fields.get('host', socket.gethostname())}"
        with pytest.raises(FolderInUseError, match=owner):
            with folder_lock(folder):
                pass
        assert json.loads(open(os.path.join(folder, LOCK_NAME)).read())["token"] == "x"  # left as it was
    with folder_lock(tmp_path / "nested"):  # re-entrant in one process
        with folder_lock(tmp_path / "nested"):
            pass
        assert os.path.exists(tmp_path / "nested" / LOCK_NAME)
    assert not os.path.exists(tmp_path / "nested" / LOCK_NAME)


SWEEP_9 = ["sweep", "--n-q2", "9", "--design", "full_state", "--chunk-size", "9", "--no-progress"]


@pytest.fixture(scope="module")
def failed_sweep(tmp_path_factory):
    """`jflex sweep` (9 q2, full-state design) whose CSV write fails as on a full disk (ENOSPC from os.replace).

    The 9-point sweep in one chunk of 9 is the program of tests/test_sweep.py's full-state fixture (one
    compilation for both, through the shared compilation cache).
    """
    folder = tmp_path_factory.mktemp("full_disk")
    real_replace = os.replace

    def replace(src, dst, *args, **kwargs):
        if os.path.basename(os.fspath(dst)) == "sweep_q2.csv":
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_replace(src, dst, *args, **kwargs)

    mp = pytest.MonkeyPatch()
    mp.setattr(os, "replace", replace)
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            code = main([*SWEEP_9, "--out", str(folder)])
    finally:
        mp.undo()
    return folder, code, err.getvalue()


def test_a_full_disk_names_the_file_exits_non_zero_and_leaves_nothing_partial(failed_sweep):
    # The exit code is 1 (not 0, not a traceback), the message names the file and the error; the CSV is absent
    # (its temporary file removed), the plot and summary that would follow it were not written, the run
    # record says the run did not finish, and the chunk that was saved is whole (a rerun loads it: below).
    folder, code, err = failed_sweep
    assert code == 1
    assert f"cannot write {folder / 'sweep_q2.csv'}" in err and "No space left on device" in err
    assert sorted(os.listdir(folder)) == ["chunks", "sweep_run.json"]
    record = json.loads((folder / "sweep_run.json").read_text())
    assert record["finished"] is False and record["options"]["n_q2"] == 9
    assert not os.path.exists(folder / LOCK_NAME) and not os.path.exists(folder / "chunks" / LOCK_NAME)


def test_a_rerun_with_another_n_q2_is_refused_before_any_design(failed_sweep, monkeypatch, capsys):
    # The folder holds a 9-point run; an 11-point rerun is refused (exit code 2, both values named) before the
    # designs: `nominal_designs`, the CLI's first computation, is replaced by a function that fails the test.
    folder, _, _ = failed_sweep

    def no_design(*args, **kwargs):
        raise AssertionError("the rerun designed before refusing")

    monkeypatch.setattr(jflex.batch, "nominal_designs", no_design)
    argv = [*SWEEP_9, "--out", str(folder)]
    argv[argv.index("9")] = "11"
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "n_q2 9 there, 11 here" in err and "sweep_run.json" in err
    assert json.loads((folder / "sweep_run.json").read_text())["options"]["n_q2"] == 9  # record kept


def test_after_the_full_disk_a_rerun_resumes_and_finishes(failed_sweep):
    # The same options again (the disk has room now): the saved chunk is loaded, not recomputed (same inode and
    # mtime), the three result files are written and the record says finished.
    folder, _, _ = failed_sweep
    chunk = folder / "chunks" / "sweep_full_state_chunk00000.npz"
    kept = os.stat(chunk)
    assert main([*SWEEP_9, "--out", str(folder)]) == 0
    again = os.stat(chunk)
    assert (again.st_ino, again.st_mtime_ns) == (kept.st_ino, kept.st_mtime_ns)
    assert sorted(os.listdir(folder)) == ["chunks", "sweep_q2.csv", "sweep_q2.png", "sweep_q2.txt", "sweep_run.json"]
    record = json.loads((folder / "sweep_run.json").read_text())
    assert record["finished"] is True and record["files"] == ["sweep_q2.csv", "sweep_q2.png", "sweep_q2.txt"]
