"""``formation analyze SCENARIO [--plot FILE] [--json FILE]``: string stability of a scenario.

Prints, per follower in chain order, sup_w |H(w)| of the linearised sampled-data transfer from
the predecessor's path to its own (``agents.string_stability``), the frequency of the peak and
the amplification predicted after k cars, then a verdict for the file's options; writes the
magnitude plot |H(w)| (one curve per distinct follower loop, and the product along the chain).
Exit 0 when the analysis ran (whatever the verdict), 2 on a bad scenario, 1 on an I/O error.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from agents.string_stability import ChainAnalysis, analyze, format_table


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
    """|H(w)| per distinct loop and the product along the chain to the last car (log-log)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    w = result.omega_radps
    fig = Figure(figsize=(7.5, 4.5))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    shown: list[np.ndarray] = []
    for f in result.followers:
        mag = result.magnitude[f.car_id]
        if any(np.array_equal(mag, m) for m in shown):
            continue
        shown.append(mag)
        ax.loglog(w, mag, label=f"|H| of {f.car_id} (sup {f.sup_gain:.4f} at "
                                f"{f.peak_omega_radps:.3g} rad/s)")
    if result.followers:
        last = result.followers[-1]
        prod = np.ones_like(w)
        cur: str | None = last.car_id
        by_id = {f.car_id: f for f in result.followers}
        while cur in by_id:  # along the path from the last car up to the leader
            prod = prod * result.magnitude[cur]
            cur = by_id[cur].follows
        if len(result.followers) > 1:
            ax.loglog(w, prod, "--", label=f"product to {last.car_id} (k = {last.depth})")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_xlabel("omega [rad/s]")
    ax.set_ylabel("|H(j omega)|")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def cli_analyze(args: argparse.Namespace) -> int:
    """Print the table and the verdict, write the plot (and the JSON when asked)."""
    from formation.scenario import ScenarioError, load_scenario

    try:
        scn = load_scenario(args.scenario)
        sim = scn.to_sim_config()
    except (ScenarioError, ValueError) as exc:
        print(str(exc), file=sys.stderr)
        return 2
    result = analyze(sim)
    print(f"{scn.name}: linearised sampled-data transfer predecessor path -> follower path, "
          f"{sim.timing.control_rate_hz:g} Hz control, {sim.timing.publish_rate_hz:g} Hz poses")
    for line in format_table(result):
        print(line)
    plot = Path(args.plot) if args.plot else Path(f"{scn.name}-string-stability.png")
    try:
        plot_magnitude(result, plot, f"{scn.name}: |H| predecessor path -> follower path")
        print(f"magnitude plot: {plot}")
        if args.json:
            Path(args.json).write_text(json.dumps(analysis_dict(result), indent=2) + "\n",
                                       encoding="utf-8")
    except OSError as exc:
        print(f"formation analyze: {exc}", file=sys.stderr)
        return 1
    return 0
