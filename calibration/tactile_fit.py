"""`inhand calibrate tactile`: each taxel's curve F = a b v / (1 - b v) + c by Levenberg-Marquardt.

All taxels of a fingertip are fitted in one batched solve (`estimation.lm`, one problem per
taxel, [128, 3] unknowns). Samples where a taxel reads 0 V are in its dead zone (F <= c): they
carry no curve information and are left out of the residuals (their count is reported). Each
residual is relative, (F_model(v) - F) / max(F, f_floor), so the fit error is the mean relative
error the issue asks about. A taxel is flagged and left out instead of fitted when it is
`dead` (0 V throughout although the platform's force exceeds the curve's dead zone) or `stuck`
(a constant non-zero voltage while the force changes).
"""

from __future__ import annotations

import numpy as np
import torch

from calibration.recordings import TactilePress
from estimation.lm import LMConfig, Status, solve

F_FLOOR = 0.02  # N: relative residuals below this force are taken against it


def _model(x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    a, b, c = x[:, 0:1], x[:, 1:2], x[:, 2:3]
    bv = b * v
    return a * bv / (1.0 - bv) + c


def fit_tactile(recordings: list[TactilePress], v_max: float = 3.3) -> dict:
    """Per-taxel (a, b, c), fit errors and flags from one fingertip's presses."""
    force = np.concatenate([r.force for r in recordings])  # [T, 128]
    volt = np.concatenate([r.voltage for r in recordings])
    n_taxels = force.shape[1]
    flags = ["ok"] * n_taxels
    for k in range(n_taxels):
        if np.all(volt[:, k] == 0.0) and force[:, k].max() > 0.05:
            flags[k] = "dead"
        elif np.ptp(volt[:, k]) < 1e-9 and volt[:, k].max() > 0 and np.ptp(force[:, k]) > 0:
            flags[k] = "stuck"
    use = np.array([f == "ok" for f in flags])
    v = torch.from_numpy(volt.T[use].copy())  # [K, T]
    f = torch.from_numpy(force.T[use].copy())
    mask = (v > 0).to(torch.float64)
    scale = torch.clamp(f, min=F_FLOOR)
    # a start from the data: c below the smallest force that reads, b from the knee
    x0 = torch.tensor([[0.5, 0.2, 0.0]], dtype=torch.float64).repeat(len(v), 1)
    reading = torch.where(mask > 0, f, torch.full_like(f, np.inf))
    x0[:, 2] = 0.9 * reading.min(dim=1).values.clamp(max=1.0)

    def residual(x: torch.Tensor) -> torch.Tensor:
        return mask * (_model(x, v) - f) / scale

    def jacobian(x: torch.Tensor) -> torch.Tensor:
        a, b = x[:, 0:1], x[:, 1:2]
        bv = b * v
        d = 1.0 - bv
        da = bv / d
        db = a * v / d**2
        dc = torch.ones_like(v)
        return torch.stack([da, db, dc], dim=-1) * (mask / scale)[..., None]

    result = solve(residual, x0, jacobian, LMConfig(max_iter=200, tol=1e-14))
    fitted = result.x.numpy()
    pred = _model(result.x, v).numpy()
    rel = np.abs(pred - f.numpy()) / np.maximum(f.numpy(), F_FLOOR)
    m = mask.numpy() > 0
    per_taxel_err = np.array([rel[i][m[i]].mean() if m[i].any() else np.nan for i in range(len(v))])
    params = np.full((n_taxels, 3), np.nan)
    params[use] = fitted
    errors = np.full(n_taxels, np.nan)
    errors[use] = per_taxel_err
    status = np.full(n_taxels, -1)
    status[use] = result.status.numpy()
    converged = status[use] == Status.CONVERGED
    return {
        "a": params[:, 0],
        "b": params[:, 1],
        "c": params[:, 2],
        "fit_error": errors,  # mean relative error per taxel
        "mean_fit_error": float(np.nanmean(errors)),
        "flags": flags,
        "status": status,
        "converged_fraction": float(converged.mean()) if converged.size else 0.0,
        "dead_zone_samples": int((~m).sum()),
        "curve": {k: float(np.nanmedian(params[:, i])) for i, k in enumerate("abc")},
        "v_max": v_max,
    }
