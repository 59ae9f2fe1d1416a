"""The region-of-attraction report (cosim/roa.py) on small hand-made sweep tables."""

from __future__ import annotations

import csv

import pytest

from quadcosim.cosim import roa

FIELDS = ["run", "key", "initial.x", "status", "passed", "checks_failed", "settle_time"]


def write(folder, rows, fields=FIELDS):
    folder.mkdir(exist_ok=True)
    with open(folder / "runs.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    return folder


def row(i, x, settle, failed=""):
    return {"run": i, "key": f"k{i}", "initial.x": x, "status": "completed",
            "passed": not failed, "checks_failed": failed, "settle_time": settle}


def test_classify_separates_recovery_from_the_bounds():
    c = roa.classify(row(0, 1.0, 12.0, "T1 of theta: |theta_dot| <= 1 reached [s]"))
    assert c["recovered"] and c["settle_time"] == 12.0 and c["bounds_failed"]
    c = roa.classify(row(1, 1.0, "", "settle time (within 0.02 m, 0.01 rad) [s]"))
    assert not c["recovered"] and c["failed"] and not c["bounds_failed"]
    c = roa.classify(row(2, 1.0, 9.0, "min z [m]"))
    assert not c["recovered"]


def test_the_approach_line_and_the_report(tmp_path, capsys):
    # an approach at 1 m/s from 4 m on: settle = 5 s + 1 s/m x distance
    rows = [row(i, x, 5.0 + x) for i, x in enumerate([4.0, 8.0, 16.0])]
    rows.append(row(3, 1.0, 4.0))
    assert roa.approach_slope([4, 8, 16], [9, 13, 21]) == pytest.approx((1.0, 5.0))
    folder = write(tmp_path / "sweep", rows)
    assert roa.main([str(folder), "--M4", str(1 / 9.81)]) == 0
    out = capsys.readouterr().out
    assert "5.00 s + 1.0000 s/m" in out and "4 of 4 recovered" in out
    table = (folder / "roa.md").read_text().splitlines()
    assert table[0].startswith("| initial.x | recovered | settle time [s]")
    assert "| 16 | yes | 21.0 | held |  |" in table
    assert (folder / "roa.png").read_bytes()[:4] == b"\x89PNG"


def test_bad_folders_are_one_line_and_exit_2(tmp_path, capsys):
    assert roa.main([str(tmp_path)]) == 2
    assert "no runs.csv" in capsys.readouterr().err
    write(tmp_path / "bad", [{"a": 1}], fields=["a"])
    assert roa.main([str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a sweep table" in err
