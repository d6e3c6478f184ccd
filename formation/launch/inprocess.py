"""A whole scenario in one process (the harness, simulated time), written as a run directory.

``run_inprocess(scenario, out_dir)`` builds each (predecessor, follower) link from the scenario's
impairment configuration (``bus.impairment.LinkImpairment(config, seed)``, seeds from
``Scenario.link_seeds()``: the same seeds the distributed run uses), runs
``agents.harness.simulate`` and writes the same run directory as a distributed run
(``formation/rundir/directory.py``): ``scenario.toml``, ``scenario.resolved.json``, ``cars/``,
``links/``, ``metrics.json`` (``formation/analysis/metrics.py``), ``recording.mcap``
(``formation/rundir/recording.py``), ``figures/`` and ``log/inprocess.log``. There is no
``timing/`` (no real-time loop) and no decoder, so no rejections. Reading the two directories
side by side gives the cost of distribution.

``metrics.json``'s ``run`` is an `formation.analysis.metrics_model.InprocessRun`: the wall-clock
seconds of the simulation, of writing (tables, metrics, recording) and of the figures.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from pathlib import Path

from agents.config import with_duration
from agents.harness import SimResult, simulate
from bus.impairment import LinkImpairment
from formation.analysis.chain_metrics import cut_at_divergence
from formation.analysis.metrics import (
    blend_window,
    compute_metrics,
    error_series,
    with_error_columns,
)
from formation.analysis.metrics_file import write_metrics
from formation.analysis.metrics_model import InprocessRun, Metrics
from formation.analysis.recoveries import recovery_verdict
from formation.rundir.directory import RunDirectory, default_run_path
from formation.rundir.meta import write_meta
from formation.scenario.document import Scenario, as_scenario
from formation.scenario.faults import (
    FAULTS_CSV,
    computer_faults,
    inprocess_rows,
    killed_for_good,
    write_faults_csv,
)


def build_links(scenario: Scenario) -> dict[tuple[str, str], LinkImpairment]:
    """One ``LinkImpairment`` per (predecessor, follower) pair, seeded by the scenario."""
    seeds = scenario.link_seeds()
    return {
        key: LinkImpairment(cfg, int(seeds[key]))
        for key, cfg in scenario.link_impairments().items()
    }


def write_result(
    run: RunDirectory,
    result: SimResult,
    rejected: Mapping[tuple[str, str], Mapping[str, int]] | None = None,
    killed: frozenset[str] = frozenset(),
    wall: InprocessRun | None = None,
) -> Metrics:
    """Write a SimResult's tables (with the error columns) and metrics.json; return the metrics.

    ``killed``: cars a declared fault kills for good
    (``formation.scenario.faults.killed_for_good``); ``wall``: the run's wall-clock costs so
    far (default: not measured)."""
    cfg = result.config
    series = cut_at_divergence(error_series(result.telemetry, cfg.cars), result.telemetry)
    tables = compute_metrics(
        result.telemetry,
        result.links,
        cfg.cars,
        eps_s={c.car_id: c.clutch_eps_s for c in cfg.cars},
        guards=result.guards,
        rejected=rejected,
        history_outcomes=result.history_outcomes,
        blend_window_s=blend_window(cfg.reference),
        series=series,
        kind="inprocess",
    )
    metrics = Metrics.assemble(
        tables, run=wall or InprocessRun(),
        recovery=recovery_verdict(tables.cars, cfg.timing.duration_s, killed))
    for cid, table in result.telemetry.items():
        run.write_telemetry(cid, with_error_columns(table, series[cid]))
    for (src, dst), table in result.links.items():
        run.write_link(src, dst, table)
    write_metrics(run, metrics)
    write_meta(run)
    return metrics


def run_inprocess(
    scenario: Scenario | str | Path,
    out_dir: str | Path | None = None,
    duration_s: float | None = None,
    plots: bool = True,
) -> Path:
    """Simulate a scenario in this process and write its run directory.

    Parameters
    ----------
    scenario : Scenario, or the path of a scenario file
    out_dir : the run directory; None: ``runs/<name>-<YYYYmmdd-HHMMSS>`` (unique)
    duration_s : override of ``[scenario] duration_s``, s (also in scenario.resolved.json)
    plots : draw the figures (``formation/analysis/plots.py``)

    Returns
    -------
    Path
        The run directory.
    """
    scn = as_scenario(scenario)
    cfg = with_duration(scn.to_sim_config(), duration_s)
    out = Path(out_dir) if out_dir is not None else default_run_path(scn.name)
    run = RunDirectory(out)
    if scn.source is not None:
        run.write_scenario(scn.source)
    else:
        run.write_scenario(text="# built in memory, not read from a file: see "
                                "scenario.resolved.json\n")
    resolved = scn.resolved_dict()
    if duration_s is not None:
        resolved["scenario"]["duration_s"] = cfg.timing.duration_s
    run.write_resolved(resolved)

    if scn.faults:  # partitions through the links, the rest in the harness (faults.py)
        write_faults_csv(run.path / FAULTS_CSV,
                         inprocess_rows(scn.faults, cfg.timing.control_rate_hz))
    t0 = time.perf_counter()
    result = simulate(cfg, build_links(scn), computer_faults(scn.faults))
    t1 = time.perf_counter()
    wall = InprocessRun(simulate_wall_s=t1 - t0)
    metrics = write_result(run, result, killed=killed_for_good(scn.faults), wall=wall)
    # lazy: foxglove-sdk only where recording.mcap is written
    from formation.rundir.recording import record_tables

    record_tables(scn, run.recording_path, result.telemetry, result.links, cfg.timing.duration_s)
    t2 = time.perf_counter()
    wall = wall.model_copy(update={"write_wall_s": t2 - t1})
    metrics = metrics.model_copy(update={"run": wall})
    write_metrics(run, metrics)
    if plots:
        from formation.analysis.plots import plot_run  # matplotlib only when figures are wanted

        plot_run(run.path)
        wall = wall.model_copy(update={"plots_wall_s": time.perf_counter() - t2})
        write_metrics(run, metrics.model_copy(update={"run": wall}))
    lines = [f"{scn.summary()}", f"run directory {run.path}"]
    lines += [f"{k} = {v:.3f}" for k, v in wall.model_dump().items() if isinstance(v, float)]
    (run.log_dir / "inprocess.log").write_text("\n".join(lines) + "\n", encoding="utf-8")
    return run.path
