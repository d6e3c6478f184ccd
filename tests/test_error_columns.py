"""The run directory's per-car tables carry the local and global errors (true positions)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agents.laws.gpi_truth import TRUTH_COLUMNS
from formation.launch.inprocess import run_inprocess
from formation.rundir.directory import ERROR_COLUMNS, TELEMETRY_COLUMNS, read_json, read_table
from formation.scenario.document import packaged_scenario


@pytest.fixture(scope="module")
def chain_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("errcols") / "run"
    return run_inprocess(packaged_scenario("chain3"), out, duration_s=4.0, plots=False)


def test_error_columns_follow_the_telemetry_columns(chain_run: Path) -> None:
    for car in ("L", "F1", "F2", "F3"):
        table = read_table(chain_run / "cars" / f"{car}.parquet")
        # the runtime's columns, the GPI law's own (its observer input b), its observer's truth
        # (one process), then the errors
        assert tuple(table) == (TELEMETRY_COLUMNS + ("bx_mps2", "by_mps2") + TRUTH_COLUMNS
                                + ERROR_COLUMNS)


def test_error_columns_agree_with_metrics_and_with_the_true_paths(chain_run: Path) -> None:
    m = read_json(chain_run / "metrics.json")
    tel = {c: read_table(chain_run / "cars" / f"{c}.parquet") for c in ("L", "F1", "F2", "F3")}
    lead = tel["L"]
    # Leader: |p - p*| from its own columns; no global error.
    e_lead = np.hypot(lead["x_m"] - lead["ref_x_m"], lead["y_m"] - lead["ref_y_m"])
    np.testing.assert_allclose(lead["err_local_m"], e_lead, rtol=1e-12, atol=1e-15)
    assert np.all(np.isnan(lead["err_global_m"]))
    for car, pred, depth in (("F1", "L", 1), ("F2", "F1", 2), ("F3", "F2", 3)):
        t = tel[car]
        eps = m["cars"][car]["eps_s"]
        # The metrics' RMS from the raw positions alone: at 1 kHz with T = 0.5 s, p_{k-1}(t - T)
        # and p_L(t - D_k) are rows of the predecessor's and the leader's own tables.
        k = int(round(0.5 / 1e-3))
        assert np.allclose(np.diff(t["t_s"]), 1e-3) and eps > depth * 0.5
        sel = np.flatnonzero(t["t_s"] >= eps)
        p_all = np.column_stack([t["x_m"][sel], t["y_m"][sel]])
        q_all = np.column_stack([tel[pred]["x_m"][sel - k], tel[pred]["y_m"][sel - k]])
        l_all = np.column_stack([lead["x_m"][sel - depth * k], lead["y_m"][sel - depth * k]])
        rms = float(np.sqrt(np.mean(np.sum((p_all - q_all) ** 2, axis=1))))
        assert rms == pytest.approx(m["cars"][car]["rms_error_m"], rel=1e-9)
        g = float(np.sqrt(np.mean(np.sum((p_all - l_all) ** 2, axis=1))))
        assert g == pytest.approx(m["cars"][car]["global_rms_error_m"], rel=1e-9)
        # The columns, row by row, at rows where t - T lands on the predecessor's grid.
        rows = np.arange(k + 1000, t["t_s"].size, 500)
        p = np.column_stack([t["x_m"][rows], t["y_m"][rows]])
        q = np.column_stack([tel[pred]["x_m"][rows - k], tel[pred]["y_m"][rows - k]])
        np.testing.assert_allclose(t["err_local_m"][rows], np.linalg.norm(p - q, axis=1),
                                   rtol=1e-9, atol=1e-12)
        ql = np.column_stack([lead["x_m"][rows - depth * k], lead["y_m"][rows - depth * k]])
        valid = rows - depth * k >= 0
        np.testing.assert_allclose(t["err_global_m"][rows][valid],
                                   np.linalg.norm(p - ql, axis=1)[valid], rtol=1e-9, atol=1e-12)
