"""The gap report's plots: the test trial's residual (simulated minus measured) before and
after the named effects, one PNG per subsystem (matplotlib, imported when a plot is drawn)."""

from __future__ import annotations

from pathlib import Path


def plot_residuals(traces: dict, path: Path, subsystem: str) -> None:
    """`path` (PNG) from one subsystem's `_traces` (`before`, `after`, `measured` [T, channels],
    `t` [T] s): the joints' first three channels in mrad, the taxels' spread and mean in mV."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = traces["t"]
    fig, axes = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True)
    for ax, key in zip(axes, ("before", "after"), strict=True):
        r = (traces[key] - traces["measured"]) * 1000
        if subsystem == "joints":
            for j in range(3):
                ax.plot(t, r[:, j], lw=0.8)
            ax.set_ylabel("residual / mrad")
        else:  # taxels: the spread over taxels and their mean
            ax.fill_between(t, r.min(axis=1), r.max(axis=1), color="0.8", lw=0)
            ax.plot(t, r.mean(axis=1), lw=0.8, color="C0")
            ax.set_ylabel("residual / mV")
        ax.set_title(
            f"{subsystem}: test-trial residual (sim - measured), {key} the named effects",
            fontsize=9,
        )
    axes[-1].set_xlabel("t / s")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
