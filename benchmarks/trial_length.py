"""Does a short run tell which runs end best? How long a tuning trial must be (issue 10).

A study whose trials train for fewer steps than the real budget assumes that the runs ahead early stay
ahead. This reads finished runs (`unn train` folders with metrics.csv and eval.json) and prints, for
each, the training success rate and mean return over the window before each ``--at`` step, beside its
final evaluation; then, over all runs and per ``--group``, the Spearman rank correlation between each
early measure and the final successes (1: a short trial ranks the runs as the full budget does; near 0
or below: it ranks them by chance or wrongly).

    python benchmarks/trial_length.py RUN... [--at 2e6 3e6] [--window 2e5] [--group notice baseline]
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np


def read_metrics(metrics: Path) -> np.ndarray:
    """``(rows, 3)``: step, training success rate and mean return of each metrics.csv row."""
    with metrics.open() as f:
        return np.array(
            [[float(r["step"]), float(r["success_rate"]), float(r["return_mean"])] for r in csv.DictReader(f)]
        )


def early(metrics: np.ndarray, step: float, window: float, name: str) -> tuple[float, float]:
    """Mean training success rate and mean return over the rows in (step - window, step]."""
    rows = metrics[(metrics[:, 0] > step - window) & (metrics[:, 0] <= step)]
    if not len(rows):
        raise SystemExit(f"{name}: no row between steps {step - window:g} and {step:g}")
    return float(rows[:, 1].mean()), float(rows[:, 2].mean())


def spearman(a: list[float], b: list[float]) -> float:
    """Rank correlation (ties broken by order: these measures are continuous)."""
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--at", nargs="+", type=float, default=[2e6, 3e6], help="early steps to read")
    parser.add_argument("--window", type=float, default=2e5, help="env steps averaged before each --at step")
    parser.add_argument("--group", nargs="*", default=[], help="also correlate within runs whose folder name starts so")
    args = parser.parse_args()
    for run in args.runs:
        if not ((run / "metrics.csv").is_file() and (run / "eval.json").is_file()):
            parser.error(f"{run}: not a finished `unn train` run folder (needs metrics.csv and eval.json)")
    table = []
    for run in args.runs:
        final = json.loads((run / "eval.json").read_text())["successes"]
        metrics = read_metrics(run / "metrics.csv")
        table.append((run.name, [early(metrics, s, args.window, str(run)) for s in args.at], final))
    head = "  ".join(f"success@{s:g} return@{s:g}" for s in args.at)
    print(f"{'run':24s} {head}  final successes")
    for name, measures, final in table:
        cells = "  ".join(
            f"{rate:>13.3f} {ret:>{len(f'return@{s:g}')}.0f}" for s, (rate, ret) in zip(args.at, measures, strict=True)
        )
        print(f"{name:24s} {cells}  {final}")
    groups = [("all", table)] + [(g, [t for t in table if t[0].startswith(g)]) for g in args.group]
    for label, rows in groups:
        finals = [float(t[2]) for t in rows]
        cells = []
        for k, s in enumerate(args.at):
            rates, rets = [t[1][k][0] for t in rows], [t[1][k][1] for t in rows]
            cells.append(f"success@{s:g} {spearman(rates, finals):+.2f}, return@{s:g} {spearman(rets, finals):+.2f}")
        print(f"Spearman vs final, {label} ({len(rows)} runs): " + "; ".join(cells))


if __name__ == "__main__":
    main()
