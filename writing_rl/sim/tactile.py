"""Touch: per-taxel normal forces from the simulation, and the tactile signal model.

Per-taxel force (Sec. IV-C.1). MuJoCo's `tactile` sensor gives the penetration depth d_j >= 0
of the pen at each taxel of a pad's shell; the contact solver gives the pad's total contact
normal force F. The pressure under a soft pad is taken proportional to the local depth (an
elastic-foundation model), scaled so the taxels carry the solver's force:

    f_j = F d_j / sum_k d_k        (f_j = 0 where no taxel is penetrated)

so the taxels of a pad sum to its contact normal force exactly, whenever the contact is inside
the array's footprint.

Signal model (Sec. IV-C.1 and IV-C.2), every parameter from `TactileParams`, seeded:
gain scaling (per-taxel gains), crosstalk between 4-neighbours, creep (a first-order lag on a
share of the load), hysteresis (a play operator), additive noise, saturation at the ADC's full
scale v_max through the paper's curve F = a b v / (1 - b v) + c, its dead zone (forces at or
below c + deadband read zero), dead taxels (the layout's dead zones), rounding to
`quantization`, and per-pad dropout with zero-order hold (a dropped frame repeats the previous
one). The effects (`crosstalk_mix`, `CreepHysteresis`) are the same operators the gap workflow
fits to press recordings (`calibration.gap.taxels`), so a calibration file that names them
puts them in the simulator. Contact detection is
threshold based: taxels above `taxel_threshold` are active; a pad is in contact when its active
taxels sum above `contact_threshold`; its contact position is the pressure-weighted mean of the
active taxels' positions and its force the vector sum of their normal forces.
"""

from __future__ import annotations

import numba
import numpy as np

from writing_rl.sim.params import TactileParams
from writing_rl.sim.rng import EnvRandom


def taxel_forces(depth: np.ndarray, pad_force: np.ndarray) -> np.ndarray:
    """Per-taxel normal force [..., T] (N) from depths [..., T] (m) and pad forces [...] (N)."""
    total = depth.sum(axis=-1, keepdims=True)
    safe = np.where(total > 0.0, total, 1.0)
    return np.where(total > 0.0, depth * (pad_force[..., None] / safe), 0.0)


def curve_force(voltage: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
    """The paper's taxel curve F = a b v / (1 - b v) + c (Sec. IV-C.2), in N, for v in V."""
    bv = b * voltage
    return a * bv / (1.0 - bv) + c


def curve_voltage(force: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
    """The curve's inverse: v = y / (b (1 + y)), y = (F - c) / a; forces <= c give 0 V."""
    y = np.asarray(force - c)  # in place from here: two arrays, not five (a 60 s press: 6 MB each)
    if not np.issubdtype(y.dtype, np.floating):
        y = y.astype(np.float64)
    np.maximum(y, 0.0, out=y)
    y /= a
    d = y + 1.0
    d *= b
    return np.divide(y, d, out=y)


def neighbour_matrix(rows: int, cols: int) -> np.ndarray:
    """[T, T] row-stochastic: row k averages taxel k's 4-neighbours on the rows x cols grid
    (row-major), fewer at edges."""
    t = rows * cols
    m = np.zeros((t, t))
    for r in range(rows):
        for c in range(cols):
            nb = [(r + dr, c + dc) for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1))]
            nb = [(i, j) for i, j in nb if 0 <= i < rows and 0 <= j < cols]
            for i, j in nb:
                m[r * cols + c, i * cols + j] = 1.0 / len(nb)
    return m


def crosstalk_mix(force: np.ndarray, chi: float, neighbours: np.ndarray) -> np.ndarray:
    """(1 - chi) f_k + chi mean_{j in N(k)} f_j over the last axis [..., T]."""
    if chi == 0.0:
        return force
    return (1.0 - chi) * force + chi * (force @ neighbours.T)


class CreepHysteresis:
    """Stateful taxel dynamics on forces [..., T], one frame every `dt` seconds: creep (a share
    `creep` of the load follows a first-order lag of time constant `creep_time`) then a play
    operator of half-width `hysteresis` (N). Both start settled on the first frame."""

    def __init__(self, creep: float, creep_time: float, hysteresis: float, dt: float):
        self.creep, self.hysteresis = creep, hysteresis
        self.alpha = 1.0 - np.exp(-dt / creep_time)
        self.lagged: np.ndarray | None = None
        self.play: np.ndarray | None = None

    @property
    def active(self) -> bool:
        return self.creep > 0.0 or self.hysteresis > 0.0

    def reset(self, ids=slice(None)) -> None:
        """Forget the state of rows `ids` (they settle on their next frame)."""
        for state in (self.lagged, self.play):
            if state is not None:
                state[ids] = np.nan

    def __call__(self, force: np.ndarray, ids=slice(None), shape=None) -> np.ndarray:
        if not self.active:
            return force
        if self.lagged is None:
            full = force.shape if shape is None else shape
            self.lagged, self.play = np.full(full, np.nan), np.full(full, np.nan)
        lagged = self.lagged[ids]
        lagged = np.where(np.isnan(lagged), force, lagged + self.alpha * (force - lagged))
        self.lagged[ids] = lagged
        f = (1.0 - self.creep) * force + self.creep * lagged
        play = self.play[ids]
        play = np.where(np.isnan(play), f, np.clip(play, f - self.hysteresis, f + self.hysteresis))
        self.play[ids] = play
        return play


def creep_play_series(
    force: np.ndarray, creep: float, creep_time: float, hysteresis: float, dt: float
) -> np.ndarray:
    """`CreepHysteresis` over a whole recording at once: forces [T, K] (N), one frame every
    `dt` s, from a settled start; returns [T, K], equal to feeding the frames one by one to a
    fresh `CreepHysteresis(creep, creep_time, hysteresis, dt)` (tested). Compiled: the gap
    workflow simulates its press recordings with it thousands of times, and the frame-by-frame
    operator costs ~30 us of Python per frame."""
    f = np.ascontiguousarray(force, dtype=np.float64)
    if f.ndim != 2:
        raise ValueError(f"creep_play_series: force must be [T, K], got {f.shape}")
    if not (creep > 0.0 or hysteresis > 0.0) or len(f) == 0:
        return f.copy()
    alpha = 1.0 - np.exp(-dt / creep_time)
    return _creep_play(f, float(creep), float(alpha), float(hysteresis))


@numba.njit(cache=True)
def _creep_play(f: np.ndarray, creep: float, alpha: float, h: float) -> np.ndarray:
    # frame by frame over the taxels (the arrays are [T, K] row-major: a taxel-by-taxel pass
    # strides a cache line per sample, and its cost per frame grew 50% from 15 to 60 s)
    out = np.empty_like(f)
    lagged = f[0].copy()
    play = f[0].copy()
    for t in range(f.shape[0]):
        for k in range(f.shape[1]):
            x = f[t, k]
            if t > 0:
                lagged[k] = lagged[k] + alpha * (x - lagged[k])
            y = (1.0 - creep) * x + creep * lagged[k]
            if t == 0:
                play[k] = y
            else:
                play[k] = min(max(play[k], y - h), y + h)
            out[t, k] = play[k]
    return out


def dead_taxel_mask(params: TactileParams) -> np.ndarray:
    """[T] bool, True where a taxel never responds (listed ones, and corners if configured)."""
    dead = np.zeros(params.num_taxels, dtype=bool)
    dead[list(params.dead_taxels)] = True
    if params.dead_corner_taxels:
        r, c = params.rows, params.cols
        dead[[0, c - 1, (r - 1) * c, r * c - 1]] = True
    return dead


class TactileSignalModel:
    """The measured taxel forces of N hands x 3 pads x T taxels, with its per-sensor state.

    State: per-taxel gains (drawn once per sensor at construction and on `reset`) and the last
    output frame (for dropout's zero-hold). Randomness comes from one stream per hand (`rng`),
    so hand i's signal does not depend on the batch it runs in.
    """

    def __init__(self, params: TactileParams, num_envs: int, rng: EnvRandom, dt: float = 0.02):
        """`dt`: seconds between frames (the policy step), for creep's time constant."""
        if len(rng) != num_envs:
            raise ValueError(f"rng has {len(rng)} streams for {num_envs} hands")
        self.params = params
        self.rng = rng
        self.dead = dead_taxel_mask(params)
        shape = (num_envs, 3, params.num_taxels)
        self.neighbours = neighbour_matrix(params.rows, params.cols)
        self.dynamics = CreepHysteresis(params.creep, params.creep_time, params.hysteresis, dt)
        self._shape = shape
        self.gains = np.empty(shape)
        self.held = np.zeros(shape)
        self.saturation_force = float(
            curve_force(np.float64(params.v_max), params.curve_a, params.curve_b, params.curve_c)
        )
        self.reset(slice(None))

    def reset(self, ids: np.ndarray | slice) -> None:
        p = self.params
        shape = self.gains.shape[1:]
        noise = self.rng.standard_normal(shape, ids)
        self.gains[ids] = p.gain * (1.0 + p.gain_spread * noise)
        self.held[ids] = 0.0
        self.dynamics.reset(ids)

    def measure(self, force: np.ndarray, ids: np.ndarray | None = None) -> np.ndarray:
        """Measured taxel forces [n, 3, T] (N) from true taxel forces [n, 3, T] (N) of hands
        `ids` (None: all N); only those hands' state and random streams advance."""
        p = self.params
        sel = slice(None) if ids is None else ids
        f = crosstalk_mix(force * self.gains[sel], p.crosstalk, self.neighbours)
        f = self.dynamics(f, sel, self._shape)
        if p.noise_std > 0.0:
            f = f + p.noise_std * self.rng.standard_normal(f.shape[1:], ids)
        f = np.clip(f, 0.0, self.saturation_force)
        f = np.where(f > p.curve_c + p.deadband, f, 0.0)
        if p.quantization > 0.0:
            f = np.round(f / p.quantization) * p.quantization
        f[..., self.dead] = 0.0
        if p.dropout_prob > 0.0:
            dropped = self.rng.random(f.shape[1:2], ids) < p.dropout_prob
            f = np.where(dropped[..., None], self.held[sel], f)
        self.held[sel] = f
        return f

    def voltage(self, measured_force: np.ndarray) -> np.ndarray:
        """Taxel voltages [..., T] (V) that the calibrated curve maps to `measured_force`."""
        p = self.params
        v = curve_voltage(measured_force, p.curve_a, p.curve_b, p.curve_c)
        return np.minimum(v, p.v_max)


def contact_features(
    force: np.ndarray,
    taxel_pos: np.ndarray,
    taxel_normal: np.ndarray,
    params: TactileParams,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-pad contact detection, position and force from taxel forces.

    The position and force are linear in the taxel frames, so they come out in whatever frame
    the taxels are given in: the world ([N, 3, T, 3]), or each pad's link frame ([3, T, 3],
    broadcast over N; then transform the [N, 3, 3] results, which is much cheaper).

    Args:
        force: [N, 3, T] taxel normal forces (N).
        taxel_pos: [N, 3, T, 3] or [3, T, 3] taxel positions (m).
        taxel_normal: the same shape, outward taxel normals (unit).
    Returns:
        in_contact [N, 3] bool; position [N, 3, 3] (m; zeros where not in contact), the
        pressure-weighted mean of active taxels; force [N, 3, 3] (N), the vector sum of
        the active taxels' normal forces, the force each pad applies to the pen.
    """
    active = np.where(force > params.taxel_threshold, force, 0.0)
    total = active.sum(axis=-1)
    in_contact = total > params.contact_threshold
    weight = np.where(in_contact, 1.0 / np.where(in_contact, total, 1.0), 0.0)
    position = (active[..., None, :] @ taxel_pos)[..., 0, :] * weight[..., None]
    vector = (active[..., None, :] @ taxel_normal)[..., 0, :]
    vector = np.where(in_contact[..., None], vector, 0.0)
    return in_contact, position, vector
