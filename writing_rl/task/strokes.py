"""Target strokes: the paper's trained shapes, the digits and any text, sampled in time.

A `Stroke` is one or more pen-down polylines ("paths") in the paper plane (m, relative to
where the pen tip starts). `sample_stroke` walks it at constant speed and gives a
`Trajectory`: the target position and velocity at the policy rate (Sec. IV-B.1: x_tg, v_tg)
and whether the pen should be on the paper. Between paths the pen lifts: the target holds
for `lift_time`, travels straight to the next path's start at the same speed, and holds for
`lower_time` while the wrist brings the pen down again.

Perimeters are Table I's: small circle 0.094 m, big circle 0.126 m, heart 0.093 m, figure-eight
0.122 m, spiral 0.631 m. The table prints 0.004 m for the straight line; that looks like a
misprint: a 4 mm line would be a dot in Fig. 5(a) and its reported y error (1.726 mm) would be
43% of its length. We use 0.040 m, a line across the ~5 cm range where tracking stays good
(Sec. V-A).

Digits "0"-"9" and arbitrary text (`text_stroke`) come from the Hershey single-line fonts
(`hershey-fonts`), scaled to a glyph height (default 15 mm) and, if needed, further down so the
whole string fits in `max_extent` (default 40 mm: Sec. V-A reports tracking degrading past about
5 cm), centred on the start point; their trajectories begin with a pen-up move to the first
path.

The default speed draws the small circle in 140 policy steps at 50 Hz (2.8 s), as the paper's
ablation does (Sec. V-B.1): 0.094 m / 2.8 s = 0.0336 m/s.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from writing_rl.errors import ParameterError

DEFAULT_SPEED = 0.094 / (140 / 50.0)  # m/s: the small circle in 140 steps at 50 Hz
GLYPH_SIZE = 0.015
"""m: the cap height of the digits, of text strokes and of `inhand write`'s glyphs."""
_DENSE = 4001  # points of a shape's defining polyline


def _path_length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


@dataclass(frozen=True)
class Stroke:
    """Pen-down `paths`, each [M_i, 2] (m, paper frame), drawn in order with lifts between."""

    name: str
    paths: tuple[np.ndarray, ...]

    @property
    def length(self) -> float:
        """The drawn (pen-down) length (m)."""
        return sum(_path_length(p) for p in self.paths)

    @property
    def points(self) -> np.ndarray:
        """All paths' points in drawing order [M, 2] (m)."""
        return np.concatenate(self.paths)


@dataclass(frozen=True)
class Trajectory:
    """A stroke sampled at `rate_hz`: target position [T, 2] (m), velocity [T, 2] (m/s),
    pen down [T] (bool; False while lifted between paths), and when the wrist should bring
    the pen down, `wrist_down` [T] (pen down, and the `lower_time` hold before it)."""

    name: str
    pos: np.ndarray
    vel: np.ndarray
    pen_down: np.ndarray
    wrist_down: np.ndarray
    rate_hz: float

    def __len__(self) -> int:
        return len(self.pos)


def _scaled(name: str, curve: Callable[[np.ndarray], np.ndarray], t_end: float, length: float):
    t = np.linspace(0.0, t_end, _DENSE)
    pts = curve(t)
    pts = pts - pts[0]
    return Stroke(name, (pts * (length / _path_length(pts)),))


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


def _segments(name: str, segments_mm: list[tuple[tuple[float, float], tuple[float, float]]]):
    paths = tuple(np.linspace(np.array(a) * 1e-3, np.array(b) * 1e-3, 200) for a, b in segments_mm)
    return Stroke(name, paths)


PRACTICE: dict[str, Callable[[], Stroke]] = {
    "dashes": lambda: _segments(
        "dashes", [((0, 0), (-15, 0)), ((5, 10), (5, -10)), ((10, -5), (22, 7))]
    ),
    "plus": lambda: _segments("plus", [((-12, 0), (12, 0)), ((0, 12), (0, -12))]),
    "square": lambda: _segments(
        "square",
        [
            ((-12, -12), (12, -12)),
            ((12, -12), (12, 12)),
            ((12, 12), (-12, 12)),
            ((-12, 12), (-12, -12)),
        ],
    ),  # fmt: skip
    "star": lambda: _segments(
        "star",
        [((-15, 0), (15, 0)), ((-11, -11), (11, 11)), ((0, 15), (0, -15)), ((11, -11), (-11, 11))],
    ),
}
"""Practice strokes with pen lifts (several paths) in every direction: neither digits nor
text, for a policy that must lift the pen and write what it never trained on."""


DIGITS = tuple(str(d) for d in range(10))
"""The digits of Fig. 5(b), written with the Hershey font `futural` (never trained on)."""

TEXT_PREFIX = "text:"


GLYPH_PREFIX = "glyph:"
"""The name of one character of a line (`glyph_line`)."""


def is_glyph(stroke: Stroke) -> bool:
    """A digit, a text stroke or a glyph of a line (what `TaskConfig.glyph_speed` paces),
    not a shape or a practice stroke."""
    name = stroke.name
    return name in DIGITS or name.startswith((TEXT_PREFIX, GLYPH_PREFIX))


def make_stroke(name: str) -> Stroke:
    """A built-in shape (`SHAPES`), a practice stroke (`PRACTICE`), a digit "0"-"9", or
    `text:<any string>`."""
    if name in SHAPES:
        return SHAPES[name]()
    if name in PRACTICE:
        return PRACTICE[name]()
    if name in DIGITS:
        return text_stroke(name, name=name)
    if name.startswith(TEXT_PREFIX):
        return text_stroke(name[len(TEXT_PREFIX) :])
    raise ParameterError(
        f"unknown stroke {name!r}: expected one of {sorted(SHAPES) + sorted(PRACTICE)}, "
        "a digit 0-9, "
        f"or '{TEXT_PREFIX}<text>'"
    )


def centred(stroke: Stroke) -> Stroke:
    """The stroke moved so that its bounding box is centred on the origin (where the pen
    starts): `sample_stroke` then begins with a pen-up move to its first point. A shape drawn
    from its own first point (a circle from its rightmost point) needs twice the reach."""
    pts = stroke.points
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    return Stroke(stroke.name, tuple(p - centre for p in stroke.paths))


def _font(font: str):
    """A loaded Hershey font, its cap height and its baseline (the bottom of "H"), in font
    units (the font's y axis points down)."""
    from HersheyFonts import HersheyFonts

    fonts = HersheyFonts()
    if font not in fonts.default_font_names:
        raise ParameterError(
            f"unknown Hershey font {font!r}: expected one of {sorted(fonts.default_font_names)}"
        )
    fonts.load_default_font(font)
    cap = [pt for line in fonts.strokes_for_text("H") for pt in line]
    top, bottom = min(p[1] for p in cap), max(p[1] for p in cap)
    return fonts, bottom - top, bottom


def text_stroke(
    text: str,
    *,
    font: str = "futural",
    height: float = GLYPH_SIZE,
    max_extent: float = 0.040,
    name: str | None = None,
) -> Stroke:
    """`text` in a Hershey single-line font: cap height `height` (m), scaled down further if
    the string's bounding box exceeds `max_extent` (m) either way, centred on the origin.
    Paths are in reading order (glyph by glyph, left to right)."""
    if not text.strip():
        raise ParameterError(f"text stroke {text!r} has nothing to write")
    fonts, cap_height, _ = _font(font)
    paths = []
    for line in fonts.strokes_for_text(text):
        pts = np.array(line, dtype=float) * [1.0, -1.0]  # the font's y axis points down
        keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 0])
        if keep.sum() >= 2:
            paths.append(pts[keep])
    if not paths:
        raise ParameterError(f"text stroke {text!r}: the font {font!r} has no strokes for it")
    allpts = np.concatenate(paths)
    lo, hi = allpts.min(axis=0), allpts.max(axis=0)
    scale = height / cap_height
    scale = min(scale, max_extent / max(float((hi - lo).max()), 1e-12))
    centre = 0.5 * (lo + hi)
    return Stroke(name or f"{TEXT_PREFIX}{text}", tuple((p - centre) * scale for p in paths))


@dataclass(frozen=True)
class Glyph:
    """One character of a line of text: its pen-down paths centred on their bounding box
    (`stroke`, m) and where that centre sits on the line (`centre` [2], m, the line's frame:
    x along the line from the first glyph's left edge, y up from the baseline; on a page of
    several lines, `glyph_lines`, from the first line's baseline) and the line it is on
    (`line`, 0 the first)."""

    char: str
    stroke: Stroke
    centre: np.ndarray
    line: int = 0


def glyph_line(text: str, *, size: float = GLYPH_SIZE, font: str = "futural") -> list[Glyph]:
    """`text` as one line of glyphs in a Hershey single-line font at cap height `size` (m),
    glyph by glyph (spaces advance the line and draw nothing), for a writer that moves the
    hand along the line and writes each glyph where the fingers reach best: every glyph is
    centred on the origin, and `centre` says where it belongs. No squeezing: a long word is
    as long as it is."""
    if not (math.isfinite(size) and size > 0):
        raise ParameterError(f"glyph size = {size!r} must be a positive number of m")
    if not text.strip():
        raise ParameterError(f"text {text!r} has nothing to write")
    fonts, cap_height, baseline = _font(font)
    scale = size / cap_height
    glyphs, drawn = [], 0
    for k, char in enumerate(text):
        lines = list(fonts.strokes_for_text(text[: k + 1]))
        new, drawn = lines[drawn:], len(lines)  # a prefix's strokes end with this glyph's
        paths = []
        for line in new:
            pts = (np.array(line, dtype=float) - [0.0, baseline]) * [scale, -scale]
            keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 0])
            if keep.sum() >= 2:
                paths.append(pts[keep])
        if not paths:
            continue
        allpts = np.concatenate(paths)
        centre = 0.5 * (allpts.min(axis=0) + allpts.max(axis=0))
        stroke = Stroke(f"{GLYPH_PREFIX}{char}", tuple(p - centre for p in paths))
        glyphs.append(Glyph(char, stroke, centre))
    if not glyphs:
        raise ParameterError(f"text {text!r}: the font {font!r} has no strokes for it")
    x0 = min(float(np.concatenate(g.stroke.paths)[:, 0].min() + g.centre[0]) for g in glyphs)
    return [Glyph(g.char, g.stroke, g.centre - [x0, 0.0]) for g in glyphs]


LINE_PITCH = 2.0
"""Baseline to baseline of consecutive lines (`glyph_lines`), in cap heights: the font's
descenders (p, g, y) reach about a third of a cap height below the baseline, and a picture's
marks under each glyph (`writing_rl.learn.write.plot_text`) take a little under half."""


def _short(text: str, most: int = 40) -> str:
    """`text`, cut to its first `most` characters for a message."""
    return text if len(text) <= most else text[: most - 3] + "..."


def _line_width(glyphs: list[Glyph]) -> float:
    """m from the first glyph's left edge to the last one's right edge."""
    right = max(float(np.concatenate(g.stroke.paths)[:, 0].max() + g.centre[0]) for g in glyphs)
    return right  # `glyph_line` puts the first glyph's left edge at x = 0


def glyph_lines(
    text: str,
    *,
    size: float = GLYPH_SIZE,
    width: float,
    depth: float,
    font: str = "futural",
) -> list[Glyph]:
    """`text` laid out as a page of lines at most `width` (m) wide, for a writer whose arm
    reaches `width` along a line and `depth` (m) down the page: words wrap to the next line
    (their spaces draw nothing; a word wider than a line alone breaks between its glyphs), and
    line k's baseline is `k * LINE_PITCH * size` below the first's. Each glyph as
    `glyph_line`'s: centred on the origin, its `centre` [2] (m) where it belongs on the page
    (x from the lines' left edge, y up from the first line's baseline). Refused
    (`ParameterError`, saying how much is needed) when the lines need more than `depth`."""
    if not (math.isfinite(width) and width > 0 and math.isfinite(depth) and depth >= 0):
        raise ParameterError(f"line width {width!r} m / page depth {depth!r} m: expected > 0")
    glyph_line(text, size=size, font=font)  # refuses empty text and sizes, by name
    lines: list[str] = []
    for word in text.split():
        trial = f"{lines[-1]} {word}" if lines else word
        if lines and _line_width(glyph_line(trial, size=size, font=font)) <= width:
            lines[-1] = trial
            continue
        while word:  # the word starts a line; one too wide for a line breaks
            cut = len(word)
            while cut > 1 and _line_width(glyph_line(word[:cut], size=size, font=font)) > width:
                cut -= 1
            lines.append(word[:cut])
            word = word[cut:]
    pitch = LINE_PITCH * size
    if (len(lines) - 1) * pitch > depth:
        raise ParameterError(
            f"text {_short(text)!r} needs {len(lines)} lines of {1000 * width:.0f} mm at "
            f"{1000 * size:.0f} mm glyphs, {1000 * (len(lines) - 1) * pitch:.0f} mm down the "
            f"page: the arm reaches {1000 * depth:.0f} mm; write less or smaller"
        )
    page = []
    for k, line in enumerate(lines):
        page += [
            Glyph(g.char, g.stroke, g.centre + [0.0, -k * pitch], line=k)
            for g in glyph_line(line, size=size, font=font)
        ]
    return page


def _walk(points: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every `step` (m) of arc length along a polyline, its end included, and the unit
    tangents there ([K, 2] each)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s_knots = np.concatenate([[0.0], np.cumsum(seg)])
    total = s_knots[-1]
    n = int(math.ceil(total / step - 1e-9)) + 1
    s = np.minimum(np.arange(n) * step, total)
    pos = np.stack([np.interp(s, s_knots, points[:, i]) for i in range(2)], axis=1)
    k = np.clip(np.searchsorted(s_knots, s, side="right") - 1, 0, len(seg) - 1)
    tangent = np.diff(points, axis=0)[k] / np.maximum(seg[k], 1e-12)[:, None]
    return pos, tangent


def sample_stroke(
    stroke: Stroke,
    speed: float = DEFAULT_SPEED,
    rate_hz: float = 50.0,
    *,
    lift_time: float = 0.3,
    lower_time: float = 0.6,
) -> Trajectory:
    """The stroke at constant `speed` (m/s), sampled at `rate_hz`.

    Pen-down samples lie every speed/rate_hz of arc length along each path, its end included
    (velocity: tangent x speed, 0 at a path's end). A pen-up move starts at the origin if the
    first path does not, and joins consecutive paths: `lift_time` (s) at rest, a straight move
    at `speed`, `lower_time` at rest at the next path's start.
    """
    if not (speed > 0 and math.isfinite(speed)):
        raise ParameterError(f"stroke speed = {speed!r} must be a positive number of m/s")
    for key, v in (("lift_time", lift_time), ("lower_time", lower_time)):
        if not (v >= 0 and math.isfinite(v)):
            raise ParameterError(f"{key} = {v!r} must be >= 0 s")
    step = speed / rate_hz
    parts: list[tuple[np.ndarray, np.ndarray, bool, np.ndarray]] = []

    def pen_up(a: np.ndarray, b: np.ndarray) -> None:
        hold_a = np.repeat(a[None], int(round(lift_time * rate_hz)), axis=0)
        hold_b = np.repeat(b[None], int(round(lower_time * rate_hz)), axis=0)
        travel = np.empty((0, 2))
        tangent = np.empty((0, 2))
        if np.linalg.norm(b - a) > 0:
            travel, tangent = _walk(np.stack([a, b]), step)
            travel, tangent = travel[1:-1], tangent[1:-1]  # ends are the holds
        pos = np.concatenate([hold_a, travel, hold_b])
        vel = np.concatenate([np.zeros_like(hold_a), tangent * speed, np.zeros_like(hold_b)])
        lowering = np.arange(len(pos)) >= len(pos) - len(hold_b)
        parts.append((pos, vel, False, lowering))

    here = np.zeros(2)
    for i, path in enumerate(stroke.paths):
        if i > 0 or np.linalg.norm(path[0] - here) > 1e-9:
            pen_up(here, path[0])
        pos, tangent = _walk(path, step)
        vel = tangent * speed
        vel[-1] = 0.0
        parts.append((pos, vel, True, np.ones(len(pos), dtype=bool)))
        here = path[-1]
    return Trajectory(
        name=stroke.name,
        pos=np.concatenate([p[0] for p in parts]),
        vel=np.concatenate([p[1] for p in parts]),
        pen_down=np.concatenate([np.full(len(p[0]), p[2]) for p in parts]),
        wrist_down=np.concatenate([p[3] for p in parts]),
        rate_hz=rate_hz,
    )


def plot_strokes(path, names: list[str] | None = None, columns: int = 8) -> None:
    """A PNG of strokes' target paths (mm; default: every shape and digit), start marked,
    pen-up moves dashed, one panel each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(SHAPES) + list(DIGITS) if names is None else names
    cols = min(columns, len(names))
    rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.4 * cols, 2.6 * rows), squeeze=False)
    for ax in axes.flat[len(names) :]:
        ax.axis("off")
    for ax, name in zip(axes.flat, names, strict=False):
        stroke = make_stroke(name)
        traj = sample_stroke(stroke)
        up = np.where(traj.pen_down, np.nan, 1.0)[:, None]
        ax.plot(*(traj.pos * up * 1000).T, color="0.6", lw=0.8, ls="--")
        for p in stroke.paths:
            ax.plot(p[:, 0] * 1000, p[:, 1] * 1000, color="tab:red", lw=1.2)
        ax.plot(0, 0, "o", color="tab:green", ms=4)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"{name}\n{stroke.length:.3f} m", fontsize=9)
        ax.set_xlabel("x / mm", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
