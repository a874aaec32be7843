"""The paper's figure: level with reference, and inlet flow with its bounds, against time."""
from __future__ import annotations

import os
from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)

from tank_bringup_scripts.closed_loop import ClosedLoopResult  # noqa: E402
from tank_plant.model import TankParameters  # noqa: E402

STYLE = {"nmpc": {"color": "tab:blue", "label": "NMPC"}, "lmpc": {"color": "tab:red", "label": "LMPC", "linestyle": "--"},
         "ltv": {"color": "tab:green", "label": "LTV", "linestyle": "-."}}


def plot_results(results: Sequence[ClosedLoopResult], params: TankParameters, path: str | os.PathLike[str], title: str = "") -> None:
    fig, (ax_h, ax_q) = plt.subplots(2, 1, sharex=True, figsize=(8, 6), constrained_layout=True)
    first = results[0]
    ax_h.step(first.t, first.reference, where="post", color="k", linewidth=1.0, label="reference")
    for result in results:
        style = STYLE.get(result.mode, {"label": result.mode})
        ax_h.plot(result.t, result.level, **style)
        ax_q.step(result.t, result.inlet_flow, where="post", **style)
    for bound in (params.q_min, params.q_max):
        ax_q.axhline(bound, color="0.4", linestyle=":", linewidth=1.0)
    ax_h.set_ylabel("level h [m]")
    ax_q.set_ylabel("inlet flow q_in [m³/s]")
    ax_q.set_xlabel("time t [s]")
    ax_h.legend(loc="upper right")
    ax_q.legend(loc="upper right")
    for ax in (ax_h, ax_q):
        ax.grid(True, alpha=0.3)
    if title:
        ax_h.set_title(title)
    fig.savefig(path, dpi=120)
    plt.close(fig)
