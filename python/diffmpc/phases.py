"""Where a swimmer closed loop's time goes, from the per-phase columns of its CSV.

``examples/swimmer_closed_loop.rs`` writes, per cycle, the wall seconds of the MPC solve
(``time_mpc_s``), of the true plant's one control step (``time_plant_s``), of the estimator
update (``time_estimation_s``, zero on cycles without one) and of the whole cycle
(``time_cycle_s``). This module turns them into the breakdown the results notes quote:

- per phase, the total, its share of the run, the median and range per cycle (per update for
  the estimator);
- the same medians in units of the true plant's forward of the same cycle, the yardstick that
  stays meaningful when the machine's speed drifts between runs (the true plant runs one
  4 000-step forward per cycle, the work the MPC's model repeats);
- "the rest": prediction, bookkeeping and the snapshot, the cycle less its three phases;
- a projection of an N-cycle run from the medians: N cycles without an update plus one update
  every M cycles.

From the command line, a Markdown table on stdout::

    python -m diffmpc.phases docs/results/swimmer_256_100cycles.csv --from-cycle 12
"""

from __future__ import annotations

import argparse
import csv
import statistics
import sys
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence

#: The CSV columns this module reads.
COLUMNS = ("cycle", "time_mpc_s", "time_plant_s", "time_estimation_s", "time_cycle_s")


@dataclass(frozen=True)
class Phase:
    """One phase's times over the cycles read (over the updates only, for the estimator)."""

    name: str
    total_s: float
    share: float
    count: int
    median_s: float
    min_s: float
    max_s: float
    #: The median of this phase's time divided by the same cycle's true-plant forward.
    median_forwards: float


@dataclass(frozen=True)
class Breakdown:
    first_cycle: int
    last_cycle: int
    cycles: int
    updates: int
    total_s: float
    phases: List[Phase]
    median_cycle_without_update_s: float
    mean_cycle_s: float

    def projected_s(self, cycles: int, estimate_every: int) -> float:
        """An N-cycle run from the medians: N cycles without an update plus N / M updates."""
        if cycles < 0 or estimate_every < 1:
            raise ValueError("cycles must be ≥ 0 and estimate_every ≥ 1")
        update = next(p for p in self.phases if p.name == "estimator update")
        return (cycles * self.median_cycle_without_update_s
                + (cycles // estimate_every) * update.median_s)


def read_rows(path: str, from_cycle: int = 0) -> List[Dict[str, float]]:
    """The CSV's timing columns as floats, for the cycles ≥ ``from_cycle``."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: missing columns {', '.join(missing)}")
        rows = [{c: float(row[c]) for c in COLUMNS} for row in reader]
    rows = [row for row in rows if row["cycle"] >= from_cycle]
    if not rows:
        raise ValueError(f"{path}: no cycles from {from_cycle} on")
    return rows


def _phase(name: str, times: List[float], forwards: List[float], total_s: float) -> Phase:
    if not times:
        return Phase(name, 0.0, 0.0, 0, 0.0, 0.0, 0.0, 0.0)
    return Phase(name, sum(times), sum(times) / total_s, len(times), statistics.median(times),
                 min(times), max(times), statistics.median(forwards))


def breakdown(rows: Sequence[Dict[str, float]]) -> Breakdown:
    """The per-phase breakdown of the cycles in ``rows`` (as ``read_rows`` returns them)."""
    if not rows:
        raise ValueError("no cycles")
    plant = [r["time_plant_s"] for r in rows]
    if min(plant) <= 0.0:
        raise ValueError("a cycle has no true-plant time: the forward yardstick is undefined")
    total = sum(r["time_cycle_s"] for r in rows)
    if total <= 0.0:
        raise ValueError("the cycles take no time")

    def per_forward(values, keep):
        return [v / p for v, p, k in zip(values, plant, keep) if k]

    every = [True] * len(rows)
    updated = [r["time_estimation_s"] > 0.0 for r in rows]
    mpc = [r["time_mpc_s"] for r in rows]
    update = [r["time_estimation_s"] for r, u in zip(rows, updated) if u]
    rest = [r["time_cycle_s"] - r["time_mpc_s"] - r["time_plant_s"] - r["time_estimation_s"]
            for r in rows]
    cycle = [r["time_cycle_s"] for r in rows]
    without_update = [c for c, u in zip(cycle, updated) if not u]
    phases = [
        _phase("MPC", mpc, per_forward(mpc, every), total),
        _phase("estimator update", update,
               per_forward([r["time_estimation_s"] for r in rows], updated), total),
        _phase("true plant", plant, [1.0] * len(plant), total),
        _phase("prediction, bookkeeping, snapshot", rest, per_forward(rest, every), total),
        _phase("whole cycle", cycle, per_forward(cycle, every), total),
    ]
    return Breakdown(
        first_cycle=int(rows[0]["cycle"]), last_cycle=int(rows[-1]["cycle"]), cycles=len(rows),
        updates=len(update), total_s=total, phases=phases,
        median_cycle_without_update_s=(statistics.median(without_update)
                                       if without_update else float("nan")),
        mean_cycle_s=total / len(rows))


def to_markdown(result: Breakdown, project_cycles: int = 100, estimate_every: int = 5) -> str:
    """The breakdown as a Markdown table, with its totals and the projection."""
    lines = [
        f"cycles {result.first_cycle}–{result.last_cycle} ({result.cycles} cycles, "
        f"{result.updates} estimator updates), {result.total_s:.0f} s in all",
        "",
        "| phase | total | share | median (range) | median in true-plant forwards |",
        "| --- | --- | --- | --- | --- |",
    ]
    for p in result.phases:
        unit = "per update" if p.name == "estimator update" else "per cycle"
        if p.count == 0:
            lines.append(f"| {p.name} | 0 s | 0 % | none | – |")
            continue
        lines.append(f"| {p.name} | {p.total_s:.0f} s | {100 * p.share:.0f} % | "
                     f"{p.median_s:.1f} s {unit} ({p.min_s:.1f}–{p.max_s:.1f} s) | "
                     f"{p.median_forwards:.1f} |")
    hours, minutes = divmod(round(result.projected_s(project_cycles, estimate_every) / 60), 60)
    lines += [
        "",
        f"median cycle without an update {result.median_cycle_without_update_s:.1f} s; "
        f"mean cycle {result.mean_cycle_s:.1f} s; {project_cycles} cycles from the medians "
        f"(an update every {estimate_every}) ≈ {hours} h {minutes:02d} min",
    ]
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m diffmpc.phases",
                                     description="Per-phase time breakdown of a swimmer "
                                                 "closed-loop CSV.")
    parser.add_argument("csv", help="the CSV written by examples/swimmer_closed_loop.rs")
    parser.add_argument("--from-cycle", type=int, default=0,
                        help="skip the cycles before this one (e.g. those that shared the machine)")
    parser.add_argument("--project", type=int, default=100,
                        help="the run length to project from the medians (default 100 cycles)")
    parser.add_argument("--estimate-every", type=int, default=5,
                        help="cycles per estimator update, for the projection (default 5)")
    args = parser.parse_args(argv)
    try:
        result = breakdown(read_rows(args.csv, args.from_cycle))
        print(to_markdown(result, args.project, args.estimate_every))
    except (OSError, ValueError) as error:
        print(f"diffmpc.phases: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
