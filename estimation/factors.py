"""The estimator's factors: named residuals with their sigmas in physical units.

Every factor is a function of the step's variables and measurements that returns a whitened
residual block [B, k] (residual / sigma; gated blocks are zero where their contact is lost).
`FACTORS` lists them all, per formulation, with sigma and unit, so reports and tests can name
them. The formulations that use them are in `estimation.default` and `estimation.paper`.
"""

from __future__ import annotations

from dataclasses import dataclass

from estimation.errors import UnknownFactorError


@dataclass(frozen=True)
class FactorSpec:
    name: str
    formulation: str  # "default" | "paper" | "both"
    sigma: float
    unit: str
    meaning: str


FACTORS = (
    # the paper's factors (Sec. IV-A), as written
    FactorSpec("object_prior", "paper", 0.05, "1", "p_obj - p_prior, at every step"),
    FactorSpec(
        "object_pose", "paper", 0.05, "1", "p_obj - (x2 - x1) x (x3 - x1) / (|x2 - x1| |x3 - x1|)"
    ),
    FactorSpec(
        "int_consistency",
        "both",
        0.002,
        "m",
        "x_int,t - x_int,t-1 (holds the contact position on loss)",
    ),
    FactorSpec(
        "int_force_consistency",
        "both",
        0.2,
        "N",
        "f_int,t - f_int,t-1 (holds the contact force on loss)",
    ),
    FactorSpec("int_position", "both", 0.0005, "m", "x_int - pressure-weighted taxel position"),
    FactorSpec("int_force", "both", 0.05, "N", "f_int - vector sum of taxel forces"),
    FactorSpec("ext_position", "paper", 0.001, "m", "x_ext - (x_cm + p_obj Delta)"),
    FactorSpec("ext_force_balance", "paper", 0.05, "N", "f_ext - (m g - sum (f_int)_z)"),
    FactorSpec("ext_force_consistency", "both", 0.1, "N", "f_ext,t - f_ext,t-1"),
    # the default formulation's factors
    FactorSpec(
        "axis_normal",
        "default",
        0.015,
        "1",
        "n_i . u: a fingertip's contact normal is perpendicular to the pen axis",
    ),
    FactorSpec(
        "contact_line",
        "default",
        0.0005,
        "m",
        "(p_i - x_tip) . (u x n_i): the axis meets the contact normal line through centroid p_i",
    ),
    FactorSpec(
        "footprint_axis",
        "default",
        0.015,
        "1",
        "b_i . u: the axis lies along footprint i's elongation a_i (b_i = w_i n_i x a_i, w_i the "
        "footprint fit's confidence, 0 where there is none)",
    ),
    FactorSpec("unit_axis", "default", 0.001, "1", "|u|^2 - 1"),
    FactorSpec(
        "axis_motion",
        "default",
        0.03,
        "1",
        "u_t - (u_t-1 + beta (u_t-1 - u_t-2)): constant-velocity motion (per 20 ms step)",
    ),
    FactorSpec(
        "tip_motion",
        "default",
        0.003,
        "m",
        "x_tip,t - (x_tip,t-1 + beta (x_tip,t-1 - x_tip,t-2)) (per step)",
    ),
    FactorSpec("axis_prior", "default", 0.2, "1", "u - u_prior, on an episode's first step"),
    FactorSpec(
        "wrist_load_balance",
        "default",
        0.02,
        "N",
        "f_ext - (wrist load in the air - wrist load now)",
    ),
)


def sigma(name: str) -> float:
    for f in FACTORS:
        if f.name == name:
            return f.sigma
    raise UnknownFactorError(f"no factor named {name!r}")
