"""Drawing a task's world as an RGB image, and writing episodes as GIFs (Pillow)."""

from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from unn.envs.physics import BAR_LENGTH, BAR_RADIUS, LINK_RADIUS
from unn.files import atomic_write
from unn.robots.kinematics import BAR_ANGLE_OFFSET, joint_positions
from unn.robots.spec import ArmSpec

BACKGROUND = (245, 245, 240)
GROUND = (190, 185, 170)
LINK = (60, 90, 150)
JOINT = (30, 40, 60)
BAR = (200, 80, 40)
BALL = (230, 170, 20)
BEAM = (120, 70, 160)
TARGET = (40, 160, 90)


@dataclass
class Scene:
    """What to draw, in the task frame (m)."""

    arms: Sequence[tuple[ArmSpec, np.ndarray]] = ()
    """Each arm with its joint angles."""
    balls: Sequence[tuple[np.ndarray, float]] = ()
    """Centre and radius of each ball."""
    beams: Sequence[tuple[np.ndarray, float, float]] = ()
    """Pose (x, y, theta), length and radius of each free bar."""
    target: tuple[np.ndarray, float] | None = None
    """Target pose (x, y, theta) and length, drawn as an outline."""
    view: tuple[float, float, float, float] = field(default=(-1.6, 1.6, -0.3, 2.9))
    """x_min, x_max, y_min, y_max of the picture."""


def draw_scene(scene: Scene, size: int = 400) -> np.ndarray:
    """Render a `Scene` to an ``(size, size, 3)`` uint8 array."""
    x0, x1, y0, y1 = scene.view
    scale = size / max(x1 - x0, y1 - y0)

    def px(p: np.ndarray | Sequence[float]) -> tuple[float, float]:
        return ((float(p[0]) - x0) * scale, (y1 - float(p[1])) * scale)

    image = Image.new("RGB", (size, size), BACKGROUND)
    draw = ImageDraw.Draw(image)
    draw.rectangle([0, px((0, 0))[1], size, size], fill=GROUND)

    def segment(
        a: np.ndarray, b: np.ndarray, radius: float, colour: tuple[int, int, int], outline: bool = False
    ) -> None:
        width = max(1, round(2 * radius * scale))
        if outline:
            draw.line([px(a), px(b)], fill=colour, width=max(1, width // 3))
        else:
            draw.line([px(a), px(b)], fill=colour, width=width)
            for end in (a, b):
                cx, cy = px(end)
                r = width / 2
                draw.ellipse([cx - r, cy - r, cx + r, cy + r], fill=colour)

    def bar_ends(pose: np.ndarray | Sequence[float], length: float) -> tuple[np.ndarray, np.ndarray]:
        u = np.array([np.cos(pose[2]), np.sin(pose[2])]) * length / 2
        return np.asarray(pose[:2]) - u, np.asarray(pose[:2]) + u

    if scene.target is not None:
        pose, length = scene.target
        segment(*bar_ends(pose, length), 0.02, TARGET, outline=True)
    for arm, q in scene.arms:
        points = joint_positions(arm, q)
        for a, b in zip(points[:-1], points[1:], strict=True):
            segment(a, b, LINK_RADIUS, LINK)
        theta = float(np.sum(q)) + BAR_ANGLE_OFFSET
        segment(*bar_ends((*points[-1], theta), BAR_LENGTH), BAR_RADIUS, BAR)
        for p in points[:-1]:
            cx, cy = px(p)
            r = LINK_RADIUS * scale * 0.6
            draw.ellipse([cx - r, cy - r, cx + r, cy + r], fill=JOINT)
    for pose, length, radius in scene.beams:
        segment(*bar_ends(pose, length), radius, BEAM)
    for centre, radius in scene.balls:
        cx, cy = px(centre)
        r = radius * scale
        draw.ellipse([cx - r, cy - r, cx + r, cy + r], fill=BALL, outline=JOINT)
    return np.asarray(image)


def write_gif(frames: Sequence[np.ndarray], path: str | Path, fps: int = 25) -> Path:
    """Write frames as an animated GIF, atomically (a temp file renamed into place)."""
    if not frames:
        raise ValueError("no frames to write")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(f) for f in frames]
    buffer = io.BytesIO()
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
    atomic_write(path, buffer.getvalue())
    return path
