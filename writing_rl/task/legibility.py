"""Is the writing legible? The drawn line's error as a share of the glyph, and a reader's test.

Two figures per glyph, from the pen-down samples of the drawn tip [K, 2] (m) and the glyph's
target paths (m, the same frame):

- `rmse_share`: the tracking RMSE (tip against the target of the same step) over the glyph's
  height (the target's bounding-box height; its width for a flat glyph such as "-"). 5% of a
  12 mm glyph is 0.6 mm.
- `recognized`: would a reader take the drawn line for its own glyph rather than another? A
  reader sees shape, not position, size or timing, so both the drawing and every candidate
  glyph are centred on their bounding boxes and scaled to unit size (the larger of height and
  width), and compared by the symmetric chamfer distance between the point sets (the mean
  distance from each drawn point to the nearest point of the candidate, and from each point of
  the candidate, resampled every 1% of its size, to the nearest drawn point; the two averaged).
  The drawing is recognized when its own glyph is the nearest candidate and is nearer than
  `MAX_DISTANCE` (8% of the glyph's size: a reader also refuses a scrawl that is merely less
  unlike a "7" than anything else; measured: a "7" missing its bar sits at 0.11 from the "7",
  a 15 mm "1" tracked with 0.3 mm of jitter at 0.03, and the font's own "8" at 0.06 from its
  "9", which is why the nearest glyph decides first); `margin` is the nearest other
  candidate's distance over its own (> 1: its own glyph is the nearest). Candidates are the digits
  0-9 for a digit and the digits and letters for a character of text, in the same font. Scale
  invariance is what a reader allows: a "0" drawn half size is still a "0". An empty or
  nearly empty drawing (under 5% of the glyph's size across) is never recognized.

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
own glyph in the chamfer sense and still looks odd, so the evaluation's PNG stays the judge.
"""

from __future__ import annotations

import string
from dataclasses import dataclass
from functools import cache

import numpy as np

from writing_rl.errors import ParameterError
from writing_rl.task.strokes import DIGITS, text_stroke

LETTERS = tuple(string.ascii_letters)
TEXT_CANDIDATES = DIGITS + LETTERS
"""Candidate glyphs for a character of text: what a reader might take it for."""
_RESAMPLE = 0.01  # candidate resampling step, as a share of its unit size
_MIN_EXTENT = 0.05  # a drawing smaller than this share of the glyph's size is not a glyph
MAX_DISTANCE = 0.08
"""The largest chamfer distance (share of the glyph's size) a recognized drawing may have."""
MAX_OFFSET = 0.35
"""In a line: the largest distance between the drawing's box centre and its target's (share of
the glyph's height) for a recognized glyph of text."""
CASE_TWIN_DISTANCE = 0.045
"""Letters whose template is this near their other case's (share of the size) are told apart by
size in a line (measured: c 0.029, i 0.015, o 0.039, s 0.022, v 0.022, w 0.016, x 0.025,
z 0.012; the next, p, 0.053)."""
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
    distance: float  # chamfer distance to its own glyph, share of the glyph's size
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


def _resample(paths: list[np.ndarray], step: float) -> np.ndarray:
    """Points every `step` along each path [M_i, 2], ends included, concatenated [K, 2]."""
    out = []
    for p in paths:
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        n = max(2, int(np.ceil(s[-1] / step)) + 1)
        q = np.linspace(0.0, s[-1], n)
        out.append(np.stack([np.interp(q, s, p[:, i]) for i in range(2)], axis=1))
    return np.concatenate(out)


def _normalized(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Points centred on their bounding box and divided by its larger side; and that side."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    size = float((hi - lo).max())
    return (points - 0.5 * (lo + hi)) / max(size, 1e-12), size


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric mean nearest-point distance between point sets a [K, 2] and b [L, 2]."""
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    return 0.5 * float(d.min(axis=1).mean() + d.min(axis=0).mean())


@cache
def _template(glyph: str) -> np.ndarray:
    """A glyph of the font centred on its bounding box, at unit size, resampled [L, 2]."""
    paths = text_stroke(glyph, height=1.0, max_extent=1e9).paths
    allpts = np.concatenate(paths)
    lo, hi = allpts.min(axis=0), allpts.max(axis=0)
    centre, size = 0.5 * (lo + hi), max(float((hi - lo).max()), 1e-12)
    return _resample([(p - centre) / size for p in paths], _RESAMPLE)


def read_glyph(drawn: np.ndarray, candidates: tuple[str, ...]) -> tuple[str, dict[str, float]]:
    """The candidate nearest to the drawing [K, 2] (any frame, m) and every distance."""
    pts, _ = _normalized(drawn)
    dist = {c: chamfer(pts, _template(c)) for c in candidates}
    return min(dist, key=dist.get), dist


def legibility(
    glyph: str,
    drawn: np.ndarray,
    target_now: np.ndarray,
    target_paths: list[np.ndarray],
    candidates: tuple[str, ...] | None = None,
    in_line: bool = False,
) -> Legibility:
    """Legibility of one glyph: the drawn tip [K, 2] and the target of the same steps
    [K, 2] (pen-down samples, m), and the glyph's target paths (m, same frame). `in_line`: a
    glyph of text, recognized only where it is also `placed` (the module docstring)."""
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
    read_as, dist = read_glyph(drawn, candidates)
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
    return twin != glyph and chamfer(_template(glyph), _template(twin)) < CASE_TWIN_DISTANCE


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
