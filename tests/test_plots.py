"""Figures of a run directory, and the one-process run directory end to end."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure

from formation.analysis import metrics as fm
from formation.analysis import plots
from formation.analysis.metrics_file import load_metrics, write_metrics
from formation.analysis.metrics_model import InprocessRun, Metrics
from formation.analysis.recoveries import recovery_verdict
from formation.cli.tools import cli_plot
from formation.rundir import directory as rd

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
ROOT = Path(__file__).resolve().parents[1]
DT = 1e-3


def _synthetic_run(path: Path, with_metrics: bool = True) -> rd.RunDirectory:
    run = rd.RunDirectory(path)
    t = np.arange(0.0, 6.0, DT)

    def circle(tt: np.ndarray) -> np.ndarray:
        return np.column_stack([4 * np.cos(0.5 * tt), 4 * np.sin(0.5 * tt)])

    for cid, delay, off in (("lead", 0.0, 0.0), ("f1", 0.5, 0.01), ("f2", 1.0, 0.02)):
        tab = {c: np.zeros(t.size) for c in rd.TELEMETRY_COLUMNS}
        tab["t_s"] = t
        p = circle(t - delay) + off * np.exp(-t)[:, None]
        tab["x_m"], tab["y_m"] = p[:, 0], p[:, 1]
        ref = circle(t)
        tab["ref_x_m"], tab["ref_y_m"] = ref[:, 0] + 1e-3 * np.sin(t), ref[:, 1]
        tab["v_mps"] += 2.0
        tab["w_radps"] += 0.5
        tab["theta_rad"] = np.arctan2(p[:, 1], p[:, 0]) + np.pi / 2
        tab["z1x"] = np.sin(3 * t)
        run.write_telemetry(cid, tab)
    rng = np.random.default_rng(3)
    n = 600
    ts = np.arange(n) * 0.01
    dropped = (rng.random(n) < 0.05).astype(float)
    t_rcv = np.where(dropped == 1, np.nan, ts + 1e-3 + rng.exponential(2e-4, n))
    link = dict(seq=np.arange(n), t_source_s=ts, t_arrival_s=ts, injected_delay_s=np.zeros(n),
                t_receive_s=t_rcv, dropped=dropped, duplicate=np.zeros(n))
    run.write_link("lead", "f1", link)
    run.write_link("f1", "f2", link)
    chain = [dict(id="lead", role="leader"),
             dict(id="f1", role="follower", follows="lead", delay_s=0.5),
             dict(id="f2", role="follower", follows="f1", delay_s=0.5)]
    run.write_resolved({"cars": chain})
    if with_metrics:
        tables = fm.compute_metrics(run.read_telemetry(), run.read_links(),
                                    fm.chain_from_json(chain), eps_s=2.5)
        write_metrics(run, Metrics.assemble(tables, run=InprocessRun(),
                                            recovery=recovery_verdict(tables.cars, 6.0)))
    return run


def _capture(monkeypatch: pytest.MonkeyPatch) -> dict[str, Figure]:
    """Keep every figure plot_run draws, by file name (they are still written)."""
    figs: dict[str, Figure] = {}
    save = plots._save

    def keep(fig: Figure, path: Path) -> Path:
        figs[path.name] = fig
        return save(fig, path)

    monkeypatch.setattr(plots, "_save", keep)
    return figs


@pytest.fixture()
def plotted(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    run = _synthetic_run(tmp_path / "run")
    figs = _capture(monkeypatch)
    return run, plots.plot_run(run.path), figs


def _lines(ax) -> dict[str, np.ndarray]:
    """The (n, 2) data of every labelled line of an axes, by label."""
    return {ln.get_label(): np.asarray(ln.get_xydata()) for ln in ax.get_lines()
            if not ln.get_label().startswith("_")}


# The synthetic run's errors, from its construction: p_f1(t) = c(t - 0.5) + 0.01 e^-t (1, 1),
# p_f2(t) = c(t - 1) + 0.02 e^-t (1, 1), the leader on c(t) with p* = c(t) + (1e-3 sin t, 0).
def _expected_error(label: str, t: np.ndarray) -> np.ndarray:
    r2 = math.sqrt(2.0)
    return {
        "lead |p - p*|": 1e-3 * np.abs(np.sin(t)),
        "f1 local": r2 * 0.01 * np.exp(-t),
        "f2 local": r2 * abs(0.02 - 0.01 * math.exp(0.5)) * np.exp(-t),
        "f2 global": r2 * 0.02 * np.exp(-t),
    }[label]


def test_plot_run_writes_every_figure(plotted) -> None:
    run, paths, figs = plotted
    names = sorted(p.name for p in paths)
    assert names == ["chain_errors.png", "errors_log.png", "latency_f1__f2.png",
                     "latency_lead__f1.png", "time.png", "xy.png"]
    assert {"errors_log.png", "latency_lead__f1.png", "time.png", "xy.png"} <= set(figs)
    for p in paths:
        assert p.parent == run.figures_dir
        assert p.read_bytes()[:8] == PNG_SIGNATURE, p


def test_xy_figure_draws_each_path_and_the_reference(plotted) -> None:
    run, _, figs = plotted
    tel = run.read_telemetry()
    (ax,) = figs["xy.png"].axes
    lines = _lines(ax)
    assert set(lines) == {"lead", "f1", "f2", "p* (reference)"}
    for cid in ("lead", "f1", "f2"):
        xy = lines[cid]
        path = np.column_stack([tel[cid]["x_m"], tel[cid]["y_m"]])
        np.testing.assert_array_equal(xy[0], path[0])  # starts and ends where the car did
        np.testing.assert_array_equal(xy[-1], path[-1])
        # every plotted point is a row of the car's path (a decimation, nothing invented)
        rows = {tuple(r) for r in path}
        assert xy.shape[0] >= 100 and all(tuple(r) in rows for r in xy)
    ref = lines["p* (reference)"]
    ref_rows = {tuple(r) for r in np.column_stack([tel["lead"]["ref_x_m"], tel["lead"]["ref_y_m"]])}
    assert all(tuple(r) in ref_rows for r in ref)
    assert ax.get_xlabel() == "x (m)" and ax.get_ylabel() == "y (m)"


def test_time_figure_panels_hold_the_columns_and_the_errors(plotted) -> None:
    run, _, figs = plotted
    tel = run.read_telemetry()
    axes = np.array(figs["time.png"].axes).reshape(4, 2)
    x_lines = _lines(axes[0, 0])
    for cid in ("lead", "f1", "f2"):
        t, x = x_lines[cid][:, 0], x_lines[cid][:, 1]
        np.testing.assert_allclose(x, np.interp(t, tel[cid]["t_s"], tel[cid]["x_m"]), atol=1e-12)
    np.testing.assert_allclose(_lines(axes[1, 1])["f2"][:, 1], 2.0)  # v column
    z1 = _lines(axes[3, 0])["lead"]
    np.testing.assert_allclose(z1[:, 1], np.sin(3 * z1[:, 0]), atol=1e-12)
    err = _lines(axes[1, 0])
    assert set(err) == {"lead |p - p*|", "f1 local", "f2 local", "f2 global"}  # f1: g = e
    for label, xy in err.items():
        t, e = xy[:, 0], xy[:, 1]
        sel = t >= 1.0  # the followers' predecessors have rows at t - T
        np.testing.assert_allclose(e[sel], _expected_error(label, t[sel]), rtol=1e-6, atol=1e-12)
    assert axes[1, 0].get_ylabel() == "error (m)" and axes[3, 1].get_xlabel() == "t (s)"


def test_errors_log_figure_is_log_scale_with_the_errors(plotted) -> None:
    _, _, figs = plotted
    (ax,) = figs["errors_log.png"].axes
    assert ax.get_yscale() == "log"
    lines = _lines(ax)
    assert set(lines) == {"lead |p - p*|", "f1 local", "f2 local", "f2 global"}
    for label, xy in lines.items():
        t, e = xy[:, 0], xy[:, 1]
        sel = (t >= 1.0) & np.isfinite(e)
        assert np.count_nonzero(sel) > 100
        np.testing.assert_allclose(e[sel], _expected_error(label, t[sel]), rtol=1e-6, atol=1e-12)


def test_latency_figure_counts_the_delivered_copies(plotted) -> None:
    run, _, figs = plotted
    link = run.read_links()[("lead", "f1")]
    t_rcv = np.asarray(link["t_receive_s"], dtype=float)
    delivered = (np.asarray(link["dropped"]) == 0) & np.isfinite(t_rcv)
    lat_ms = (t_rcv - np.asarray(link["t_source_s"], dtype=float))[delivered] * 1e3
    (ax,) = figs["latency_lead__f1.png"].axes
    heights = np.array([p.get_height() for p in ax.patches])
    assert heights.sum() == delivered.sum()  # every delivered copy is in one bin
    lost = int(np.sum(np.asarray(link["dropped"]) != 0))
    assert lost > 0 and ax.get_title() == f"lead -> f1: {len(link['seq'])} samples, {lost} lost"
    lo = min(p.get_x() for p in ax.patches)
    hi = max(p.get_x() + p.get_width() for p in ax.patches)
    assert lo <= lat_ms.min() and hi >= lat_ms.max()
    assert f"p50 {np.percentile(lat_ms, 50):.3f} ms" in _lines(ax)


def test_plot_run_from_resolved_only(tmp_path: Path) -> None:
    run = _synthetic_run(tmp_path / "run", with_metrics=False)
    chain = plots.chain_of_run(run, run.car_ids())
    assert chain["f2"].follows == "f1" and chain["lead"].role == "leader"
    (run.resolved_path).unlink()
    with pytest.raises(ValueError, match="cannot tell who follows whom"):
        plots.chain_of_run(run, run.car_ids())


def test_plot_run_with_a_car_that_never_ticked(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """f1 has no rows: it is left out, and so is f2's local error (it needs f1's path)."""
    run = _synthetic_run(tmp_path / "run")
    rd.write_table(run.car_path("f1"), {c: np.empty(0) for c in rd.TELEMETRY_COLUMNS})  # no rows
    figs = _capture(monkeypatch)
    names = sorted(p.name for p in plots.plot_run(run.path))
    assert "time.png" in names and "errors_log.png" in names
    (ax,) = figs["errors_log.png"].axes
    lines = _lines(ax)
    assert set(lines) == {"lead |p - p*|", "f2 global"}
    t, e = lines["f2 global"][:, 0], lines["f2 global"][:, 1]
    sel = t >= 1.0
    np.testing.assert_allclose(e[sel], _expected_error("f2 global", t[sel]), rtol=1e-6)


def test_cli_plot_on_a_non_run_directory(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "empty").mkdir()
    assert cli_plot(argparse.Namespace(run=str(tmp_path / "empty"))) == 2
    err = capsys.readouterr().err
    assert "not a run directory" in err and "cars/" in err
    assert cli_plot(argparse.Namespace(run=str(tmp_path / "missing"))) == 2
    assert "no such directory" in capsys.readouterr().err


def test_cli_plot_ok(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    run = _synthetic_run(tmp_path / "run")
    assert cli_plot(argparse.Namespace(run=str(run.path))) == 0
    printed = capsys.readouterr().out.split()
    assert str(run.figures_dir / "xy.png") in printed


def test_decimate_keeps_extrema() -> None:
    t = np.arange(100_000) * DT
    y = np.sin(t)
    y[12_345] = 7.0
    y[54_321] = -9.0
    y[777] = np.nan
    td, yd = plots.decimate(t, y, 4000)
    assert td.size <= 4000
    assert np.nanmax(yd) == 7.0 and np.nanmin(yd) == -9.0
    assert np.all(np.diff(td) >= 0)  # still in time order
    assert t[12_345] in td
    t2, y2 = plots.decimate(t[:100], y[:100], 4000)
    assert t2 is not None and np.array_equal(y2, y[:100], equal_nan=True)


# ------------------------------------------------------------------ end to end (harness)
def test_run_inprocess_paper_8s(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The one-process run directory: its tables have the run's grid and the reference, its
    metrics agree with errors recomputed here from those tables, its figures draw them."""
    from agents.references import make_reference
    from formation.launch.inprocess import run_inprocess
    from formation.scenario.document import load_scenario

    src = ROOT / "scenarios" / "paper.toml"
    figs = _capture(monkeypatch)
    out = run_inprocess(src, tmp_path / "run", duration_s=8.0)
    run = rd.RunDirectory.open(out)
    assert run.scenario_path.read_bytes() == src.read_bytes()
    resolved = run.read_resolved()
    assert resolved["scenario"]["duration_s"] == 8.0
    assert (run.log_dir / "inprocess.log").read_text().strip()
    cfg = load_scenario(src).to_sim_config()
    rate = cfg.timing.control_rate_hz

    # The tables: one row per control tick on the grid k / rate, the leader's reference p*(t).
    tel = run.read_telemetry()
    assert sorted(tel) == sorted(c.car_id for c in cfg.cars)
    for table in tel.values():
        np.testing.assert_allclose(table["t_s"], np.arange(8000) / rate, atol=1e-9)
    lead = next(c for c in cfg.cars if c.role == "leader")
    ref = make_reference(cfg.reference)
    t_l = tel[lead.car_id]["t_s"]
    p_star = np.array([ref.evaluate(float(t)).p for t in t_l[::500]])
    np.testing.assert_allclose(tel[lead.car_id]["ref_x_m"][::500], p_star[:, 0], atol=1e-12)
    np.testing.assert_allclose(tel[lead.car_id]["ref_y_m"][::500], p_star[:, 1], atol=1e-12)
    assert (tel[lead.car_id]["x_m"][0], tel[lead.car_id]["y_m"][0]) == pytest.approx(
        (lead.initial.x_m, lead.initial.y_m), abs=1e-12)

    # Metrics against numbers computed here from the tables on disk: all cars tick on one
    # grid, so p_{k-1}(t - T) is a row shift (no interpolation at all).
    m = load_metrics(run)
    assert m.run.mode == "inprocess"
    for c in cfg.cars:
        tab = tel[c.car_id]
        t = tab["t_s"]
        p = np.column_stack([tab["x_m"], tab["y_m"]])
        if c.role == "leader":
            e = np.hypot(p[:, 0] - tab["ref_x_m"], p[:, 1] - tab["ref_y_m"])
        else:
            shift = round(c.delay_s * rate)
            pred = tel[str(c.follows)]
            q = np.column_stack([pred["x_m"], pred["y_m"]])
            e = np.full(t.size, np.nan)
            e[shift:] = np.linalg.norm(p[shift:] - q[:-shift], axis=1)
        sel = t >= c.clutch_eps_s
        mc = m.cars[c.car_id]
        assert mc.rms_error_m == pytest.approx(math.sqrt(np.mean(e[sel] ** 2)), rel=1e-9)
        assert mc.max_error_m == pytest.approx(np.max(e[sel]), rel=1e-9)
        assert mc.guards.s_min == int(np.sum(tab["guard_s_min"] != 0))
        assert mc.loop is None  # no real-time loop in one process
        assert mc.rms_error_last10s_m is None and mc.max_error_blend_m is None  # 8 s run
        if c.role == "follower":  # the leader's error interpolates nothing
            assert math.isfinite(mc.interp_error_bound_m)
        # the error panel of time.png draws this error
        err = _lines(np.array(figs["time.png"].axes).reshape(4, 2)[1, 0])
        label = f"{c.car_id} |p - p*|" if c.role == "leader" else f"{c.car_id} local"
        te, ee = err[label][:, 0], err[label][:, 1]
        mine = np.interp(te, t, e)  # NaN before t = T, where the figure extrapolates the pre-roll
        ok = np.isfinite(mine)
        assert np.count_nonzero(ok) > 1000
        np.testing.assert_allclose(ee[ok], mine[ok], rtol=1e-9, atol=1e-12)
    for (src_id, dst_id), table in run.read_links().items():
        lk = m.links[f"{src_id}->{dst_id}"]
        first = np.asarray(table["duplicate"]) == 0
        assert lk.samples == int(np.sum(first)) > 700  # 100 Hz over 8 s (and the pre-roll)
        assert lk.lost == int(np.sum(first & (np.asarray(table["dropped"]) != 0)))
        assert math.isfinite(lk.latency_p50_s) and lk.stale_s is not None
        (ax,) = figs[f"latency_{src_id}__{dst_id}.png"].axes
        assert sum(p.get_height() for p in ax.patches) == lk.delivered + lk.duplicates
    assert m.chain[0] == lead.car_id
