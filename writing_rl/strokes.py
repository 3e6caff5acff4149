"""Target strokes: the paper's trained shapes as paths on the paper, sampled in time.

A `Stroke` is a polyline in the paper plane (m, relative to where the pen tip starts) with the
arc length it is scaled to. `sample_stroke` walks it at constant speed and gives the target
position and velocity at the policy rate (Sec. IV-B.1: x_tg, v_tg).

Perimeters are Table I's: small circle 0.094 m, big circle 0.126 m, heart 0.093 m, figure-eight
0.122 m, spiral 0.631 m. The table prints 0.004 m for the straight line; that looks like a
misprint: a 4 mm line would be a dot in Fig. 5(a) and its reported y error (1.726 mm) would be
43% of its length. We use 0.040 m, a line across the ~5 cm range where tracking stays good
(Sec. V-A).

The default speed draws the small circle in 140 policy steps at 50 Hz (2.8 s), as the paper's
ablation does (Sec. V-B.1): 0.094 m / 2.8 s = 0.0336 m/s.

Digits and text (hershey-fonts) are still to come (issue 3).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from writing_rl.errors import ParameterError

DEFAULT_SPEED = 0.094 / (140 / 50.0)  # m/s: the small circle in 140 steps at 50 Hz
_DENSE = 4001  # points of a shape's defining polyline


@dataclass(frozen=True)
class Stroke:
    """A path of `points` [M, 2] (m, paper frame, starting at the origin) and its length (m)."""

    name: str
    points: np.ndarray

    @property
    def length(self) -> float:
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())


def _scaled(name: str, curve: Callable[[np.ndarray], np.ndarray], t_end: float, length: float):
    t = np.linspace(0.0, t_end, _DENSE)
    pts = curve(t)
    pts = pts - pts[0]
    raw = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
    return Stroke(name, pts * (length / raw))


def _circle(t: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(t), np.sin(t)], axis=1)


def _heart(t: np.ndarray) -> np.ndarray:
    # the classic heart curve, started at its top cusp
    x = 16 * np.sin(t) ** 3
    y = 13 * np.cos(t) - 5 * np.cos(2 * t) - 2 * np.cos(3 * t) - np.cos(4 * t)
    return np.stack([x, y], axis=1)


def _eight(t: np.ndarray) -> np.ndarray:
    # lemniscate of Gerono, through its crossing point at t = 0
    return np.stack([np.sin(t), np.sin(t) * np.cos(t)], axis=1)


def _spiral(t: np.ndarray) -> np.ndarray:
    # Archimedean spiral r = theta, outwards from the centre, 8 turns
    return np.stack([t * np.cos(t), t * np.sin(t)], axis=1)


def _line(t: np.ndarray) -> np.ndarray:
    return np.stack([t, np.zeros_like(t)], axis=1)


SHAPES: dict[str, Callable[[], Stroke]] = {
    "circle_small": lambda: _scaled("circle_small", _circle, 2 * math.pi, 0.094),
    "circle_big": lambda: _scaled("circle_big", _circle, 2 * math.pi, 0.126),
    "line": lambda: _scaled("line", _line, 1.0, 0.040),
    "heart": lambda: _scaled("heart", _heart, 2 * math.pi, 0.093),
    "eight": lambda: _scaled("eight", _eight, 2 * math.pi, 0.122),
    "spiral": lambda: _scaled("spiral", _spiral, 8 * 2 * math.pi, 0.631),
}
"""The trained shapes of Table I / Fig. 5(a), by name."""


def make_stroke(name: str) -> Stroke:
    try:
        return SHAPES[name]()
    except KeyError:
        raise ParameterError(f"unknown stroke {name!r}: expected one of {sorted(SHAPES)}") from None


def sample_stroke(
    stroke: Stroke, speed: float = DEFAULT_SPEED, rate_hz: float = 50.0
) -> tuple[np.ndarray, np.ndarray]:
    """Target position [T, 2] (m) and velocity [T, 2] (m/s) at `rate_hz`, constant speed.

    Sample k is the point at arc length min(k dt speed, length); T covers the whole stroke
    (the last sample is its end). Velocity is the path tangent times the speed (0 at the end).
    """
    if not (speed > 0 and math.isfinite(speed)):
        raise ParameterError(f"stroke speed = {speed!r} must be a positive number of m/s")
    seg = np.linalg.norm(np.diff(stroke.points, axis=0), axis=1)
    s_knots = np.concatenate([[0.0], np.cumsum(seg)])
    total = s_knots[-1]
    n = int(math.ceil(total / (speed / rate_hz))) + 1
    s = np.minimum(np.arange(n) * (speed / rate_hz), total)
    pos = np.stack([np.interp(s, s_knots, stroke.points[:, i]) for i in range(2)], axis=1)
    k = np.clip(np.searchsorted(s_knots, s, side="right") - 1, 0, len(seg) - 1)
    tangent = np.diff(stroke.points, axis=0)[k] / np.maximum(seg[k], 1e-12)[:, None]
    vel = tangent * speed
    vel[s >= total] = 0.0
    return pos, vel


def plot_strokes(path, names: list[str] | None = None) -> None:
    """A PNG of the built-in strokes' target paths (mm), start marked, one panel each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = sorted(SHAPES) if names is None else names
    fig, axes = plt.subplots(1, len(names), figsize=(3.0 * len(names), 3.2))
    for ax, name in zip(np.atleast_1d(axes), names, strict=True):
        stroke = make_stroke(name)
        pts = stroke.points * 1000
        ax.plot(pts[:, 0], pts[:, 1], color="tab:red", lw=1.2)
        ax.plot(0, 0, "o", color="tab:green", ms=4)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"{name}\n{stroke.length:.3f} m", fontsize=9)
        ax.set_xlabel("x / mm", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
