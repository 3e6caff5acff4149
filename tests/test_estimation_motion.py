"""The default estimator's motion model and spike test (issue 19): fast motion tracked without
lag, taxel spikes rejected before the features, and `inhand estimate` on the policy."""

from __future__ import annotations

import json
import math

import pytest
import torch

from estimation import synthetic
from estimation.default import DefaultSigmas
from estimation.estimator import Estimator, EstimatorConfig
from estimation.measurements import contact_measurement, reject_spikes

D = torch.float64


def _track(
    deg_per_step: float,
    beta: float,
    steps: int = 120,
    seed: int = 0,
    axis_motion: float | None = None,
) -> dict:
    """The default estimator on a pen swinging along a known trajectory: the tilt follows
    25 deg * sin(phase), the phase advancing so that the tilt's peak rate is `deg_per_step`,
    the tip sliding with it (10 mm * sin). Contacts come from the pen's geometry
    (`synthetic_pen`: points on its surface, normals into it), not from the estimator's
    factors, with noise on every taxel position (0.2 mm) and normal (0.02). Returns the axis
    errors (deg) and tip errors (mm) after 20 steps and the axis tilt series."""
    gen = torch.Generator().manual_seed(seed)
    amp = math.radians(25.0)
    omega = math.radians(deg_per_step) / amp  # rad of phase per step
    b = 1
    sigmas = DefaultSigmas() if axis_motion is None else DefaultSigmas(axis_motion=axis_motion)
    est = Estimator(EstimatorConfig(pen_radius=synthetic.RADIUS, contact_offset=0.0,
                                    motion_beta=beta, sigmas_default=sigmas), b)  # fmt: skip
    est.reset(torch.arange(b), torch.tensor([[0.0, 0.0, 1.0]], dtype=D), torch.zeros(b, 3))
    err_axis, err_tip, tilt_true, tilt_est = [], [], [], []
    for k in range(steps):
        th = amp * math.sin(omega * k)
        axis = torch.tensor([[math.sin(th), 0.3 * math.sin(th), math.cos(th)]], dtype=D)
        tip = torch.tensor([[0.01 * math.sin(omega * k), 0.0]], dtype=D)
        force, pos, normal = synthetic.synthetic_pen(axis, tip)
        pos = pos + 0.0002 * torch.randn(pos.shape, generator=gen, dtype=D)
        normal = normal + 0.02 * torch.randn(normal.shape, generator=gen, dtype=D)
        out = est.step(force, pos, normal, torch.tensor([0.5], dtype=D))
        u = axis[0] / axis[0].norm()
        if k >= 20:
            cos = float((out.axis[0] * u).sum().clamp(-1, 1))
            err_axis.append(math.degrees(math.acos(cos)))
            err_tip.append(1000 * float((out.tip[0, :2] - tip[0]).norm()))
        tilt_true.append(math.degrees(math.atan2(float(u[0]), float(u[2]))))
        tilt_est.append(math.degrees(math.atan2(float(out.axis[0, 0]), float(out.axis[0, 2]))))
    median = lambda v: sorted(v)[len(v) // 2]  # noqa: E731
    return {
        "axis": median(err_axis),
        "tip": median(err_tip),
        "true": torch.tensor(tilt_true),
        "est": torch.tensor(tilt_est),
    }


def _lag(true: torch.Tensor, est: torch.Tensor, max_lag: int = 15) -> int:
    """The delay (steps) at which the estimate best matches the earlier truth."""
    errs = [float((est[20 + k :] - true[20 : len(true) - k]).abs().mean()) for k in range(max_lag)]
    return min(range(max_lag), key=errs.__getitem__)


def test_fast_motion_is_tracked_without_lag():
    # the policy moves the pen ~0.6 deg per step (the scripted writing 0.07): up to 2x that
    slow, fast = _track(0.1, 1.0), _track(1.2, 1.0)
    # the error does not grow with speed: at 12x the speed within 0.3 deg / 0.3 mm of slow
    assert fast["axis"] < slow["axis"] + 0.3, (slow["axis"], fast["axis"])
    assert fast["tip"] < slow["tip"] + 0.3, (slow["tip"], fast["tip"])
    assert fast["axis"] < 1.0 and fast["tip"] < 1.0
    assert _lag(fast["true"], fast["est"]) == 0
    # a zero-motion prior (beta 0) as tight as the smoothing the estimator had before the
    # motion model (0.01) trails the same motion: the test can tell
    still = _track(1.2, 0.0, axis_motion=0.01)
    assert _lag(still["true"], still["est"]) >= 1


def test_the_default_damped_motion_model_keeps_up_with_fast_motion():
    beta = EstimatorConfig().motion_beta
    assert 0.0 < beta < 1.0  # damped: between constant velocity and the zero-motion prior
    slow, fast = _track(0.1, beta), _track(1.2, beta)
    assert fast["axis"] < slow["axis"] + 0.3, (slow["axis"], fast["axis"])
    assert fast["tip"] < slow["tip"] + 0.3, (slow["tip"], fast["tip"])
    assert fast["axis"] < 1.0 and fast["tip"] < 1.0
    assert _lag(fast["true"], fast["est"]) == 0


def _footprint(rows: int = 8, cols: int = 16) -> torch.Tensor:
    """A smooth pad footprint [rows * cols] (N): a Gaussian bump of 0.2 N peak, 2 taxels wide
    across, 4 along, centred off the grid's middle."""
    r = torch.arange(rows, dtype=D)[:, None]
    c = torch.arange(cols, dtype=D)[None, :]
    f = 0.2 * torch.exp(-(((r - 3.4) / 1.5) ** 2) - ((c - 9.2) / 3.0) ** 2)
    return torch.where(f > 0.01, f, 0.0).flatten()


def test_a_taxel_spike_is_rejected_and_the_footprint_kept():
    clean = _footprint()
    spiky = clean.clone()
    inside, outside = 3 * 16 + 8, 7 * 16 + 1  # a taxel in the footprint, one far from it
    spiky[inside] += 1.2
    spiky[outside] = 0.8
    out, mask = reject_spikes(spiky[None, None], 8, 16, ratio=3.0, floor=0.1)
    assert mask[0, 0].nonzero().flatten().tolist() == [inside, outside]
    assert out[0, 0, outside] == 0.0
    # the footprint's own taxels (peak included) all pass untouched
    keep = torch.ones_like(clean, dtype=torch.bool)
    keep[[inside, outside]] = False
    assert torch.equal(out[0, 0][keep], clean[keep])
    _, none = reject_spikes(clean[None, None], 8, 16, ratio=3.0, floor=0.1)
    assert not none.any()
    # what it buys: the centroid of a pad with the two spikes, with and without the test
    grid = torch.stack(torch.meshgrid(torch.arange(8.0), torch.arange(16.0), indexing="ij"), -1)
    pos = torch.cat([grid.reshape(-1, 2), torch.zeros(128, 1)], -1).to(D)[None, None] * 1e-3
    normal = torch.zeros_like(pos)
    normal[..., 2] = 1.0
    ref = contact_measurement(clean[None, None], pos, normal, 0.01, 0.05).position
    raw = contact_measurement(spiky[None, None], pos, normal, 0.01, 0.05).position
    cut = contact_measurement(out, pos, normal, 0.01, 0.05).position
    assert float((raw - ref).norm()) > 1e-3  # the spikes move the centroid by > 1 mm
    # the spike inside the footprint is zeroed, not restored: a sub-millimetre residue
    assert float((cut - ref).norm()) < 2e-4


@pytest.mark.slow
def test_estimate_runs_on_the_policy(tmp_path):
    from writing_rl.apps.cli import main

    out = tmp_path / "est.json"
    args = ["estimate", "--scenarios", "on_policy", "--steps", "12", "--json", str(out), "--quiet"]
    assert main(args) == 0

    def refuse(constant):
        raise AssertionError(f"non-standard JSON constant {constant}")

    report = json.loads(out.read_text(), parse_constant=refuse)  # empty bins: null, not NaN
    assert report["steps_measured"]["on_policy"] > 0
    for formulation in ("default", "paper"):
        metrics = report["formulations"][formulation]["on_policy"]
        assert set(metrics) == {"axis_deg", "ext_pos_mm", "ext_force_N", "int_pos_mm"}
        bins = report["bins"][formulation]["on_policy"]
        assert set(bins) == {"by_tilt", "by_speed"}
        assert list(bins["by_tilt"]) == ["0-5", "5-10", "10-20", "20-30", "30-90"]
        total = sum(b["steps"] for b in bins["by_tilt"].values())
        assert total == report["steps_measured"]["on_policy"]  # every step in one bin
        assert isinstance(report["lag_steps"][formulation]["on_policy"], int)
