"""The figure of an offline replay (``etpo simulate --replay --plot``): the bracket over the measured
output with every reading and the transmitted ones marked, and the bracket of each unmeasured state."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from etpo.design_tool.replay import ReplayResult

__all__ = ["replay_figure"]


def replay_figure(result: ReplayResult) -> Figure:
    """One panel per output (bracket ``C lower .. C upper``, readings, samples sent, uncovered
    readings), then one per state no output row sees (its bracket alone: nothing measures it)."""
    sysm = result.design.system
    unseen = [j for j in range(sysm.n) if not np.any(sysm.C[:, j] > 0)]
    rows = sysm.r + len(unseen)
    fig = Figure(figsize=(10, 2.6 * rows + 0.4), layout="constrained")
    axes = fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0]
    t = result.t
    sent_t = np.array([ev.t for ev in result.events])
    sent_i = np.searchsorted(t, sent_t)
    bad = ~result.covered
    lo, hi = result.out_lower, result.out_upper
    for i in range(sysm.r):
        ax = axes[i]
        ax.fill_between(t, lo[:, i], hi[:, i], step=None, alpha=0.3, color="tab:blue", label="bracket C [lower, upper]")
        ax.plot(t, result.y[:, i], ".", ms=2, color="black", label="readings")
        ax.plot(sent_t, result.y[sent_i, i], "o", ms=4, mfc="none", color="tab:orange", label="sent")
        if np.any(bad):
            ax.plot(t[bad], result.y[bad, i], "x", ms=4, color="tab:red", label="outside the bracket")
        top = result.uncertainty.y_max[i]
        if np.isfinite(top):
            ax.axhline(top, color="grey", lw=0.8, ls="--", label="sensor limit")
        ax.set_ylabel(sysm.output_names[i] if hasattr(sysm, "output_names") else f"y{i + 1}")
        ax.legend(loc="upper right", fontsize=7, ncols=5)
    for k, j in enumerate(unseen):
        ax = axes[sysm.r + k]
        ax.fill_between(t, result.lower[:, j], result.upper[:, j], alpha=0.3, color="tab:green", label="bracket")
        name = sysm.state_names[j] if hasattr(sysm, "state_names") else f"x{j + 1}"
        ax.set_ylabel(f"{name} (not measured)")
        ax.legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("t [s]")
    s = result.summary()
    fig.suptitle(
        f"replay: {s['transmissions']} of {s['periodic_equivalent']} readings sent, "
        f"output coverage {s['output_coverage']:.3f}" + ("" if s["guaranteed"] else " (not guaranteed)"),
        fontsize=10,
    )
    return fig
