"""Figures of a run directory, and the one-process run directory end to end."""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from formation import metrics as fm
from formation import plots
from formation import rundir as rd

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
ROOT = Path(__file__).resolve().parents[1]
DT = 1e-3


def _png_ok(path: Path, min_bytes: int = 8000) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, path
    assert len(data) > min_bytes, (path, len(data))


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
        m = fm.compute_metrics(run.read_telemetry(), run.read_links(), fm.chain_from_json(chain),
                               eps_s=2.5)
        run.write_metrics(m)
    return run


@pytest.fixture(scope="module")
def plotted(tmp_path_factory: pytest.TempPathFactory) -> tuple[rd.RunDirectory, list[Path]]:
    run = _synthetic_run(tmp_path_factory.mktemp("plots") / "run")
    return run, plots.plot_run(run.path)


def test_plot_run_writes_every_figure(plotted: tuple[rd.RunDirectory, list[Path]]) -> None:
    run, paths = plotted
    names = sorted(p.name for p in paths)
    assert names == ["chain_errors.png", "errors_log.png", "latency_f1__f2.png",
                     "latency_lead__f1.png", "time.png", "xy.png"]
    for p in paths:
        assert p.parent == run.figures_dir
        _png_ok(p)


def test_plot_run_from_resolved_only(tmp_path: Path) -> None:
    run = _synthetic_run(tmp_path / "run", with_metrics=False)
    chain = plots.chain_of_run(run, run.car_ids())
    assert chain["f2"].follows == "f1" and chain["lead"].role == "leader"
    (run.resolved_path).unlink()
    with pytest.raises(ValueError, match="cannot tell who follows whom"):
        plots.chain_of_run(run, run.car_ids())


def test_plot_run_with_a_car_that_never_ticked(tmp_path: Path) -> None:
    run = _synthetic_run(tmp_path / "run")
    rd.write_table(run.car_path("f1"), {c: np.empty(0) for c in rd.TELEMETRY_COLUMNS})  # no rows
    names = sorted(p.name for p in plots.plot_run(run.path))
    assert "time.png" in names and "errors_log.png" in names
    _png_ok(run.figures_dir / "errors_log.png", min_bytes=4000)


def test_cli_plot_on_a_non_run_directory(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "empty").mkdir()
    assert plots.cli_plot(argparse.Namespace(run=str(tmp_path / "empty"))) == 2
    err = capsys.readouterr().err
    assert "not a run directory" in err and "cars/" in err
    assert plots.cli_plot(argparse.Namespace(run=str(tmp_path / "missing"))) == 2
    assert "no such directory" in capsys.readouterr().err


def test_cli_plot_ok(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    run = _synthetic_run(tmp_path / "run")
    assert plots.cli_plot(argparse.Namespace(run=str(run.path))) == 0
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
def test_run_inprocess_paper_8s(tmp_path: Path) -> None:
    from agents.harness import simulate
    from formation.inprocess import build_links, run_inprocess
    from formation.scenario import load_scenario

    src = ROOT / "scenarios" / "paper.toml"
    out = run_inprocess(src, tmp_path / "run", duration_s=8.0)
    run = rd.RunDirectory.open(out)
    assert run.scenario_path.read_bytes() == src.read_bytes()
    resolved = run.read_resolved()
    assert resolved["scenario"]["duration_s"] == 8.0
    for name in ("time.png", "xy.png", "errors_log.png"):
        _png_ok(run.figures_dir / name)
    assert (run.log_dir / "inprocess.log").read_text().strip()

    # The same simulation again (deterministic from the seeds): the files hold its tables.
    scn = load_scenario(src)
    cfg = scn.to_sim_config()
    cfg = dataclasses.replace(cfg, timing=dataclasses.replace(cfg.timing, duration_s=8.0))
    res = simulate(cfg, build_links(scn))
    tel = run.read_telemetry()
    assert sorted(tel) == sorted(res.telemetry)
    for cid, table in res.telemetry.items():
        assert len(tel[cid]["t_s"]) == len(table["t_s"]) == 8000
        for col in rd.TELEMETRY_COLUMNS:
            np.testing.assert_allclose(tel[cid][col], np.asarray(table[col], float),
                                       rtol=1e-8, atol=1e-300, err_msg=f"{cid}.{col}")
    links = run.read_links()
    assert sorted(links) == sorted(res.links)

    # Metrics against numbers computed here directly from the harness's tables: all cars tick
    # on one grid, so p_{k-1}(t - T) is a row shift (no interpolation at all).
    m = run.read_metrics()
    assert m["run"]["mode"] == "inprocess"
    lead = next(c for c in res.config.cars if c.role == "leader")
    for c in res.config.cars:
        tab = res.telemetry[c.car_id]
        t = tab["t_s"]
        p = np.column_stack([tab["x_m"], tab["y_m"]])
        if c.role == "leader":
            e = np.hypot(p[:, 0] - tab["ref_x_m"], p[:, 1] - tab["ref_y_m"])
        else:
            shift = round(c.delay_s * cfg.timing.control_rate_hz)
            pred = res.telemetry[c.follows]
            q = np.column_stack([pred["x_m"], pred["y_m"]])
            e = np.full(t.size, np.nan)
            e[shift:] = np.linalg.norm(p[shift:] - q[:-shift], axis=1)
        sel = t >= c.clutch_eps_s
        mc = m["cars"][c.car_id]
        assert mc["rms_error_m"] == pytest.approx(math.sqrt(np.mean(e[sel] ** 2)), rel=1e-9)
        assert mc["max_error_m"] == pytest.approx(np.max(e[sel]), rel=1e-9)
        assert mc["guards"] == res.guards[c.car_id]
        assert mc["history_outcomes"] == res.history_outcomes[c.car_id]
        assert mc["loop"]["control_rate_hz"] == pytest.approx(cfg.timing.control_rate_hz)
        assert mc["rms_error_last10s_m"] is None and mc["max_error_blend_m"] is None  # 8 s run
        for key in ("rms_error_m", "max_error_m", "interp_error_bound_m"):
            assert math.isfinite(mc[key])
    for (src_id, dst_id), table in res.links.items():
        lk = m["links"][f"{src_id}->{dst_id}"]
        assert lk["samples"] == int(np.sum(np.asarray(table["duplicate"]) == 0))
        assert lk["lost"] == int(np.sum((np.asarray(table["duplicate"]) == 0)
                                        & (np.asarray(table["dropped"]) != 0)))
        assert math.isfinite(lk["latency_p50_s"]) and lk["stale_s"] is not None
        _png_ok(run.figures_dir / f"latency_{src_id}__{dst_id}.png", min_bytes=4000)
    assert m["chain"][0] == lead.car_id
