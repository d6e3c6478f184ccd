"""The harness's tables in blocks: streamed to a sink, kept, and the memory check.

A run streamed block by block to a sink (blocks of a few rows, so that a short run spans many)
must hand over exactly the rows the same run keeps in its ``SimResult``, in order, for every
car and link, with a computer fault that removes rows and a lossy, jittered link whose rows
settle out of order. A run whose whole tables exceed the machine's memory is refused before it
starts, naming the size.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import agents.harness as harness
from agents.computer_faults import ComputerFault
from agents.config import with_duration
from agents.harness import simulate, table_bytes
from formation.launch.inprocess import build_links
from formation.scenario.document import as_scenario

ROOT = Path(__file__).resolve().parents[1]


class Collect:
    """A TableSink that keeps every block it is handed, in order."""

    def __init__(self) -> None:
        self.cars: dict[str, list[dict[str, np.ndarray]]] = {}
        self.links: dict[tuple[str, str], list[dict[str, np.ndarray]]] = {}

    def telemetry(self, car_id: str, block: dict[str, np.ndarray]) -> None:
        self.cars.setdefault(car_id, []).append(block)

    def link(self, key: tuple[str, str], block: dict[str, np.ndarray]) -> None:
        self.links.setdefault(key, []).append(block)


def _joined(blocks: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([b[k] for b in blocks]) for k in blocks[0]}


def test_streamed_blocks_are_the_kept_tables(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(harness, "CHUNK_ROWS", 7)
    scn = as_scenario(ROOT / "scenarios" / "jitter_loss.toml")
    cfg = with_duration(scn.to_sim_config(), 0.3)
    follower = next(c.car_id for c in cfg.cars if c.role == "follower")
    faults = [ComputerFault(follower, "pause", 0.1, 0.15)]
    kept = simulate(cfg, build_links(scn), faults)
    sink = Collect()
    streamed = simulate(cfg, build_links(scn), faults, sink=sink)
    assert streamed.telemetry == {} and streamed.links == {}
    assert streamed.guards == kept.guards
    assert set(sink.cars) == set(kept.telemetry)
    n_ticks = round(0.3 * cfg.timing.control_rate_hz)
    assert len(kept.telemetry[follower]["t_s"]) < n_ticks  # the pause removed rows
    for cid, table in kept.telemetry.items():
        assert len(sink.cars[cid]) > 3  # many blocks
        got = _joined(sink.cars[cid])
        assert list(got) == list(table)
        for name, col in table.items():
            assert got[name].dtype == col.dtype, name
            np.testing.assert_array_equal(got[name], col, err_msg=f"{cid} {name}")
    assert set(sink.links) == set(kept.links)
    for key, table in kept.links.items():
        got = _joined(sink.links[key])
        assert np.isnan(table["injected_delay_s"]).any()  # the link dropped samples
        for name, col in table.items():
            np.testing.assert_array_equal(got[name], col, err_msg=f"{key} {name}")


def test_a_run_too_large_for_memory_is_refused_before_it_starts() -> None:
    scn = as_scenario(ROOT / "scenarios" / "paper.toml")
    cfg = with_duration(scn.to_sim_config(), 1e12)
    assert table_bytes(cfg) > 1e17
    with pytest.raises(ValueError, match=r"keeps .* of telemetry in memory, more than"):
        simulate(cfg)


def test_table_bytes_counts_every_column_of_every_tick() -> None:
    scn = as_scenario(ROOT / "scenarios" / "paper.toml")
    cfg = with_duration(scn.to_sim_config(), 2.0)
    res = simulate(cfg)
    n = sum(len(t) * len(t["t_s"]) for t in res.telemetry.values())
    assert table_bytes(cfg) == 8 * n
