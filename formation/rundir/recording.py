"""``recording.mcap`` of a run and the live Foxglove WebSocket view, with the Foxglove SDK.

Whoever writes the run directory writes the recording (the recorder for distributed runs, the
in-process runner for ``--inprocess``), from the same telemetry rows as the tables, with the run
clock as ``log_time`` (integer ns, run-clock t = 0 at 0; rows before t = 0 are not recorded).
One ``foxglove.Context`` per recording, so several runs in one process (a sweep, a notebook)
never mix. Channels (topics short, lower case, leading slash):

    /cars/<id>/pose            foxglove.PoseInFrame   true pose (x, y, heading), frame "world"
    /cars/<id>/pose_measured   foxglove.PoseInFrame   measured position (heading: the true one)
    /cars/<id>/errors          JSON schema formation.TrackingError: ex_m, ey_m, e_m = the true
                               position minus the reference the car used (leader: p*; follower:
                               its reconstruction of p_{k-1}(t - T)), mode, stale
    /cars/<id>/inputs          JSON schema formation.Inputs: a_mps2, w_radps, v_mps, clutch
    /scene                     foxglove.SceneUpdate   one entity per car (box, heading arrow,
                               label), at SCENE_RATE_HZ
    /reference                 foxglove.SceneUpdate   the leader's reference path p*(t) over the
                               run (a line strip), known in advance: written once, at log time
                               0, as an entity that persists (lifetime 0); a live client gets it
                               when it subscribes (a copy in the file per subscription)
    /links/<src>__<dst>/events foxglove.Log           every dropped sample (impairment or
                               transport), at its source time
    /cars/<id>/events          foxglove.Log           mode changes: track, stale, rest

Poses, errors and inputs are written at RECORD_RATE_HZ (the first row of each 1/RECORD_RATE_HZ
interval); the Parquet tables keep every tick. The scenario (resolved) is MCAP metadata. Every
message but the reference has a size independent of the run's length, so the file grows
linearly with it (its size per hour: docs/run-directory.md).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
from foxglove import channels as fc
from foxglove import messages as fm
from foxglove.mcap import MCAPWriteOptions
from foxglove.websocket import ChannelView, Client, ServerListener

from agents.control_output import MODE_NAMES
from agents.references import make_reference
from bus.closing import Closing

RECORD_RATE_HZ = 50.0
SCENE_RATE_HZ = 10.0
REFERENCE_STEP_S = 0.05  # sampling of the drawn reference path, s (coarser for long runs)
REFERENCE_MAX_POINTS = 100_000  # the path's points at most (83 min at REFERENCE_STEP_S)
FRAME = "world"
MCAP_ZSTD_LEVEL = 9  # chunks of 1 MiB: measured 12 % smaller than the default level, +0.3 s / 7 MB

ERROR_SCHEMA = {
    "title": "formation.TrackingError", "type": "object",
    "properties": {"ex_m": {"type": "number"}, "ey_m": {"type": "number"},
                   "e_m": {"type": "number"}, "mode": {"type": "integer"},
                   "stale": {"type": "integer"}},
}  # fmt: skip
INPUT_SCHEMA = {
    "title": "formation.Inputs", "type": "object",
    "properties": {"a_mps2": {"type": "number"}, "w_radps": {"type": "number"},
                   "v_mps": {"type": "number"}, "clutch": {"type": "number"}},
}  # fmt: skip
_PALETTE = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
            (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5))


def _ns(t_s: float) -> int:
    return int(round(t_s * 1e9))


def _stamp(t_s: float) -> fm.Timestamp:
    ns = _ns(t_s)
    return fm.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _pose(x: float, y: float, theta: float) -> fm.Pose:
    return fm.Pose(position=fm.Vector3(x=x, y=y, z=0.0),
                   orientation=fm.Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2),
                                             w=math.cos(theta / 2)))


class _CarChannels:
    def __init__(self, ctx: foxglove.Context, car: str) -> None:
        self.pose = fc.PoseInFrameChannel(f"/cars/{car}/pose", context=ctx)
        self.measured = fc.PoseInFrameChannel(f"/cars/{car}/pose_measured", context=ctx)
        self.errors = foxglove.Channel(f"/cars/{car}/errors", schema=ERROR_SCHEMA, context=ctx)
        self.inputs = foxglove.Channel(f"/cars/{car}/inputs", schema=INPUT_SCHEMA, context=ctx)
        self.events = fc.LogChannel(f"/cars/{car}/events", context=ctx)
        self.last_record_k: int = -1  # index of the last 1/RECORD_RATE_HZ interval written
        self.last_scene_k: int = -1
        self.mode: int | None = None


class Recording(Closing):
    """An MCAP file and/or a live server fed with a run's telemetry rows as they arrive.

    Parameters
    ----------
    cars : the car ids, in scenario order; links : (src, dst) pairs
    path : the ``recording.mcap`` to write (replaced if it exists), or None
    live_port : port of a Foxglove WebSocket server on 127.0.0.1 (0: any free one), or None
    reference : the leader's reference (``agents.references.Reference``) and the run's duration
        (s), to draw the reference path; None: no ``/reference``
    metadata : the resolved scenario (written as MCAP metadata "scenario")

    Use as a context manager or call :meth:`close`; every add is a no-op after close.
    """

    def __init__(
        self,
        cars: Sequence[str],
        links: Sequence[tuple[str, str]],
        path: str | Path | None = None,
        live_port: int | None = None,
        reference: tuple[Any, float] | None = None,
        metadata: Mapping[str, Any] | None = None,
    ) -> None:
        self.ctx = foxglove.Context()
        self.writer = (foxglove.open_mcap(
            Path(path), allow_overwrite=True, context=self.ctx,
            writer_options=MCAPWriteOptions(compression_level=MCAP_ZSTD_LEVEL))
            if path is not None else None)
        self.server = (foxglove.start_server(name="formation", host="127.0.0.1",
                                             port=int(live_port), context=self.ctx,
                                             server_listener=_Resend(self))
                       if live_port is not None else None)
        if self.writer is not None and metadata:
            self.writer.write_metadata("scenario", {"resolved_json": json.dumps(metadata)})
        self.cars = {c: _CarChannels(self.ctx, c) for c in cars}
        self.colors = {c: _PALETTE[i % len(_PALETTE)] for i, c in enumerate(cars)}
        self.scene = fc.SceneUpdateChannel("/scene", context=self.ctx)
        self.links = {(s, d): fc.LogChannel(f"/links/{s}__{d}/events", context=self.ctx)
                      for s, d in links}
        self._ref_update: fm.SceneUpdate | None = None
        self._ref_chan: fc.SceneUpdateChannel | None = None
        self._last_ns = 0  # the latest log time written, ns
        if reference is not None:
            self._ref_update = reference_update(*reference)
            self._ref_chan = fc.SceneUpdateChannel("/reference", context=self.ctx)
            self._ref_chan.log(self._ref_update, log_time=0)
        self.closed = False

    @property
    def port(self) -> int | None:
        """The live server's port (None without one)."""
        return None if self.server is None else int(self.server.port)

    # -- feeding ---------------------------------------------------------------------------
    def add_car_rows(self, car: str, cols: Sequence[str], rows: np.ndarray) -> None:
        """Telemetry rows (``agents.car.TELEMETRY_COLUMNS`` in ``cols``) of one car, in time
        order (``rows``: shape (n, len(cols)))."""
        ch = self.cars.get(car)
        if self.closed or ch is None or len(rows) == 0:
            return
        i = {c: k for k, c in enumerate(cols)}
        arr = np.asarray(rows, dtype=np.float64)
        arr = arr[arr[:, i["t_s"]] >= 0.0]
        if arr.size == 0:
            return
        t = arr[:, i["t_s"]]
        modes = arr[:, i["mode"]].astype(np.int64)
        first = int(modes[0]) if ch.mode is None else ch.mode
        prev = np.concatenate([[first], modes[:-1]])
        for m in np.flatnonzero(modes != prev).tolist():
            self._log_mode(car, ch, int(prev[m]), int(modes[m]), float(t[m]))
        ch.mode = int(modes[-1])
        for j in _firsts(t, RECORD_RATE_HZ, ch, "last_record_k"):
            self._log_car(ch, arr[j], i, float(t[j]))
        for j in _firsts(t, SCENE_RATE_HZ, ch, "last_scene_k"):
            self._log_scene(car, arr[j], i, float(t[j]))

    def _log_mode(self, car: str, ch: _CarChannels, old: int, new: int, t: float) -> None:
        ch.events.log(fm.Log(timestamp=_stamp(t), level=fm.LogLevel.Warning, name=car,
                             message=f"{car}: mode {MODE_NAMES.get(old, old)} -> "
                                     f"{MODE_NAMES.get(new, new)}"), log_time=_ns(t))

    def _log_car(self, ch: _CarChannels, row: np.ndarray, i: Mapping[str, int], t: float) -> None:
        x, y, th = float(row[i["x_m"]]), float(row[i["y_m"]]), float(row[i["theta_rad"]])
        ns, stamp = _ns(t), _stamp(t)
        ch.pose.log(fm.PoseInFrame(timestamp=stamp, frame_id=FRAME, pose=_pose(x, y, th)),
                    log_time=ns)
        ch.measured.log(fm.PoseInFrame(timestamp=stamp, frame_id=FRAME, pose=_pose(
            float(row[i["x_meas_m"]]), float(row[i["y_meas_m"]]), th)), log_time=ns)
        ex, ey = x - float(row[i["ref_x_m"]]), y - float(row[i["ref_y_m"]])
        ch.errors.log({"ex_m": _j(ex), "ey_m": _j(ey), "e_m": _j(math.hypot(ex, ey)),
                       "mode": int(row[i["mode"]]), "stale": int(row[i["stale"]])}, log_time=ns)
        ch.inputs.log({k: _j(float(row[i[k]])) for k in ("a_mps2", "w_radps", "v_mps", "clutch")},
                      log_time=ns)
        self._last_ns = max(self._last_ns, ns)

    def resend_reference(self) -> None:
        """Log the reference path again (a live client subscribed to it), at the latest log
        time written; it replaces the entity of the same id."""
        if self._ref_chan is not None and self._ref_update is not None and not self.closed:
            self._ref_chan.log(self._ref_update, log_time=self._last_ns)

    def _log_scene(self, car: str, row: np.ndarray, i: Mapping[str, int], t: float) -> None:
        x, y, th = float(row[i["x_m"]]), float(row[i["y_m"]]), float(row[i["theta_rad"]])
        r, g, b = self.colors[car]
        color = fm.Color(r=r, g=g, b=b, a=1.0)
        entity = fm.SceneEntity(
            timestamp=_stamp(t), frame_id=FRAME, id=f"car/{car}",
            cubes=[fm.CubePrimitive(pose=_pose(x, y, th), size=fm.Vector3(x=0.3, y=0.18, z=0.1),
                                    color=color)],
            arrows=[fm.ArrowPrimitive(pose=_pose(x, y, th), shaft_length=0.3,
                                      shaft_diameter=0.03, head_length=0.1, head_diameter=0.08,
                                      color=color)],
            texts=[fm.TextPrimitive(pose=_pose(x, y + 0.25, 0.0), billboard=True, font_size=14,
                                    scale_invariant=True, color=color, text=car)],
        )
        self.scene.log(fm.SceneUpdate(entities=[entity]), log_time=_ns(t))

    def add_link_rows(self, src: str, dst: str, cols: Sequence[str], rows: np.ndarray) -> None:
        """Per-link sample rows (``agents.harness.LINK_COLUMNS``): one event per drop."""
        chan = self.links.get((src, dst))
        if self.closed or chan is None or len(rows) == 0:
            return
        i = {c: k for k, c in enumerate(cols)}
        arr = np.asarray(rows, dtype=np.float64)
        for row in arr[arr[:, i["dropped"]] > 0]:
            t = float(row[i["t_source_s"]])
            if t >= 0.0:
                chan.log(fm.Log(timestamp=_stamp(t), level=fm.LogLevel.Info, name=f"{src}->{dst}",
                                message=f"{src}->{dst}: sample {int(row[i['seq']])} dropped"),
                         log_time=_ns(t))

    def close(self) -> None:
        """Finish the MCAP file and stop the server (idempotent)."""
        if self.closed:
            return
        self.closed = True
        try:
            if self.writer is not None:
                self.writer.close()
        finally:
            if self.server is not None:
                self.server.stop()


class _Resend(ServerListener):
    """The live server's listener: a client that subscribes to ``/reference`` gets the path
    (it was logged once, at the start, before the client connected)."""

    def __init__(self, recording: Recording) -> None:
        self._recording = recording

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        if channel.topic == "/reference":
            self._recording.resend_reference()


def reference_update(ref: Any, duration_s: float) -> fm.SceneUpdate:
    """The reference path p*(t), t in [0, duration_s], as one persisting entity (lifetime 0):
    a line strip sampled every REFERENCE_STEP_S, or coarser so that it has at most
    REFERENCE_MAX_POINTS points."""
    step = max(REFERENCE_STEP_S, float(duration_s) / (REFERENCE_MAX_POINTS - 1))
    n = int(math.floor(float(duration_s) / step + 0.5)) + 1
    pts = [fm.Point3(x=float(p[0]), y=float(p[1]), z=0.0)
           for p in (ref.evaluate(k * step).p for k in range(n))]
    line = fm.LinePrimitive(
        type=fm.LinePrimitiveLineType.LineStrip, pose=_pose(0, 0, 0), thickness=0.02,
        scale_invariant=False, points=pts, color=fm.Color(r=0.3, g=0.3, b=0.3, a=0.8))
    return fm.SceneUpdate(entities=[fm.SceneEntity(
        timestamp=_stamp(0.0), frame_id=FRAME, id="reference",
        lifetime=fm.Duration(sec=0, nsec=0), lines=[line])])


def _firsts(t: np.ndarray, rate_hz: float, ch: _CarChannels, attr: str) -> list[int]:
    """Indices of the first row of every new 1/rate_hz interval of ``t`` (not yet written).

    The interval of a row is floor(t * rate + 1e-6): a tick stamped 0.0199999999 s belongs to
    the 0.02 s interval, so round-off in the stamps neither adds nor drops a record.
    """
    k = np.floor(t * rate_hz + 1e-6).astype(np.int64)
    new = np.flatnonzero(np.diff(np.concatenate([[getattr(ch, attr)], k])) > 0)
    if new.size:
        setattr(ch, attr, int(k[new[-1]]))
    return new.tolist()




def _j(v: float) -> float | None:
    """JSON has no NaN: null."""
    return v if math.isfinite(v) else None


def for_scenario(scenario: Any, path: str | Path | None, live_port: int | None = None,
                 duration_s: float | None = None) -> Recording:
    """A Recording of a ``formation.scenario.document.Scenario`` (its cars, links, reference)."""
    sim = scenario.to_sim_config()
    dur = sim.timing.duration_s if duration_s is None else float(duration_s)
    links = [(c.follows, c.id) for c in scenario.cars if c.follows is not None]
    return Recording(list(scenario.car_ids), links, path, live_port,
                     (make_reference(sim.reference), dur), scenario.resolved_dict())


def record_tables(scenario: Any, path: str | Path, telemetry: Mapping[str, Mapping],
                  links: Mapping[tuple[str, str], Mapping], duration_s: float | None = None
                  ) -> None:
    """Write ``recording.mcap`` from whole tables (the in-process run)."""
    with for_scenario(scenario, path, None, duration_s) as rec:
        for car, table in telemetry.items():
            cols = list(table)
            rec.add_car_rows(car, cols, np.column_stack([table[c] for c in cols]))
        for (src, dst), table in links.items():
            cols = list(table)
            rec.add_link_rows(src, dst, cols, np.column_stack([table[c] for c in cols]))
