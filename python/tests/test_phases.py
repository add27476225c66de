"""diffmpc.phases: the per-phase breakdown of a swimmer closed-loop CSV, on a hand-made CSV whose
answers are worked out below, and the command line on it."""
import csv
import math

import pytest

from diffmpc import phases

HEADER = ["cycle", "E", "estimated", "time_mpc_s", "time_plant_s", "time_estimation_s",
          "time_cycle_s"]
# cycle, mpc, plant, estimation, whole cycle. The rest is cycle − mpc − plant − estimation:
# 3, 2, 4, 2, 3, 2 s.
ROWS = [
    (0, 50.0, 2.0, 0.0, 55.0),
    (1, 40.0, 2.0, 0.0, 44.0),
    (2, 60.0, 4.0, 0.0, 68.0),
    (3, 45.0, 3.0, 0.0, 50.0),
    (4, 44.0, 2.0, 30.0, 79.0),
    (5, 48.0, 4.0, 0.0, 54.0),
]


def write(path, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(HEADER)
        for cycle, mpc, plant, est, whole in rows:
            w.writerow([cycle, 0.1, int(est > 0), mpc, plant, est, whole])
    return str(path)


def test_the_breakdown_of_a_hand_made_csv(tmp_path):
    result = phases.breakdown(phases.read_rows(write(tmp_path / "loop.csv", ROWS)))
    assert (result.first_cycle, result.last_cycle, result.cycles, result.updates) == (0, 5, 6, 1)
    assert result.total_s == 350.0
    by_name = {p.name: p for p in result.phases}
    mpc = by_name["MPC"]
    assert (mpc.total_s, mpc.count, mpc.min_s, mpc.max_s) == (287.0, 6, 40.0, 60.0)
    assert mpc.median_s == 46.5 and mpc.share == 287.0 / 350.0
    # MPC / plant per cycle: 25, 20, 15, 15, 22, 12 → median of the sorted 12, 15, 15, 20, 22, 25.
    assert mpc.median_forwards == 17.5
    update = by_name["estimator update"]
    assert (update.count, update.total_s, update.median_s, update.median_forwards) == (1, 30.0,
                                                                                        30.0, 15.0)
    rest = by_name["prediction, bookkeeping, snapshot"]
    assert (rest.total_s, rest.median_s, rest.min_s, rest.max_s) == (16.0, 2.5, 2.0, 4.0)
    # The phases add up to the whole.
    assert sum(by_name[n].total_s for n in ("MPC", "estimator update", "true plant",
                                            "prediction, bookkeeping, snapshot")) == 350.0
    # Cycles without an update: 44, 50, 54, 55, 68 → 54.
    assert result.median_cycle_without_update_s == 54.0
    assert math.isclose(result.mean_cycle_s, 350.0 / 6)
    # 10 cycles, an update every 5: 10 × 54 + 2 × 30.
    assert result.projected_s(10, 5) == 600.0
    with pytest.raises(ValueError):
        result.projected_s(10, 0)


def test_from_cycle_skips_the_early_cycles(tmp_path):
    result = phases.breakdown(phases.read_rows(write(tmp_path / "loop.csv", ROWS), from_cycle=4))
    assert (result.first_cycle, result.cycles, result.updates, result.total_s) == (4, 2, 1, 133.0)
    with pytest.raises(ValueError, match="no cycles from 9"):
        phases.read_rows(str(tmp_path / "loop.csv"), from_cycle=9)


def test_a_csv_without_the_timing_columns_or_with_a_zero_plant_time_is_refused(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("cycle,E\n0,0.1\n")
    with pytest.raises(ValueError, match="missing columns time_mpc_s"):
        phases.read_rows(str(bad))
    rows = phases.read_rows(write(tmp_path / "zero.csv", [(0, 50.0, 0.0, 0.0, 55.0)]))
    with pytest.raises(ValueError, match="true-plant time"):
        phases.breakdown(rows)


def test_the_command_line_prints_the_table_and_the_projection(tmp_path, capsys):
    path = write(tmp_path / "loop.csv", ROWS)
    assert phases.main([path, "--project", "10", "--estimate-every", "5"]) == 0
    out = capsys.readouterr().out
    assert "cycles 0–5 (6 cycles, 1 estimator updates), 350 s in all" in out
    assert "| MPC | 287 s | 82 % | 46.5 s per cycle (40.0–60.0 s) | 17.5 |" in out
    assert "| estimator update | 30 s | 9 % | 30.0 s per update (30.0–30.0 s) | 15.0 |" in out
    assert "10 cycles from the medians (an update every 5) ≈ 0 h 10 min" in out
    assert phases.main([str(tmp_path / "missing.csv")]) == 1
    assert "diffmpc.phases:" in capsys.readouterr().err
