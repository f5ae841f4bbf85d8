"""Learning-curve figures (the paper's Figs. 5, 6 and 8) from the runs' ``metrics.csv``, and recovery curves.

Each curve of `write_figure` is one policy trained with several seeds: its ``return_mean`` (the mean
cumulative reward of the episodes that ended in an iteration) against the env step, averaged over
seeds, with the min-max band over seeds shaded. It reads run folders only, so it draws any runs'
curves, not only ``unn reproduce``'s. `write_recovery_figure` draws `unn adapt`'s recovery curves:
successes on the presets against the env steps on a changed robot. The numbers plotted are always
also written as CSV.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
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
    plt = _pyplot()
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
    return rows, _save(fig, rows, ["curve", "step", "mean", "std", "min", "max", "seeds"], out / name)


def _pyplot() -> Any:
    """matplotlib's pyplot on the file-only Agg backend (no display here, nor on a cluster node)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, rows: list[dict[str, Any]], columns: list[str], stem: Path) -> list[Path]:
    """``<stem>.png`` (the figure, closed) and ``<stem>.csv`` (``rows``, the numbers plotted), atomically."""
    plt = _pyplot()
    png, csv_path = stem.with_name(stem.name + ".png"), stem.with_name(stem.name + ".csv")
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    atomic_write(png, buffer.getvalue())
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write(csv_path, text.getvalue())
    return [png, csv_path]


# ---------------------------------------------------------------------- recovery curves
@dataclass
class RecoveryPanel:
    """One changed robot in a recovery figure."""

    title: str
    target: float | None
    """The successes to reach (95 % of those before the change), drawn as a line; None: no target."""
    levels: dict[str, float]
    """Horizontal reference lines by label: the deployed policy's successes before and after the change."""
    curves: dict[str, list[list[tuple[float, float]]]]
    """Per recovery, one curve per seed: (env steps on the changed robot, successes) in training order.
    A curve of one point (the S bases' babbling budget) is drawn as a marker."""


def write_recovery_figure(
    name: str, title: str, panels: list[RecoveryPanel], out: Path
) -> tuple[list[dict[str, Any]], list[Path]]:
    """``<name>.png`` (one panel per changed robot, every seed's curve drawn, env steps on a log axis) and
    ``<name>.csv`` (one line per point) in ``out``. Returns the CSV rows and the files written."""
    plt = _pyplot()
    out.mkdir(parents=True, exist_ok=True)
    columns = min(len(panels), 5)
    lines = math.ceil(len(panels) / columns)
    labels = list(dict.fromkeys(label for panel in panels for label in panel.curves))
    legend_columns = 2 if columns < 3 else 4
    legend_height = 0.19 * math.ceil((len(labels) + 3) / legend_columns) + 0.2  # inches: curves, levels, target
    width, height = max(7.0, 3.4 * columns + 0.6), 2.8 * lines + 0.6 + legend_height
    fig, axes = plt.subplots(lines, columns, figsize=(width, height), dpi=110, squeeze=False, sharey=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    rows: list[dict[str, Any]] = []
    for ax, panel in zip(axes.flat, panels, strict=False):
        for (label, level), style in zip(panel.levels.items(), ("--", ":"), strict=False):
            ax.axhline(level, color="black", linestyle=style, linewidth=0.9, label=label)
        if panel.target is not None:
            ax.axhline(panel.target, color="tab:red", linestyle="-.", linewidth=0.9, label="95 % of before")
        for label, seeds in panel.curves.items():
            color = colors[labels.index(label) % len(colors)]
            for seed, curve in enumerate(seeds):
                steps, successes = zip(*curve, strict=True) if curve else ((), ())
                ax.plot(steps, successes, color=color, marker="o", markersize=3, linewidth=1.2,
                        label=label if seed == 0 else None)  # fmt: skip
                rows += [
                    {"panel": panel.title, "curve": label, "seed": seed, "step": x, "successes": y} for x, y in curve
                ]
        ax.set_xscale("log")
        ax.set_title(panel.title, fontsize=8)
        ax.grid(alpha=0.3)
        ax.set_xlabel("env steps on the changed robot", fontsize=8)
    for ax in axes.flat[len(panels) :]:
        ax.set_visible(False)
    for ax in axes[:, 0]:
        ax.set_ylabel("successes on the presets", fontsize=8)
    legend: dict[str, Any] = {}  # one entry per label over all panels (a panel may lack a curve)
    for ax in axes.flat:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            legend.setdefault(label, handle)
    fig.legend(list(legend.values()), list(legend), loc="lower center", ncols=legend_columns, fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, legend_height / height, 1, 1))
    return rows, _save(fig, rows, ["panel", "curve", "seed", "step", "successes"], out / name)
