"""Learning-curve figures (the paper's Figs. 5, 6 and 8) from the runs' ``metrics.csv``.

Each curve is one policy trained with several seeds: its ``return_mean`` (the mean cumulative
reward of the episodes that ended in an iteration) against the env step, averaged over seeds,
with the min-max band over seeds shaded. The numbers plotted are also written as CSV. It reads
run folders only, so it draws any runs' curves, not only ``unn reproduce``'s.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

import numpy as np

from unn.files import atomic_write


def read_curve(run_dir: Path, key: str = "return_mean") -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of one run's ``metrics.csv``; iterations where no episode ended are dropped."""
    path = run_dir / "metrics.csv"
    if not path.is_file():
        raise ValueError(f"{run_dir} has no metrics.csv: not a finished training run")
    with path.open() as f:
        rows = list(csv.DictReader(f))
    steps = np.array([float(r["step"]) for r in rows])
    values = np.array([float(r[key]) for r in rows])
    keep = np.isfinite(values)
    return steps[keep], values[keep]


def seed_band(curves: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, np.ndarray]:
    """Mean, std, min and max over seeds, on the first seed's steps (others interpolated onto them)."""
    curves = [c for c in curves if c[0].size]
    if not curves:
        raise ValueError("no finished episodes in any run: the training budget is too small to draw a curve")
    grid = curves[0][0]
    stack = np.stack([np.interp(grid, steps, values) for steps, values in curves])
    return {
        "step": grid,
        "mean": stack.mean(axis=0),
        "std": stack.std(axis=0, ddof=1) if len(stack) > 1 else np.zeros(grid.size),
        "min": stack.min(axis=0),
        "max": stack.max(axis=0),
    }


def write_figure(
    name: str, title: str, curves: dict[str, list[Path]], out: Path
) -> tuple[list[dict[str, Any]], list[Path]]:
    """``<name>.png`` and ``<name>.csv`` (one line per curve and step) in ``out``: one curve per entry of
    ``curves``, a label and the run folders of its seeds. Returns the CSV rows and the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    seeds = {len(runs) for runs in curves.values()}
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    for label, runs in curves.items():
        band = seed_band([read_curve(run) for run in runs])
        (line,) = ax.plot(band["step"], band["mean"], label=label)
        ax.fill_between(band["step"], band["min"], band["max"], color=line.get_color(), alpha=0.2, linewidth=0)
        rows += [
            {"curve": label, **{k: float(v[i]) for k, v in band.items()}, "seeds": len(runs)}
            for i in range(band["step"].size)
        ]
    ax.set_xlabel("env steps")
    ax.set_ylabel("cumulative reward per episode")
    ax.set_title(title, fontsize=10)
    over = f"{seeds.pop()} seeds" if len(seeds) == 1 else "seeds"
    ax.legend(title=f"mean, min-max over {over}", fontsize=8, title_fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    png = out / f"{name}.png"
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    atomic_write(png, buffer.getvalue())

    text = io.StringIO()
    writer = csv.DictWriter(
        text, fieldnames=["curve", "step", "mean", "std", "min", "max", "seeds"], lineterminator="\n"
    )
    writer.writeheader()
    writer.writerows(rows)
    csv_path = out / f"{name}.csv"
    atomic_write(csv_path, text.getvalue())
    return rows, [png, csv_path]
