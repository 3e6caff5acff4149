"""Is the writing legible? The drawn line's error as a share of the glyph, and a reader's test.

Two figures per glyph, from the pen-down samples of the drawn tip [K, 2] (m) and the glyph's
target paths (m, the same frame):

- `rmse_share`: the tracking RMSE (tip against the target of the same step) over the glyph's
  height (the target's bounding-box height; its width for a flat glyph such as "-"). 5% of a
  12 mm glyph is 0.6 mm.
- `recognized`: would a reader take the drawn line for its own glyph rather than another? A
  reader sees shape, not position, size or timing, so both the drawing and every candidate
  glyph are centred on their bounding boxes and scaled to unit size (the larger of height and
  width), and compared as clouds of `N_POINTS` points spaced evenly along their lines (shared
  among the pen-down stretches by length), each point with its line's direction (the tangent's
  doubled angle, so a line drawn either way is the same line, weighted `DIRECTION_WEIGHT`): the
  distance is the mean distance of the best one-to-one matching of the two clouds (the
  Hungarian assignment, as in the $P point-cloud recognizer of Vatavu, Anthony and Wobbrock,
  2012). One-to-one, a drawing must have ink where the glyph has it and as much of it: a "5"
  lacks the closed lower left of a "6" and has its bar; the direction tells a bar from a
  curve. The drawing is recognized when its own glyph is the nearest candidate and is nearer
  than `MAX_DISTANCE` (a reader also refuses a scrawl that is merely less unlike a "7" than
  anything else); `margin` is the nearest other candidate's distance over its own (> 1: its
  own glyph is the nearest). Candidates are the digits 0-9 for a digit and the digits and
  letters for a character of text, in the same font. Scale invariance is what a reader allows:
  a "0" drawn half size is still a "0". An empty or nearly empty drawing (under 5% of the
  glyph's size across) is never recognized.

  Measured against readers who are not this code (`inhand bench legibility --json`, beside the
  chamfer check it replaced): the digits of twelve other Hershey fonts (roman, script, cursive,
  Times, gothic, Greek; each plain and three times slanted, stretched and jittered; 480
  drawings) are read right by 94% (the symmetric chamfer distance used before: 84%); of 150
  digits drawn by five policies of this project, read blind by eye from shuffled, unlabelled
  sheets (115 read as their digit; the reader was session 21's engineer, an AI model looking at
  the images, not a panel of people), the nearest candidate is the eye's reading for all 115
  (chamfer: 96: it took most "5"s for "6"s and "8"s for "6" or "9"), and with `MAX_DISTANCE` at
  0.12 (chosen on these labels, so not a held-out figure) the check and the eye agree on 123 of
  the 150 (chamfer, at its 0.08: 107): 105 of the 115 accepted, 17 of the 35 the eye could not
  read (mostly narrow "9"s it was unsure of) accepted; of the 30 digits of the policy shipped
  on December 16 it accepts 9, the eye read 10.

In a line of text a reader also reads where a glyph stands: a well-formed "w" drawn over the
"o" beside it is not read as the "w" of that word. So a glyph of text (`in_line`) is recognized
only where it is also `placed`: the drawing's bounding-box centre within `MAX_OFFSET` (35% of
the glyph's height) of its target's, and its size (the larger side) within `SIZE_RANGE` (0.5-2x)
of the target's. And in a line a reader tells a letter from its other case by size where the
shapes agree: the font draws c, i, o, s, v, w, x and z like their capitals (templates within
`CASE_TWIN_DISTANCE` of each other), most of them smaller (o 0.67 of O's size, w 0.76; i is
as tall as I). When the nearest shape is such a letter or its other case, the drawing is read
as whichever of the two its size (the larger side) is nearer to, in ratio, at the line's
scale (`_case_by_size`: a small "o" is an "o", the same shape at the capital's size an "O");
where the two sizes are within `CASE_SIZE_RATIO` of each other (i / I) neither size nor shape
tells them apart and the drawing counts as the glyph. The margin is then taken from the
nearer of the two against the other candidates.
A lone digit is judged by its shape alone, as above.

This is a template matcher, not a person: it can be fooled by a drawing that is close to its
own glyph's cloud and still looks odd, so the evaluation's PNG stays the judge.
"""

from __future__ import annotations

import string
from dataclasses import dataclass
from functools import cache

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from writing_rl.errors import ParameterError
from writing_rl.task.strokes import DIGITS, text_stroke

LETTERS = tuple(string.ascii_letters)
TEXT_CANDIDATES = DIGITS + LETTERS
"""Candidate glyphs for a character of text: what a reader might take it for."""
_MIN_EXTENT = 0.05  # a drawing smaller than this share of the glyph's size is not a glyph
N_POINTS = 64
"""Points in a drawing's or glyph's cloud (spread along its lines by length)."""
DIRECTION_WEIGHT = 0.1
"""Weight of a point's line direction (cos and sin of the tangent's doubled angle) against its
place (unit glyph size) in the cloud distance (0.1: chosen on the other fonts' digits, where
0.0, 0.1, 0.2 and 0.3 read 90%, 92%, 91% and 89% in the first trial, `runs/s21/reader/`)."""
PEN_LIFT_JUMP = 0.15
"""Without the samples' steps, a jump between samples longer than this share of the drawing's
size starts a new pen-down stretch (a pen lift)."""
MAX_DISTANCE = 0.12
"""The largest cloud distance (share of the glyph's size, with the direction term) a recognized
drawing may have (the module docstring: chosen against a reading by eye)."""
MAX_OFFSET = 0.35
"""In a line: the largest distance between the drawing's box centre and its target's (share of
the glyph's height) for a recognized glyph of text."""
CASE_TWIN_DISTANCE = 0.08
"""Letters whose template is this near their other case's (cloud distance) are told apart by
size in a line (measured: v 0.026, x 0.036, w 0.038, z 0.041, c 0.042, o 0.048, s 0.054,
i 0.078; the next, p, 0.085)."""
CASE_SIZE_RATIO = 1.2
"""A letter and its capital whose sizes differ by less than this are not told apart by size."""
SIZE_RANGE = (0.5, 2.0)
"""In a line: the drawing's size over its target's, for a recognized glyph of text."""


@dataclass(frozen=True)
class Legibility:
    """One glyph's legibility figures."""

    glyph: str
    height_mm: float  # the target glyph's height (its size: max of height and width if flat)
    rmse_share: float  # tracking RMSE / height
    recognized: bool
    read_as: str  # the nearest candidate glyph
    margin: float  # nearest other candidate's distance / own distance (> 1: nearest)
    distance: float  # cloud distance to its own glyph (`cloud_distance`), unit glyph size
    placed: bool | None = None  # in a line: at its place and size (None: not judged)

    def as_dict(self) -> dict:
        return {
            "height_mm": self.height_mm,
            "rmse_share": self.rmse_share,
            "recognized": self.recognized,
            "read_as": self.read_as,
            "recognition_margin": self.margin,
            "recognition_distance": self.distance,
            "placed": self.placed,
        }


def _along(path: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """`n` points evenly along `path` [M, 2], ends included, and the line's unit direction
    there as its doubled angle (cos, sin) [n, 2]."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.linspace(0.0, s[-1], n)
    pts = np.stack([np.interp(q, s, path[:, i]) for i in range(2)], axis=1)
    tangent = np.gradient(pts, axis=0) if n > 1 else np.zeros_like(pts)
    angle = 2.0 * np.arctan2(tangent[:, 1], tangent[:, 0])
    return pts, np.stack([np.cos(angle), np.sin(angle)], axis=1)


def cloud(paths: list[np.ndarray]) -> np.ndarray:
    """The shape of the lines `paths` (each [M_i, 2], any frame and size) as `N_POINTS`
    points [N, 4]: places centred on the bounding box at unit size (its larger side), then
    `DIRECTION_WEIGHT` x the line's doubled-angle direction. Points are shared among the paths
    by length (at least two each; paths of no length are dropped unless all are)."""
    lengths = np.array([np.linalg.norm(np.diff(p, axis=0), axis=1).sum() for p in paths])
    if lengths.sum() > 0:
        keep = lengths > 0
        paths, lengths = [p for p, k in zip(paths, keep, strict=True) if k], lengths[keep]
    else:
        paths, lengths = paths[:1], np.ones(1)
    share = np.maximum(2, np.round(N_POINTS * lengths / lengths.sum()).astype(int))
    while share.sum() > N_POINTS and (share > 2).any():  # more paths than points allow
        share[np.argmax(share)] -= 1
    share[np.argmax(share)] += max(0, N_POINTS - share.sum())
    parts = [_along(p, int(k)) for p, k in zip(paths, share, strict=True)]
    pts = np.concatenate([q for q, _ in parts])[:N_POINTS]
    direction = np.concatenate([d for _, d in parts])[:N_POINTS]
    pts, _ = normalized(pts)
    return np.concatenate([pts, DIRECTION_WEIGHT * direction], axis=1)


def cloud_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Mean distance of the best one-to-one matching of clouds a and b [N, 4]."""
    d = cdist(a, b)
    rows, cols = linear_sum_assignment(d)
    return float(d[rows, cols].mean())


def normalized(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Points centred on their bounding box and divided by its larger side; and that side."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    size = float((hi - lo).max())
    return (points - 0.5 * (lo + hi)) / max(size, 1e-12), size


def pen_down_stretches(drawn: np.ndarray, steps: np.ndarray | None = None) -> list[np.ndarray]:
    """The drawing [K, 2] cut into its pen-down stretches: where `steps` [K] (the samples' step
    indices) skips a step, or, without them, where a sample jumps more than `PEN_LIFT_JUMP` of
    the drawing's size."""
    if steps is not None:
        if len(steps) != len(drawn):
            raise ParameterError(f"{len(steps)} steps for a drawing of {len(drawn)} samples")
        cuts = np.nonzero(np.diff(steps) > 1)[0] + 1
    else:
        size = float(np.ptp(drawn, axis=0).max())
        cuts = np.nonzero(np.linalg.norm(np.diff(drawn, axis=0), axis=1) > PEN_LIFT_JUMP * size)
        cuts = cuts[0] + 1
    parts = [p for p in np.split(drawn, cuts) if len(p) >= 2]
    return parts or [np.repeat(drawn[:1], 2, axis=0)]


@cache
def _template(glyph: str) -> np.ndarray:
    """A glyph of the font as a cloud [N, 4] (`cloud`)."""
    return cloud(list(text_stroke(glyph, height=1.0, max_extent=1e9).paths))


def read_glyph(
    drawn: np.ndarray, candidates: tuple[str, ...], steps: np.ndarray | None = None
) -> tuple[str, dict[str, float]]:
    """The candidate nearest to the drawing [K, 2] (any frame, m; `steps`: its samples' step
    indices, for its pen lifts) and every distance."""
    shape = cloud(pen_down_stretches(drawn, steps))
    dist = {c: cloud_distance(shape, _template(c)) for c in candidates}
    return min(dist, key=dist.get), dist


def legibility(
    glyph: str,
    drawn: np.ndarray,
    target_now: np.ndarray,
    target_paths: list[np.ndarray],
    candidates: tuple[str, ...] | None = None,
    in_line: bool = False,
    steps: np.ndarray | None = None,
) -> Legibility:
    """Legibility of one glyph: the drawn tip [K, 2] and the target of the same steps
    [K, 2] (pen-down samples, m), and the glyph's target paths (m, same frame). `in_line`: a
    glyph of text, recognized only where it is also `placed` (the module docstring). `steps`
    [K]: the samples' step indices (a skipped step is a pen lift; None: `pen_down_stretches`
    cuts at long jumps)."""
    if drawn.shape != target_now.shape:
        raise ParameterError(
            f"legibility of {glyph!r}: drawn {drawn.shape} and target {target_now.shape} differ"
        )
    if candidates is None:
        candidates = DIGITS if glyph in DIGITS else TEXT_CANDIDATES
    if glyph not in candidates:
        candidates = (*candidates, glyph)
    allpts = np.concatenate(target_paths)
    height = float(np.ptp(allpts[:, 1]))
    if height < 0.2 * float(np.ptp(allpts[:, 0])):  # a flat glyph: its width is its size
        height = float(np.ptp(allpts, axis=0).max())
    nan = float("nan")
    if len(drawn) < 2:
        return Legibility(glyph, height * 1000, nan, False, "", 0.0, nan)
    rmse = float(np.sqrt(((drawn - target_now) ** 2).sum(axis=1).mean()))
    if float(np.ptp(drawn, axis=0).max()) < _MIN_EXTENT * height:
        return Legibility(glyph, height * 1000, rmse / height, False, "", 0.0, nan)
    read_as, dist = read_glyph(drawn, candidates, steps)
    own = dist[glyph]
    rivals = {c: d for c, d in dist.items() if c != glyph}
    twin = glyph.swapcase()
    if in_line and read_as in (glyph, twin) and _case_twins(glyph) and twin in dist:
        read_as = _case_by_size(glyph, drawn, allpts)
        if read_as == glyph:  # its other case told apart by size: the margin is on the rest
            own = min(own, rivals.pop(twin))
    other = min(rivals.values())
    placed = _placed(drawn, allpts, height) if in_line else None
    return Legibility(
        glyph,
        height * 1000,
        rmse / height,
        read_as == glyph and own <= MAX_DISTANCE and placed is not False,
        read_as if own <= MAX_DISTANCE or read_as != glyph else "",
        float(other / max(own, 1e-12)),
        own,
        placed,
    )


@cache
def _case_twins(glyph: str) -> bool:
    """Does the font draw `glyph` like its other case (`CASE_TWIN_DISTANCE`)?"""
    twin = glyph.swapcase()
    return twin != glyph and cloud_distance(_template(glyph), _template(twin)) < CASE_TWIN_DISTANCE


@cache
def _font_size(glyph: str) -> float:
    """The glyph's larger side in the font at unit cap height."""
    return float(
        np.ptp(np.concatenate(text_stroke(glyph, height=1.0, max_extent=1e9).paths), axis=0).max()
    )


def _case_by_size(glyph: str, drawn: np.ndarray, target: np.ndarray) -> str:
    """`glyph` or its other case, whichever size at the line's scale the drawing [K, 2] is
    nearer to (in log ratio); the line's scale from the target [L, 2] (m) of `glyph`."""
    drawn_size = float(np.ptp(drawn, axis=0).max())
    own_size = float(np.ptp(target, axis=0).max())
    twin = glyph.swapcase()
    ratio = _font_size(twin) / _font_size(glyph)
    if max(ratio, 1 / ratio) < CASE_SIZE_RATIO:  # i / I: as tall as each other
        return glyph
    twin_size = own_size * ratio
    own_off = abs(np.log(drawn_size / own_size))
    return glyph if own_off <= abs(np.log(drawn_size / twin_size)) else twin


def _placed(drawn: np.ndarray, target: np.ndarray, height: float) -> bool:
    """Is the drawing [K, 2] at its target's [L, 2] place and size (`MAX_OFFSET`,
    `SIZE_RANGE`)? `height`: the glyph's height (m)."""
    centre = lambda p: 0.5 * (p.min(axis=0) + p.max(axis=0))  # noqa: E731
    offset = float(np.linalg.norm(centre(drawn) - centre(target)))
    ratio = float(np.ptp(drawn, axis=0).max()) / max(float(np.ptp(target, axis=0).max()), 1e-12)
    return offset <= MAX_OFFSET * height and SIZE_RANGE[0] <= ratio <= SIZE_RANGE[1]
