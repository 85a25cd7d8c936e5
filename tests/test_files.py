"""Result files survive two writers and failed writes (`jflex.batch.atomic_write`, used by every writer of jflex:
`jflex.report.write_csv`, the figures, report.json / .md, the chunks and the manifest of `jflex.batch.run_chunked`)."""

import multiprocessing
import os

import pytest

from jflex.batch import atomic_write
from jflex.report import write_csv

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
