"""Several processes, one run (jflex/batch/_distributed.py): `jflex sweep --processes 2` on 127.0.0.1, one CPU
device per process, gloo collectives (`jax.distributed`), against the same sweep run by one process.

The sweep is the full-state q2 = 0 design (`--design full_state`: no compensator design to wait for) over 9
values of q2 in chunks of 3, so that a run has 3 chunks and a kill after the first leaves work to resume. To keep
the cost down one two-process run serves both claims: killed after its first chunk, resumed, and compared with the
one-process run.
`jflex schedule --grid 3 --quick` by two processes against one (q2 = -pi, 0, pi: step 1 of the continuation puts
one element on each process): the files equal bit for bit, process 0 alone writing.
Every subprocess has a timeout: a hung collective fails the test instead of hanging the suite.
"""

import json
import os
import signal
import socket
import subprocess
import sys

import numpy as np
import pytest

import jflex
from jflex.batch import check_coordinator, initialize_processes, process_map

pytestmark = pytest.mark.slow

#: Seconds a run of the sweep may take (about 15 s of CPU per process on an idle core; the machines the suite
#: runs on are loaded, so the limit is generous: it is there to stop a hang, not to time the run).
TIMEOUT_S = 400
SWEEP = ["-m", "jflex", "sweep", "--n-q2", "9", "--design", "full_state", "--chunk-size", "3", "--no-progress"]
CHUNKS = [f"sweep_full_state_chunk{i:05d}.npz" for i in range(3)]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(**extra) -> dict:
    """The suite's environment with one CPU device per process (no forced host device count)."""
    env = dict(os.environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if not f.startswith("--xla_force_host_platform_device_count")]
    assert all(f.startswith("-") for f in flags), flags
    env["XLA_FLAGS"] = " ".join(flags)
    env.pop("JFLEX_TEST_EXIT_AFTER_CHUNKS", None)
    env.update(extra)
    return env


def _start(out, log, processes=None, process_id=None, port=None, **env):
    args = [sys.executable, *SWEEP, "--out", str(out)]
    if processes is not None:
        args += ["--processes", str(processes), "--process-id", str(process_id), "--coordinator", f"127.0.0.1:{port}"]
    return subprocess.Popen(args, env=_env(**env), stdout=open(log, "w"), stderr=subprocess.STDOUT, text=True)


def _wait(procs, logs, timeout=TIMEOUT_S):
    """Wait for every process (``timeout`` seconds each); on a timeout kill them all and fail with their output."""
    try:
        for p in procs:
            p.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGKILL)
                p.wait()
        pytest.fail("a process hung (timeout): " + " | ".join(open(log).read()[-1500:] for log in logs))
    return [p.returncode for p in procs], [open(log).read() for log in logs]


def _chunk_arrays(folder, names):
    """The chunks' arrays, concatenated in order (the metadata entry left out)."""
    parts = []
    for name in names:
        with np.load(folder / "chunks" / name, allow_pickle=False) as data:
            parts.append({k: data[k] for k in data.files if not k.startswith("__")})
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A two-process run killed after its first chunk, its rerun, and the same sweep run by one process.

    Process 0 of the first run ends abruptly (os._exit(3), as if killed) after saving its first chunk
    (`JFLEX_TEST_EXIT_AFTER_CHUNKS=1`); the rerun (both processes, no hook) resumes. The one-process run
    (in this process, while the subprocesses run) uses one chunk of 9, the program of tests/test_files.py
    and tests/test_sweep.py (one compilation for all, through the suite's compilation cache).
    """
    from jflex.report import main

    tmp = tmp_path_factory.mktemp("distributed")
    folder, one = tmp / "two", tmp / "one"
    port = _free_port()
    logs = [tmp / "killed0.log", tmp / "killed1.log"]
    procs = [_start(folder, logs[0], 2, 0, port, JFLEX_TEST_EXIT_AFTER_CHUNKS="1"), _start(folder, logs[1], 2, 1, port)]
    try:
        assert main(["sweep", "--n-q2", "9", "--design", "full_state", "--chunk-size", "9", "--no-progress",
                     "--out", str(one)]) == 0
    finally:
        killed, killed_out = _wait(procs, logs)
    chunks = sorted(f for f in os.listdir(folder / "chunks") if f.endswith(".npz"))
    after_kill = {"chunks": chunks, "csv": (folder / "sweep_q2.csv").exists(),
                  "record": (folder / "sweep_run.json").read_text(), "stat": os.stat(folder / "chunks" / CHUNKS[0])}
    port = _free_port()
    logs = [tmp / "resumed0.log", tmp / "resumed1.log"]
    resumed, resumed_out = _wait([_start(folder, logs[0], 2, 0, port), _start(folder, logs[1], 2, 1, port)], logs)
    return {"one": one, "two": folder, "killed": (killed, killed_out), "after_kill": after_kill,
            "resumed": (resumed, resumed_out)}


def test_a_run_killed_after_its_first_chunk_stops_and_its_rerun_resumes(runs):
    # The kill: process 0 ends with the hook's code 3 after saving chunk 0; process 1 is stopped by JAX's
    # coordination service (its coordinator is gone) instead of waiting in a collective; only chunk 0 is on
    # disk, no CSV, and the run record says unfinished. The rerun: both processes end with 0, chunk 0 is
    # loaded untouched (same inode and mtime: not rewritten), the dead run's locks are taken over with a
    # warning and released at the end, and the record says finished.
    (code0, code1), outputs = runs["killed"]
    assert code0 == 3, outputs[0][-2000:]
    assert code1 != 0, "process 1 carried on without its coordinator"
    after = runs["after_kill"]
    assert after["chunks"] == CHUNKS[:1] and not after["csv"] and '"finished": false' in after["record"]
    codes, outputs = runs["resumed"]
    assert codes == [0, 0], outputs
    assert "took over the stale lock" in outputs[0]
    folder = runs["two"]
    again = os.stat(folder / "chunks" / CHUNKS[0])
    assert (again.st_ino, again.st_mtime_ns) == (after["stat"].st_ino, after["stat"].st_mtime_ns)
    assert sorted(f for f in os.listdir(folder / "chunks") if f.endswith(".npz")) == CHUNKS
    assert '"finished": true' in (folder / "sweep_run.json").read_text()
    assert not (folder / jflex.batch.LOCK_NAME).exists() and not (folder / "chunks" / jflex.batch.LOCK_NAME).exists()
    # One result: process 0 wrote it and said so, process 1 wrote nothing and printed no summary.
    assert "wrote" in outputs[0] and "wrote" not in outputs[1]
    assert sorted(os.listdir(folder)) == ["chunks", "sweep_q2.csv", "sweep_q2.png", "sweep_q2.txt", "sweep_run.json"]


def test_two_processes_write_the_one_process_result_bit_for_bit(runs):
    # Each element is computed by the same compiled per-element arithmetic (a vmap over q2, one device per
    # process, no reduction across elements); only the split of the batch over devices and chunks differs
    # (3 chunks of 3, each padded to 4 and split 2 + 2 over the processes, against one chunk of 9 on one
    # device), and the gather (process_allgather) is a copy. So the numbers are equal bit for bit: the CSV
    # holds every float as its repr (17 significant digits), so equal text is equal bits, and the chunks'
    # arrays (eigenvalues, damping, sigma_min, margins with NaN where unstable) compare as bytes. The rows
    # come from both runs of the killed-and-resumed pair (chunk 0 from the first, 1 and 2 from the rerun).
    one, two = runs["one"], runs["two"]
    assert (two / "sweep_q2.csv").read_bytes() == (one / "sweep_q2.csv").read_bytes()
    assert (two / "sweep_q2.txt").read_text() == (one / "sweep_q2.txt").read_text()
    a = _chunk_arrays(one, CHUNKS[:1])
    b = _chunk_arrays(two, CHUNKS)
    assert sorted(a) == sorted(b)
    for key in a:
        assert a[key].shape[0] == 9 and a[key].dtype == b[key].dtype and a[key].tobytes() == b[key].tobytes(), key
    rows = (one / "sweep_q2.csv").read_text().splitlines()
    assert len(rows) == 1 + 9 and "True" in "".join(rows) and "False" in "".join(rows)  # a real sweep, both kinds


#: `jflex schedule` on the smallest grid that puts one element on each process: q2 in (-pi, 0, pi), so the
#: continuation's step 0 is q2 = 0 alone and step 1 is -pi and pi, one on each process (the sweeps of the
#: elements and of the q2 = 0 design go through batch_map over both processes' devices). No multi-model
#: design: it runs on every process alone, and half of the command's time went to it.
SCHEDULE = ["-m", "jflex", "schedule", "--grid", "3", "--no-multi-model", "--no-progress"]
#: Seconds a run may take (about 2 minutes of CPU per process on a cold compilation cache, several times that on
#: a loaded machine): the limit stops a hang.
SCHEDULE_TIMEOUT_S = 1200


def _start_schedule(out, log, processes=None, process_id=None, port=None):
    args = [sys.executable, *SCHEDULE, "--out", str(out)]
    if processes is not None:
        args += ["--processes", str(processes), "--process-id", str(process_id), "--coordinator", f"127.0.0.1:{port}"]
    return subprocess.Popen(args, env=_env(), stdout=open(log, "w"), stderr=subprocess.STDOUT, text=True)


def _without_times(tree):
    """A JSON tree without its wall times (the keys ending in time_s), the only entries two runs may differ in."""
    if isinstance(tree, dict):
        return {k: _without_times(v) for k, v in tree.items() if not k.endswith("time_s")}
    if isinstance(tree, list):
        return [_without_times(v) for v in tree]
    return tree


@pytest.fixture(scope="module")
def schedule_runs(tmp_path_factory):
    """``jflex schedule`` by one process, then by two (which load from the suite's compilation cache the
    one-element programs the first compiled: `jflex.batch.process_map` runs the same ones)."""
    tmp = tmp_path_factory.mktemp("distributed_schedule")
    (code,), (out,) = _wait([_start_schedule(tmp / "one", tmp / "one.log")], [tmp / "one.log"], SCHEDULE_TIMEOUT_S)
    port, logs = _free_port(), [tmp / "two0.log", tmp / "two1.log"]
    codes, outputs = _wait([_start_schedule(tmp / "two", logs[i], 2, i, port) for i in range(2)], logs,
                           SCHEDULE_TIMEOUT_S)
    return {"one": tmp / "one", "two": tmp / "two", "codes": codes + [code], "outputs": outputs + [out]}


def test_two_process_schedule_writes_the_one_process_result_bit_for_bit(schedule_runs):
    # Same elements, same programs: every element's interior point runs in the same one-element program in both
    # runs (`jflex.batch.process_map`: process 0 takes q2 = 0 and -pi, process 1 pi, against all three in one
    # process), and what runs on the host (the q2 = 0 start design, the repaired starts, the active-set phase,
    # the certificate, the sweeps) is the same code on the same inputs on every process;
    # the gather is a copy. So the files are equal bit for bit: schedule.csv holds every float as its repr
    # (cost, KKT residual, abscissa, largest pole, iterations, sigma_min, damping, the gain jump, every gain
    # g_i_j), so equal text is equal bits, and schedule.json (the summary, every element's stats and message,
    # G, J and the KKT residuals) is equal once its wall times are left out. Equality to a tolerance would not
    # do: the interior point amplifies a last-bit difference of its start or its arithmetic (batch_map's
    # shard program rounds differently with 1 or 2 devices) to different certified end points, J 1926.146
    # against 1926.113 at q2 = pi with gains 2-25x apart (both KKT <= 1e-6).
    one, two = schedule_runs["one"], schedule_runs["two"]
    assert schedule_runs["codes"] == [0, 0, 0]
    assert (two / "schedule.csv").read_bytes() == (one / "schedule.csv").read_bytes()
    a, b = (json.loads((d / "schedule.json").read_text()) for d in (one, two))
    assert _without_times(b) == _without_times(a)


def test_two_process_schedule_ends_cleanly_and_only_process_0_writes(schedule_runs):
    # Every process exits with 0 (no deadlock: the timeout above stops a hang), process 0 wrote the five files of
    # the one-process run and said so, process 1 printed neither the summary nor "wrote" (it computes only);
    # the schedule is a real one: the three grid points in order, certified elements among them.
    codes, outputs = schedule_runs["codes"], schedule_runs["outputs"]
    assert codes == [0, 0, 0], [o[-2000:] for o in outputs]
    one, two = schedule_runs["one"], schedule_runs["two"]
    assert "wrote" in outputs[0] and "wrote" not in outputs[1] and "certified" not in outputs[1]
    assert sorted(os.listdir(two)) == sorted(os.listdir(one)) == [
        "schedule.csv", "schedule.json", "schedule.md", "schedule.png", "schedule_sweep.png"]
    rows = (two / "schedule.csv").read_text().splitlines()
    assert len(rows) == 1 + 3 and [r.split(",")[0] for r in rows[1:]] == ["-180.0", "0.0", "180.0"]
    summary = json.loads((two / "schedule.json").read_text())["summary"]
    assert summary["certified"] >= 1
    # (also the CLI's smoke test) the summary's count of certified elements is the CSV's
    import csv
    assert summary["certified"] == sum(r["converged"] == "True" for r in csv.DictReader(open(two / "schedule.csv")))


def test_bad_process_arguments_are_named_before_any_computation():
    # The checks run before jax.distributed.initialize, so they cannot touch this process's JAX runtime.
    with pytest.raises(ValueError, match="process_id must be < processes = 2"):
        initialize_processes(2, 2, "127.0.0.1:1234")
    with pytest.raises(ValueError, match="missing process_id"):
        initialize_processes(2, None, "127.0.0.1:1234")
    with pytest.raises(ValueError, match="processes must be >= 1"):
        initialize_processes(0, 0, "127.0.0.1:1234")
    with pytest.raises(ValueError, match="coordinator must be HOST:PORT"):
        check_coordinator("127.0.0.1")
    with pytest.raises(ValueError, match="coordinator must be HOST:PORT"):
        check_coordinator("host:70000")
    assert check_coordinator("[::1]:8476") == "[::1]:8476"
    assert initialize_processes() is False and initialize_processes(1, 0, "127.0.0.1:1234") is False


def test_process_map_names_a_bad_batch():
    # Checked before anything is compiled: no leading axis in common, or nothing to map.
    with pytest.raises(ValueError, match="one common leading axis, got leading sizes"):
        process_map(lambda e: e, {"a": np.zeros(2), "b": np.zeros(3)})
    with pytest.raises(ValueError, match="empty batch"):
        process_map(lambda e: e, np.zeros((0, 2)))


def test_cli_names_a_bad_process_flag(tmp_path, capsys):
    from jflex.report import main

    with pytest.raises(SystemExit) as exc:
        main(["sweep", "--out", str(tmp_path), "--processes", "2", "--process-id", "5", "--coordinator", "h:1"])
    assert exc.value.code == 2
    assert "--process-id must be < --processes = 2" in capsys.readouterr().err
