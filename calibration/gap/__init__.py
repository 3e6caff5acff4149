"""The gap workflow (`inhand gap`, `inhand gap-benchmark`): which effect of the library
(`calibration.effects`) the simulator is missing, and how much the gap shrinks once it is
added. `workflow.run_gap` runs each subsystem on its own recordings and merges the reports;
`joints` and `taxels` are the two subsystems' workflows (nominal fit, forward rounds, backward
pass, final refit), on `joint_refit` (candidate servo models replayed in one MuJoCo batch, the
Levenberg-Marquardt fit with the gains' prior) and `taxel_refit` (the fingertip's curve with
the taxel effects); `selection` holds the trial split, BIC and the gates both share,
`diagnostics` the residual statistics before and after, `structure` the tests for structure
left; `report` writes report.json, report.md and calibration.json, `plots` the residual plots,
and `benchmark` is the test protocol over seeds (`inhand gap-benchmark`). Its modules may
import `calibration`'s shared modules (effects, recordings, joint_fit's groupings, the replays
`joint_sim` and `taxel_model`, files, errors), `estimation` and `writing_rl`, and each other
as `calibration.gap.<module>`, never this package itself (which imports them); nothing else
in `calibration` imports them.
"""

from __future__ import annotations

from calibration.gap.joint_refit import GAIN_PRIOR_LOG_SD
from calibration.gap.joints import run_joint_gap
from calibration.gap.report import write_report
from calibration.gap.taxels import run_tactile_gap
from calibration.gap.workflow import run_gap

__all__ = ["GAIN_PRIOR_LOG_SD", "run_gap", "run_joint_gap", "run_tactile_gap", "write_report"]
