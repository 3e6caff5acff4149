"""Recordings that calibration and the gap workflow read: one `.npz` per recording.

Formats (DESIGN.md; the simulator writes the same, `calibration.record_sim`):

- joint response, `kind="joint_response"`: `t` [T] s, strictly increasing; `q_cmd` [T, J] rad
  (commanded); `q` [T, J] rad (measured); `joint_names` [J]; `rate_hz` (250); `signal`
  ("step", "triangle", "sine", "chirp", ...); optional `meta` (a JSON string).
- tactile press, `kind="tactile_press"`: `t` [T] s; `force` [T, 128] N (the calibration
  platform's normal force on each taxel); `voltage` [T, 128] V (one fingertip, the array's own
  order); `rate_hz`; `finger`; optional `meta`.

`load_recording` validates everything and raises `RecordingError` naming the file, the key and
what was expected: a file that is not a readable `.npz` (truncated, empty, pickled objects), a
missing key, a wrong dtype or shape (`rate_hz` one number, `kind`/`signal`/`finger` one
string), NaN or infinite values (with their count; they never reach a fit), time that does not
increase, a rate that does not match `t`, joint names that are not the hand's joints (or
repeat one), a finger that is not one of the hand's fingertips.

Writing one from your own logs::

    import numpy as np
    np.savez("press_f1.npz", kind="tactile_press", t=t, force=force, voltage=voltage,
             rate_hz=250.0, finger="f1")
"""

from __future__ import annotations

import json
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calibration.errors import CalibrationError
from writing_rl.sim.params import FINGER_JOINTS

TAXELS = 128
FINGERS = ("f1", "f2", "f3")
"""The fingertips a tactile press can come from."""


class RecordingError(CalibrationError):
    """A recording that cannot be used, with the file and key it concerns."""


@dataclass(frozen=True)
class JointResponse:
    t: np.ndarray
    q_cmd: np.ndarray
    q: np.ndarray
    joint_names: tuple[str, ...]
    rate_hz: float
    signal: str
    meta: dict = field(default_factory=dict)
    kind: str = "joint_response"


def held_frames(q: np.ndarray) -> np.ndarray:
    """[T] bool: frames that repeat the one before on every channel of q [T, J]: a dropout the
    logger filled by holding the last value (with encoder noise a real repeat on all channels
    at once is rare). Fitting them biases timing: a held frame looks like a lag."""
    out = np.zeros(len(q), dtype=bool)
    out[1:] = np.all(q[1:] == q[:-1], axis=1)
    return out


@dataclass(frozen=True)
class TactilePress:
    t: np.ndarray
    force: np.ndarray
    voltage: np.ndarray
    rate_hz: float
    finger: str
    meta: dict = field(default_factory=dict)
    kind: str = "tactile_press"


REQUIRED = {
    "joint_response": ("t", "q_cmd", "q", "joint_names", "rate_hz", "signal"),
    "tactile_press": ("t", "force", "voltage", "rate_hz", "finger"),
}


def _fail(path: Path, key: str, expected: str, got: str) -> None:
    raise RecordingError(f"{path}: key {key!r}: expected {expected}, got {got}")


def _finite(path: Path, key: str, a: np.ndarray) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        _fail(path, key, "finite values", f"{int(bad.sum())} NaN or infinite of {a.size}")


def _time(path: Path, t: np.ndarray, rate_hz: float) -> None:
    if t.ndim != 1 or len(t) < 2:
        _fail(path, "t", "a 1-D array of at least 2 samples", f"shape {t.shape}")
    _finite(path, "t", t)
    dt = np.diff(t)
    if (dt <= 0).any():
        i = int(np.flatnonzero(dt <= 0)[0])
        _fail(path, "t", "strictly increasing time", f"t[{i + 1}] = {t[i + 1]} <= t[{i}] = {t[i]}")
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        _fail(path, "rate_hz", "a positive rate", repr(rate_hz))
    measured = 1.0 / float(np.median(dt))
    if abs(measured - rate_hz) > 0.01 * rate_hz:
        _fail(path, "rate_hz", f"the rate of t ({measured:.4g} Hz)", f"{rate_hz:.4g} Hz")


def _text(path: Path, key: str, a: np.ndarray) -> str:
    """A string entry (a 0-d or one-element array of text)."""
    if a.dtype.kind not in "US" or a.size != 1:
        _fail(path, key, "one string", f"{a.dtype} array of shape {a.shape}")
    return str(a.reshape(()))


def _number(path: Path, key: str, a: np.ndarray) -> float:
    """A numeric scalar entry."""
    if a.dtype.kind not in "iuf" or a.size != 1:
        _fail(path, key, "one number", f"{a.dtype} array of shape {a.shape}")
    return float(a.reshape(()))


def _array(path: Path, key: str, a: np.ndarray) -> np.ndarray:
    if a.dtype.kind not in "biuf":
        _fail(path, key, "a numeric array", f"dtype {a.dtype}")
    return np.asarray(a, dtype=float)


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    if not path.exists():
        raise RecordingError(f"{path}: recording not found")
    if path.is_dir():
        raise RecordingError(f"{path}: a folder, not a .npz recording")
    try:
        with np.load(path, allow_pickle=False) as npz:
            if not isinstance(npz, np.lib.npyio.NpzFile):
                raise ValueError("a single .npy array, not an .npz archive")
            return {k: npz[k] for k in npz.files}
    except (
        OSError,
        ValueError,
        EOFError,
        KeyError,
        zipfile.BadZipFile,
        zlib.error,
        NotImplementedError,
    ) as e:
        why = str(e) or type(e).__name__
        raise RecordingError(f"{path}: not a readable .npz recording ({why})") from None


def load_recording(path: str | Path) -> JointResponse | TactilePress:
    """Load and validate one recording (either kind)."""
    path = Path(path)
    data = _read_npz(path)
    if "kind" not in data:
        _fail(path, "kind", f"one of {sorted(REQUIRED)}", "no such key")
    kind = _text(path, "kind", data["kind"])
    if kind not in REQUIRED:
        _fail(path, "kind", f"one of {sorted(REQUIRED)}", repr(kind))
    for key in REQUIRED[kind]:
        if key not in data:
            _fail(path, key, f"a {kind} key", "no such key")
    meta = {}
    if "meta" in data:
        try:
            meta = json.loads(_text(path, "meta", data["meta"]))
        except (json.JSONDecodeError, RecursionError):
            _fail(path, "meta", "a JSON string", "invalid JSON")
        if not isinstance(meta, dict):
            _fail(path, "meta", "a JSON object", type(meta).__name__)
    t = _array(path, "t", data["t"])
    rate = _number(path, "rate_hz", data["rate_hz"])
    _time(path, t, rate)
    if kind == "joint_response":
        raw = np.atleast_1d(data["joint_names"])
        if raw.dtype.kind not in "US" or raw.ndim != 1 or raw.size == 0:
            _fail(path, "joint_names", "a 1-D array of joint names", f"{raw.dtype} {raw.shape}")
        names = tuple(str(n) for n in raw)
        unknown = [n for n in names if n not in FINGER_JOINTS]
        if unknown:
            _fail(path, "joint_names", f"names of the hand's joints {FINGER_JOINTS}", f"{unknown}")
        repeated = sorted({n for n in names if names.count(n) > 1})
        if repeated:
            _fail(path, "joint_names", "each joint once", f"{repeated} repeated")
        signal = _text(path, "signal", data["signal"])
        q_cmd, q = (_array(path, k, data[k]) for k in ("q_cmd", "q"))
        for key, a in (("q_cmd", q_cmd), ("q", q)):
            if a.shape != (len(t), len(names)):
                _fail(path, key, f"shape ({len(t)}, {len(names)}) (T, J)", f"shape {a.shape}")
            _finite(path, key, a)
        return JointResponse(t, q_cmd, q, names, rate, signal, meta)
    finger = _text(path, "finger", data["finger"])
    if finger not in FINGERS:
        _fail(path, "finger", f"one of {FINGERS}", repr(finger))
    force, voltage = (_array(path, k, data[k]) for k in ("force", "voltage"))
    for key, a in (("force", force), ("voltage", voltage)):
        if a.shape != (len(t), TAXELS):
            _fail(path, key, f"shape ({len(t)}, {TAXELS}) (T, taxels)", f"shape {a.shape}")
        _finite(path, key, a)
    return TactilePress(t, force, voltage, rate, finger, meta)


def save_recording(rec: JointResponse | TactilePress, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    common = dict(kind=rec.kind, t=rec.t, rate_hz=rec.rate_hz, meta=json.dumps(rec.meta))
    if isinstance(rec, JointResponse):
        np.savez(
            path,
            q_cmd=rec.q_cmd,
            q=rec.q,
            joint_names=np.array(rec.joint_names),
            signal=rec.signal,
            **common,
        )
    else:
        np.savez(path, force=rec.force, voltage=rec.voltage, finger=rec.finger, **common)
    return path
