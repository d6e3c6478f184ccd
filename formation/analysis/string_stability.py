"""``formation analyze SCENARIO [--plot FILE] [--json FILE]``: string stability of a scenario.

Prints, per follower in chain order, sup_w |H(w)| of the linearised sampled-data transfer from
the predecessor's path to its own (``agents.string_stability``), the frequency of the peak and
the amplification predicted after k cars, then a verdict for the file's options; writes the
magnitude plot |H(w)| (one curve per distinct follower loop, and the product along the chain).
Exit 0 when the analysis ran (whatever the verdict), 2 on a bad scenario, 1 on an I/O error.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from agents.string_stability import ChainAnalysis


def analysis_dict(result: ChainAnalysis) -> dict[str, Any]:
    """The analysis as JSON-ready data (frequencies in rad/s)."""
    return {
        "string_stable": result.string_stable,
        "verdict": result.verdict(),
        "followers": [
            {"car": f.car_id, "follows": f.follows, "depth": f.depth, "sup_gain": f.sup_gain,
             "peak_omega_radps": f.peak_omega_radps, "amplification": f.amplification,
             "string_stable": f.string_stable}
            for f in result.followers
        ],
    }


def plot_magnitude(result: ChainAnalysis, path: Path, title: str) -> None:
    """Top: |H(w)| per distinct loop and the product along the chain to the last car (log-log,
    clipped at 1e-4). Bottom: |H(w)| near 1 on a linear scale, where the peak decides."""
    # lazy: matplotlib only when a figure is drawn
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    w = result.omega_radps
    fig = Figure(figsize=(7.5, 6.5))
    FigureCanvasAgg(fig)
    ax, bx = fig.add_subplot(2, 1, 1), fig.add_subplot(2, 1, 2)
    shown: list[np.ndarray] = []
    top = 2.0
    for f in result.followers:
        mag = result.magnitude[f.car_id]
        if any(np.array_equal(mag, m) for m in shown):
            continue
        shown.append(mag)
        label = f"|H| of {f.car_id} (sup {f.sup_gain:.4f} at {f.peak_omega_radps:.3g} rad/s)"
        ax.loglog(w, mag, label=label)
        bx.semilogx(w, mag, label=label)
        top = max(top, 2.0 * f.sup_gain)
    if len(result.followers) > 1:
        last = result.followers[-1]
        prod = np.ones_like(w)
        cur: str | None = last.car_id
        by_id = {f.car_id: f for f in result.followers}
        while cur in by_id:  # along the path from the last car up to the leader
            prod = prod * result.magnitude[cur]
            cur = by_id[cur].follows
        ax.loglog(w, np.maximum(prod, 1e-4), "--",
                  label=f"product to {last.car_id} (k = {last.depth})")
        top = max(top, 2.0 * float(np.max(prod)))
    ax.set_ylim(1e-4, top)
    worst = max((f.sup_gain for f in result.followers), default=1.0)
    bx.set_ylim(0.9, max(1.1, worst + 0.1 * (worst - 0.9)))
    bx.set_xlim(0.1, float(w[-1]))
    for a in (ax, bx):
        a.axhline(1.0, color="k", lw=0.8)
        a.set_ylabel("|H(j omega)|")
        a.grid(True, which="both", alpha=0.3)
    bx.set_xlabel("omega [rad/s]")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


