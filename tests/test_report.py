"""Tests of jflex.report's file writers."""

import csv

import pytest

from jflex.report import write_csv


def test_write_csv_round_trip(tmp_path):
    # Columns are the first row's keys unless given; the file reads back as written, and no temporary
    # file is left beside it.
    rows = [dict(q2=0.5, design="full_state", stable=True), dict(q2=-1.25, design="compensator", stable=False)]
    path = write_csv(tmp_path / "out.csv", rows)
    with open(path, newline="") as f:
        back = list(csv.DictReader(f))
    assert back == [dict(q2="0.5", design="full_state", stable="True"),
                    dict(q2="-1.25", design="compensator", stable="False")]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.csv"]
    write_csv(tmp_path / "ordered.csv", rows, fieldnames=["design", "q2", "stable"])
    assert (tmp_path / "ordered.csv").read_text().splitlines()[0] == "design,q2,stable"


def test_write_csv_needs_columns(tmp_path):
    with pytest.raises(ValueError, match="needs rows or fieldnames"):
        write_csv(tmp_path / "empty.csv", [])
    write_csv(tmp_path / "header_only.csv", [], fieldnames=["a", "b"])
    assert (tmp_path / "header_only.csv").read_text().splitlines() == ["a,b"]
