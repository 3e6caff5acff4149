"""`inhand bench legibility`: how well the recognition check reads, against readers that are not
its own templates, beside the check it replaced (the symmetric chamfer distance) in the same run.

Two measurements:

- `other_fonts`: the digits of eleven other Hershey fonts (roman, script, cursive, Times,
  gothic, Greek), each drawn plain and `augmented` times slanted (+-14 deg), stretched in width
  (0.8-1.2x) and jittered (a smoothed random walk of up to 0.4 mm on a 15 mm glyph), sampled
  every 0.4 mm with their pen lifts; the share read as their own digit (nearest candidate).
- `read_by_eye`: 150 digits drawn by five policies of this project (three episodes of each
  digit; `data/digits_read_by_eye.npz`), read blind by eye from shuffled sheets without labels
  (`eye`: the digit seen, "?" where none was; read by session 21's engineer, an AI model looking
  at the images, not a panel of people). Per reader: how often its nearest candidate is the eye's
  reading (of the drawings the eye read as their digit), and how often it accepts or refuses a
  drawing as the eye did (`recognized` against "the eye read it as its digit").
"""

from __future__ import annotations

import time
from functools import cache
from importlib.resources import files

import numpy as np

from writing_rl.task.legibility import MAX_DISTANCE, legibility, normalized, read_glyph
from writing_rl.task.strokes import DIGITS, make_stroke, text_stroke

OTHER_FONTS = (
    "rowmans",
    "rowmand",
    "rowmant",
    "scripts",
    "scriptc",
    "cursive",
    "timesr",
    "timesi",
    "timesrb",
    "futuram",
    "gothgbt",
    "greeks",
)
"""Hershey fonts other than the templates' `futural`."""
CHAMFER_MAX_DISTANCE = 0.08
"""The chamfer check's threshold (share of the glyph's size), as it was."""
EYE_DATA = "data/digits_read_by_eye.npz"


def pen_samples(paths, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every `step` (m) along each path and their step indices (a pen lift between)."""
    pts, steps, t = [], [], 0
    for p in paths:
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        q = np.arange(0.0, s[-1] + 1e-12, step)
        pts.append(np.stack([np.interp(q, s, p[:, i]) for i in range(2)], axis=1))
        steps.append(np.arange(t, t + len(q)))
        t += len(q) + 5
    return np.concatenate(pts), np.concatenate(steps)


def _another_hand(paths, rng: np.random.Generator) -> list[np.ndarray]:
    """`paths` slanted, stretched and jittered (the module docstring)."""
    slant, aspect, jitter = rng.uniform(-0.25, 0.25), rng.uniform(0.8, 1.2), rng.uniform(0, 4e-4)
    shear = np.array([[aspect, np.tan(slant)], [0.0, 1.0]])
    out = []
    for p in paths:
        dense, _ = pen_samples([p], 4e-4)
        walk = rng.normal(size=dense.shape)
        kernel = np.full(min(9, len(dense)), 1.0 / min(9, len(dense)))
        walk = np.stack([np.convolve(walk[:, i], kernel, mode="same") for i in range(2)], 1)
        out.append(dense @ shear.T + jitter * walk / max(walk.std(), 1e-12))
    return out


def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    return 0.5 * float(d.min(axis=1).mean() + d.min(axis=0).mean())


@cache
def _chamfer_template(glyph: str) -> np.ndarray:
    """The font's glyph at unit size, sampled every 1% of it (as the old check had it)."""
    paths = text_stroke(glyph, height=1.0, max_extent=1e9).paths
    size = float(np.ptp(np.concatenate(paths), axis=0).max())
    pts, _ = pen_samples([p / size for p in paths], 0.01)
    return normalized(pts)[0]


def chamfer_read(drawn: np.ndarray) -> tuple[str, float]:
    """The check before session 21: the nearest digit by the symmetric chamfer distance between
    the drawing's samples and the font's glyph (both at unit size); and its distance."""
    pts = normalized(drawn)[0]
    dist = {c: _chamfer(pts, _chamfer_template(c)) for c in DIGITS}
    best = min(dist, key=dist.get)
    return best, dist[best]


def _other_fonts(fonts, augmented: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    right = {"cloud": {}, "chamfer": {}}
    n = 0
    for font in fonts:
        for reader in right.values():
            reader[font] = 0
        for digit in DIGITS:
            paths = list(text_stroke(digit, height=0.015, max_extent=1.0, font=font).paths)
            for k in range(1 + augmented):
                pts, steps = pen_samples(paths if k == 0 else _another_hand(paths, rng), 4e-4)
                right["cloud"][font] += read_glyph(pts, DIGITS, steps)[0] == digit
                right["chamfer"][font] += chamfer_read(pts)[0] == digit
        n += len(DIGITS) * (1 + augmented)
    return {
        "drawings": n,
        **{
            name: {"share_read_right": sum(per.values()) / n, "per_font": per}
            for name, per in right.items()
        },
    }


def _read_by_eye() -> dict:
    with files("writing_rl.task").joinpath(EYE_DATA).open("rb") as f:
        data = dict(np.load(f, allow_pickle=False))
    off = data["offsets"]
    eye_read = data["eye"] == data["digit"]
    cloud_nearest, cloud_accept, chamfer_nearest, chamfer_accept = [], [], [], []
    for i, digit in enumerate(data["digit"]):
        sl = slice(off[i], off[i + 1])
        tip, target = data["tip"][sl].astype(float), data["target"][sl].astype(float)
        steps = data["steps"][sl]
        leg = legibility(digit, tip, target, list(make_stroke(digit).paths), steps=steps)
        cloud_nearest.append(read_glyph(tip, DIGITS, steps)[0] == digit)
        cloud_accept.append(leg.recognized)
        best, dist = chamfer_read(tip)
        chamfer_nearest.append(best == digit)
        chamfer_accept.append(best == digit and dist <= CHAMFER_MAX_DISTANCE)

    def summary(nearest, accept) -> dict:
        nearest, accept = np.array(nearest), np.array(accept)
        return {
            "nearest_is_the_eyes_reading": int((nearest & eye_read).sum()),
            "agrees_with_the_eye": int((accept == eye_read).sum()),
            "accepted_of_eye_read": int((accept & eye_read).sum()),
            "accepted_of_eye_unread": int((accept & ~eye_read).sum()),
            "accepted_per_policy": {
                p: int(accept[data["policy"] == p].sum()) for p in sorted(set(data["policy"]))
            },
        }

    return {
        "drawings": len(eye_read),
        "eye_read": int(eye_read.sum()),
        "eye_read_per_policy": {
            p: int(eye_read[data["policy"] == p].sum()) for p in sorted(set(data["policy"]))
        },
        "cloud": summary(cloud_nearest, cloud_accept),
        "chamfer": summary(chamfer_nearest, chamfer_accept),
    }


def bench_legibility(fonts=OTHER_FONTS, augmented: int = 3, seed: int = 0) -> dict:
    """Both measurements (the module docstring) for the check (`cloud`) and the chamfer peer."""
    start = time.perf_counter()
    return {
        "other_fonts": _other_fonts(fonts, augmented, seed),
        "read_by_eye": _read_by_eye(),
        "max_distance": {"cloud": MAX_DISTANCE, "chamfer": CHAMFER_MAX_DISTANCE},
        "wall_s": time.perf_counter() - start,
    }
