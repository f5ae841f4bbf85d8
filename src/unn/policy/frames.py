"""Task-frame features: what a notice sees of the task from where each bar is.

A notice's input ``s'`` gives every bar's pose and twist and the task's object (the catcher's ball,
the double-catcher's beam) in the world frame. A notice with a *frame* also sees, computed from
``s'`` alone (so they stay robot-independent):

* per robot: the object's position and velocity relative to the bar's (world-frame differences,
  expressed in the bar's frame; the bar's own turning is not subtracted), and (if
  the object has an orientation) its angle relative to the bar as cos, sin;
* once: the target's position relative to the object, in the world frame, and (if both have one)
  the angle from the object to the target as cos, sin.

They are the quantities a hand-written controller would compute first; the notice could learn them
from ``s'``. Measured on the double-catcher, they did not make its catch reliable (README, issue 10),
so no task turns them on by default (`--network.task-frame` does).
Written in torch with products only (no atan2), so an exported notice computes them in ONNX too.
"""

from __future__ import annotations

import torch

from unn.bases.interface import FEATURES

BAR = {name: FEATURES.index(name) for name in ("bar_x", "bar_y", "bar_cos", "bar_sin", "bar_vx", "bar_vy")}


def frame_names(frame: tuple[str, ...], n_robots: int, task_obs: tuple[str, ...]) -> tuple[str, ...]:
    """The names of the features ``frame`` (``(object,)`` or ``(object, target)``) adds, in order;
    a frame whose object or target is not in ``task_obs`` is a ValueError."""
    if not frame:
        return ()
    obj, target = frame[0], frame[1] if len(frame) > 1 else ""
    missing = [n for n in (f"{obj}_x", f"{obj}_y", f"{obj}_vx", f"{obj}_vy") if n not in task_obs]
    if target:
        missing += [n for n in (f"{target}_x", f"{target}_y") if n not in task_obs]
    if missing:
        raise ValueError(f"task frame {frame}: the task observation has no {', '.join(missing)}")
    oriented = _oriented(obj, task_obs)
    names: list[str] = []
    for k in range(n_robots):
        names += [f"{obj}_in_bar{k}_{q}" for q in ("x", "y", "vx", "vy")]
        names += [f"{obj}_in_bar{k}_{q}" for q in ("cos", "sin")] if oriented else []
    if target:
        names += [f"{target}_from_{obj}_{q}" for q in ("x", "y")]
        names += (
            [f"{target}_from_{obj}_{q}" for q in ("cos", "sin")] if oriented and _oriented(target, task_obs) else []
        )
    return tuple(names)


def frame_features(
    s_prime: torch.Tensor, frame: tuple[str, ...], n_robots: int, task_obs: tuple[str, ...]
) -> torch.Tensor:
    """The features `frame_names` names, for inputs ``s' = [s'_1, ..., s'_k, s_t]`` of shape ``(B, ...)``."""
    obj, target = frame[0], frame[1] if len(frame) > 1 else ""
    task = s_prime[..., n_robots * len(FEATURES) :]

    def entry(name: str) -> torch.Tensor:
        return task[..., task_obs.index(name)]

    ox, oy, ovx, ovy = (entry(f"{obj}_{q}") for q in ("x", "y", "vx", "vy"))
    oriented = _oriented(obj, task_obs)
    out: list[torch.Tensor] = []
    for k in range(n_robots):
        bar = s_prime[..., k * len(FEATURES) : (k + 1) * len(FEATURES)]
        c, s = bar[..., BAR["bar_cos"]], bar[..., BAR["bar_sin"]]
        dx, dy = ox - bar[..., BAR["bar_x"]], oy - bar[..., BAR["bar_y"]]
        vx, vy = ovx - bar[..., BAR["bar_vx"]], ovy - bar[..., BAR["bar_vy"]]
        out += [c * dx + s * dy, c * dy - s * dx, c * vx + s * vy, c * vy - s * vx]  # rotated by -bar angle
        if oriented:
            oc, os_ = entry(f"{obj}_cos"), entry(f"{obj}_sin")
            out += [oc * c + os_ * s, os_ * c - oc * s]  # cos, sin of (object angle - bar angle)
    if target:
        out += [entry(f"{target}_x") - ox, entry(f"{target}_y") - oy]
        if oriented and _oriented(target, task_obs):
            oc, os_, tc, ts = (entry(n) for n in (f"{obj}_cos", f"{obj}_sin", f"{target}_cos", f"{target}_sin"))
            out += [tc * oc + ts * os_, ts * oc - tc * os_]  # cos, sin of (target angle - object angle)
    return torch.stack(out, dim=-1)


def _oriented(prefix: str, task_obs: tuple[str, ...]) -> bool:
    return f"{prefix}_cos" in task_obs and f"{prefix}_sin" in task_obs
