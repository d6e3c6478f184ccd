"""The model of ``metrics.json``: every field, its unit and its meaning, in one place.

`Metrics` is the whole file (schema version `SCHEMA_VERSION`); `TableMetrics` is the part that
comes from the tables alone (`formation.analysis.metrics.compute_metrics`). The recorder of a
distributed run and the one-process run add the run's own account (`DistributedRun`,
`InprocessRun`), the recovery verdict and, on the real clock, the real-time verdict
(`Metrics.assemble`). Every reader parses the file into this model
(`formation.analysis.metrics_file.read_metrics`); ``docs/metrics.schema.json`` is its JSON
Schema (``formation metrics schema``).

Conventions: units are in the names (``_s`` seconds, ``_m`` metres, ``_mps`` m/s, ``_hz`` Hz);
times are run-clock seconds (t = 0 at the start); ``null`` means "not defined for this run"
(never NaN: a non-finite number is refused, an optional one becomes null).

Every numeric field carries information: it can differ between runs. The exceptions are
declared in the model, and ``tests/test_metrics_model.py`` checks the declarations against real
runs:

- ``x-echo``: a configuration echo (the scenario sets it, e.g. a car's delay), kept because
  readers need it next to the figures;
- ``x-event``: a count or time of an event that ordinary runs do not have (a decoder
  rejection, a frozen computer, a divergence), named in the declaration; zero or null without it;
- ``x-roles``: defined only for these car roles (null for the others);
- ``x-kinds``: defined only in these kinds of run (`RunKind`: ``real``, one process per car on
  the real clock, the bus between them; ``virtual``, the same processes on the virtual clock,
  whose links replay the harness's; ``inprocess``, the harness), null in the others.
"""

from __future__ import annotations

import json
import math
from typing import Annotated, Any, Final, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator

SCHEMA_VERSION: Final = 2
"""The version of ``metrics.json`` this model reads and writes."""

ECHO: Final = "x-echo"
EVENT: Final = "x-event"
ROLES: Final = "x-roles"
KINDS: Final = "x-kinds"

Role = Literal["leader", "follower"]
RunKind = Literal["real", "virtual", "inprocess"]
"""How a run ran: distributed on the real or the virtual clock, or in one process."""
FOLLOWER: Final = ("follower",)
REAL: Final = ("real",)
DISTRIBUTED: Final = ("real", "virtual")
SIMULATED: Final = ("virtual", "inprocess")
"""The kinds of run whose cars record their observer's truth (``agents/laws/gpi_truth.py``)."""

# The events that make an x-event field non-zero (or non-null).
_LOW_SPEED = "a speed below s_min_mps (a car braking to rest or starting again)"
_REVERSAL = "a commanded reversal (a catch-up from far behind)"
_SATURATION = "an input beyond the car's actuator limits"
_DIVERGED = "a car leaving its envelope (agents.config.DivergenceOptions)"
_DECODER = "a malformed or foreign sample on the pose key"
_LATE = "an overloaded or frozen car process"
_STEAL = "a hypervisor taking CPU time (0 on bare metal)"
_QUEUE = "a telemetry sender slower than the car"
_GIVEN_UP = "a telemetry put that failed for good"
_BODY = "a car whose body is a ROS 2 robot ([cars.body] kind = \"ros2\")"
_VIEW = "a run with the ROS 2 view (--ros2)"
_SLOW_BUS = "a clock offset between the cars' hosts or a bus slower than a control period"


def _finite_or_none(v: Any) -> Any:
    """NaN and inf mean "undefined" in the computations: null in the file."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


#: A number that may be undefined for a run (null in the file, never NaN).
Opt = Annotated[float | None, BeforeValidator(_finite_or_none)]


def field(
    description: str,
    *,
    default: Any = ...,
    echo: bool = False,
    event: str | None = None,
    roles: tuple[str, ...] | None = None,
    kinds: tuple[str, ...] | None = None,
) -> Any:
    """A model field with its description and declarations (module docstring)."""
    extra: dict[str, Any] = {}
    if echo:
        extra[ECHO] = True
    if event is not None:
        extra[EVENT] = event
    if roles is not None:
        extra[ROLES] = list(roles)
    if kinds is not None:
        extra[KINDS] = list(kinds)
    return Field(default, description=description, json_schema_extra=extra or None)


class _Model(BaseModel):
    # the schema describes the file as written: every field present (defaults included)
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False,
                              json_schema_serialization_defaults_required=True)


def declared(model: type[BaseModel], name: str, key: str) -> Any:
    """The declaration ``key`` (`ECHO`, `EVENT`, `ROLES`, `KINDS`) of a field, or None."""
    extra = model.model_fields[name].json_schema_extra
    return extra.get(key) if isinstance(extra, dict) else None


# ------------------------------------------------------------------------------ per car
class GuardCounts(_Model):
    """The car's own guard counters (``agents.control_output.GuardCounters``), as its
    controller reported them at the end (after a restart: the last process's)."""

    s_min: int = field("ticks where the speed used to build M was raised to s_min_mps",
                       event=_LOW_SPEED)
    reversal: int = field("ticks where the commanded motion would have reversed the car",
                          event=_REVERSAL)
    saturation: int = field("ticks where an actuator or speed limit acted", event=_SATURATION)
    stale_ticks: int | None = field("ticks in the stale mode (coasting on an old reference)",
                                    roles=FOLLOWER)
    rest_entries: int | None = field("entries into the rest mode", roles=FOLLOWER)
    resumes: int | None = field("returns from stale or rest to tracking", roles=FOLLOWER)


class GuardTicks(_Model):
    """Telemetry rows with each guard flag set (``guard_s_min``, ``guard_reversal``,
    ``guard_saturation``)."""

    s_min: int = field("rows with guard_s_min set", event=_LOW_SPEED)
    reversal: int = field("rows with guard_reversal set", event=_REVERSAL)
    saturation: int = field("rows with guard_saturation set", event=_SATURATION)


class ModeTicks(_Model):
    """Telemetry rows in each mode (``agents.control_output.MODE_NAMES``)."""

    track: int = field("rows tracking the reference")
    stale: int | None = field("rows coasting on a stale reference", roles=FOLLOWER)
    rest: int | None = field("rows braking to or standing at rest", roles=FOLLOWER)
    diverged: int = field("rows after the car left its envelope (braked to rest)",
                          event=_DIVERGED)


class HistoryOutcomes(_Model):
    """What became of each sample of the predecessor given to the follower's reference history
    (``agents.delayed_reference.InsertOutcome``)."""

    accepted: int = field("newest so far: appended")
    reordered: int = field("older than the newest: inserted in place")
    duplicate: int = field("a sequence number already kept")
    too_old: int = field("older than everything kept in a full history",
                         event="a sample later than the history's span")
    invalid: int = field("a non-finite field or a non-integer sequence number",
                         event="a predecessor publishing a non-finite position (diverged)")
    old_incarnation: int = field("from an older incarnation of a restarted predecessor",
                                 event="a sample of a predecessor's process that was replaced")
    full_evicted: int = field("kept samples dropped, oldest first, to make room")
    superseded: int = field("kept samples of an older incarnation dropped at a switch",
                            event="a predecessor restarted ([[faults]] kind = 'restart')")


class LoopCosts(_Model):
    """The real-time loop's own costs, from the car's timing table (``compute_s``,
    ``sample_to_actuation_s``). Its lateness and late ticks are in `CarRealtime`."""

    tick_compute_p50_s: Opt = field("median time a tick computed, s")
    tick_compute_p99_s: Opt = field("99th percentile of the same, s")
    sample_to_actuation_p50_s: Opt = field(
        "median time from the tick's measurement to its input reaching the plant, s")
    sample_to_actuation_p99_s: Opt = field("99th percentile of the same, s")


class Recovery(_Model):
    """One loss of a car's reference (follower) or outage of its own computer (both roles);
    ``formation/analysis/recoveries.py`` defines each time."""

    lost_s: float = field("source time of the last sample (the last tick) before the gap, s")
    returned_s: Opt = field("source time of the first sample (tick) after it; null: never, s")
    detected_s: Opt = field("first tick not tracking at or after lost_s; null: not noticed, s")
    resumed_s: Opt = field("first tick tracking again after detected_s; null: never, s")
    time_to_1mm_s: Opt = field(
        "from returned_s until the error stays below 1 mm (recoveries.ERROR_BOUND_M); 0 if it "
        "never exceeded it, null if it never got back, s",
        event="a car back within 1 mm before its next loss or the end of the run (the paper's "
              "gains take seconds to tens of seconds)")
    max_error_m: Opt = field("largest error from lost_s to the end of the event's window, m")


class ObserverErrors(_Model):
    """Time-weighted RMS over [eps, end] of the 2-norm of estimate minus truth, per observer row
    (the telemetry's ``e1x_hat .. z1y`` against ``e1x_true .. z1y_true``,
    ``agents/laws/gpi_truth.py``)."""

    e1_m: Opt = field("of e1, the estimated tracking error (the position, for a leader's "
                      "observer on the position), m")
    e2_mps: Opt = field("of e2, its rate, m/s")
    z1_mps2: Opt = field("of z1, the lumped disturbance of docs/equations.md (the mean over the "
                         "hold), m/s^2")


class ObserverMetrics(_Model):
    """The car's GPI observer against the truth its simulated plant gives."""

    rms_error: ObserverErrors = field("the estimation errors after the clutch")


class CarMetrics(_Model):
    """One car's figures (a car without telemetry rows: rows = 0, null where undefined).

    Errors (``formation/analysis/error_series.py``) are from the true positions: the leader's
    e_L = |p_L - p*|, a follower's local e_k = |p_k(t) - p_{k-1}(t - T_k)| and global
    g_k = |p_k(t) - p_L(t - D_k)|; a diverged car's errors stop at its detection time.
    """

    role: Role = field("'leader' or 'follower'")
    follows: str | None = field("the predecessor's car id", roles=FOLLOWER)
    delay_s: float = field("T_k, the delay the car follows its predecessor at (0 for the "
                           "leader), s", echo=True)
    cumulative_delay_s: float = field("D_k, the sum of the delays along the chain to the "
                                      "leader (0 for the leader), s", echo=True)
    eps_s: float = field("the car's clutch epsilon: its [eps, end] window starts here, s",
                         echo=True)
    chain_position: int = field("k, the car's depth in the chain (leader 0)", echo=True)
    rows: int = field("telemetry rows (one per control tick)")
    t_end_s: Opt = field("last telemetry time, s")
    rms_error_m: Opt = field("time-weighted RMS over [eps, end] of e_L (leader) or e_k, m")
    max_error_m: Opt = field("max over [eps, end] of the same, m")
    rms_error_last10s_m: Opt = field(
        "RMS over the last 10 s (error_series.LAST_WINDOW_S); null for a shorter run, m")
    max_error_last10s_m: Opt = field("max over the same window, m")
    blend_window_s: tuple[float, float] | None = field(
        "the reference's blend [blend_start_s, blend_end_s] shifted by D_k (the blend as seen "
        "by this car); null for a reference without a blend, s", echo=True)
    max_error_blend_m: Opt = field("max over blend_window_s; null unless the run covers it, m")
    global_rms_error_m: Opt = field("RMS over [eps, end] of g_k, m", roles=FOLLOWER)
    global_max_error_m: Opt = field("max over [eps, end] of g_k, m", roles=FOLLOWER)
    global_rms_error_last10s_m: Opt = field("RMS of g_k over the last 10 s, m", roles=FOLLOWER)
    peak_error_ratio: Opt = field(
        "max_error_m / the predecessor's max_error_m when the predecessor is a follower (string "
        "stability along the chain); null for the first follower", roles=FOLLOWER)
    interp_error_bound_m: Opt = field(
        "bound on the interpolation error of the predecessor's and the leader's paths in e_k "
        "and g_k (h^2 / 8 max |p''|), m", roles=FOLLOWER)
    guards: GuardCounts | None = field("the car's guard counters; null if not reported")
    guard_ticks: GuardTicks | None = field("rows with each guard flag; null without rows")
    mode_ticks: ModeTicks | None = field("rows in each mode; null without rows")
    history_outcomes: HistoryOutcomes | None = field(
        "the reference history's insert outcomes; null if not reported", roles=FOLLOWER)
    loop: LoopCosts | None = field("the real-time loop's costs; null without a timing table "
                                   "(one process, the virtual clock)", kinds=REAL)
    diverged: bool = field("the car left its envelope (telemetry mode 3)")
    diverged_at_s: Opt = field("the detection time (first row in mode 3); null if not diverged, "
                               "s", event=_DIVERGED)
    recoveries: list[Recovery] | None = field(
        "a follower's losses of its predecessor and either role's outages of its own computer "
        "(kill and restart, pause), in time order; null without an error series")
    final_speed_mps: Opt = field("speed in the last telemetry row, m/s")
    observer: ObserverMetrics | None = field(
        "the observer's estimates against their truth; null for a law without a GPI observer "
        "and on the real clock (no truth columns)", default=None, kinds=SIMULATED)


# ------------------------------------------------------------------------------ per link
class LinkMetrics(_Model):
    """One link "<src>-><dst>", from its sample log (``links/<src>__<dst>.parquet``)."""

    samples: int = field("samples the source published between the first and the last one the "
                         "receiver saw (sequence-number span)")
    delivered: int = field("of those, delivered (dropped = 0)")
    lost: int = field("of those, dropped by the injected impairment or lost in transport")
    lost_in_transport: int | None = field(
        "sequence numbers that never reached the receiver (no row in the log)",
        kinds=REAL, event="samples the bus dropped (DROP congestion control, a restart)")
    loss_ratio: Opt = field("lost / samples")
    duplicates: int = field("extra copies delivered (rows with duplicate = 1)")
    rejected: dict[str, int] | None = field(
        "samples the receiver's decoder rejected, by reason (bus.messages.RejectReason)",
        kinds=DISTRIBUTED, event=_DECODER)
    rejected_total: int | None = field("sum of rejected", kinds=DISTRIBUTED,
                                       event=_DECODER)
    latency_p50_s: Opt = field("median of t_receive_s - t_source_s over delivered copies, s")
    latency_p99_s: Opt = field("99th percentile of the same, s")
    latency_max_s: Opt = field("max of the same, s")
    bus_latency_p50_s: Opt = field(
        "median of t_arrival_s - t_source_s (the bus alone, before the injected impairment; "
        "stamped at the tick that takes the sample, so one control period on a healthy bus "
        "between cars on one clock), s", kinds=REAL,
        event=_SLOW_BUS)
    bus_latency_p99_s: Opt = field(
        "99th percentile of the same (the same one-period resolution), s", kinds=REAL,
        event=_SLOW_BUS)
    injected_delay_p50_s: Opt = field("median injected delay over delivered copies, s")
    stale_s: Opt = field(
        "time dst's reference was stale (telemetry stale flag integrated over the tick gaps); "
        "null if dst does not follow src or has no telemetry, s")


# ------------------------------------------------------------------------------ verdicts
class CarRealtime(_Model):
    """Did one car hold real time (``formation/analysis/realtime.py``)?"""

    ok: bool = field("at most LATE_FRACTION_MAX of its ticks late and no lag beyond LAG_BOUND_S "
                     "(formation/analysis/realtime.py)")
    ticks: int = field("ticks of the nominal grid: timing rows plus skipped ticks")
    late_ticks: int = field("ticks that ran a period or more after their deadline, plus the "
                            "skipped ones", event=_LATE)
    late_fraction: Opt = field("late_ticks / ticks; null without ticks",
                               event=_LATE)
    skipped_ticks: int = field("ticks a frozen loop jumped over",
                               event="a frozen computer (a [[faults]] pause)")
    lag_max_s: Opt = field("largest lateness (actual minus nominal tick time), s")
    lag_p99_s: Opt = field("99th percentile of the lateness, s")
    tick_period_max_s: Opt = field("longest interval between two ticks as they ran, s")


class RealtimeVerdict(_Model):
    """The real-time verdict of a run on the real clock (``formation/analysis/realtime.py``;
    its bounds are that module's constants, the same for every run)."""

    ok: bool = field("every car held real time")
    host_steal_fraction_max: Opt = field(
        "the largest share of the machine the hypervisor took during a car's loop; null where "
        "no car could measure it", event=_STEAL)
    cars: dict[str, CarRealtime] = field("per car id")


class RecoveryVerdict(_Model):
    """Did every car recover from the run's faults (``formation/analysis/recoveries.py``)?"""

    ok: bool = field("no car failed to recover")
    not_recovered: dict[str, str] = field("car id -> why it did not recover")


# ------------------------------------------------------------------------------ the run
class CarRuntime(_Model):
    """What a car process applied and did (its final report's ``runtime``); a count is null
    when the process never got to report it."""

    scheduling: str = field("the scheduling applied to the control loop (policy, priority)")
    host_steal_s: Opt = field("CPU time the hypervisor took during the car's loop, s",
                              default=None, event=_STEAL)
    host_steal_fraction: Opt = field("the same over the loop's wall time and the CPUs",
                                     default=None, event=_STEAL)
    telemetry_sent: int | None = field("telemetry chunks put on the bus", default=None)
    telemetry_queue_waits: int | None = field(
        "chunks that found the sender's queue full and waited", default=None,
        event=_QUEUE)
    telemetry_queue_wait_max_s: Opt = field("longest such wait, s", default=None,
                                            event=_QUEUE)
    telemetry_retries: int | None = field("puts retried after a failure", default=None,
                                          event="a failed put (a lost router)")
    telemetry_lost_cars: int | None = field("cars chunks given up", default=None,
                                            event=_GIVEN_UP)
    telemetry_lost_links: int | None = field("links chunks given up", default=None,
                                             event=_GIVEN_UP)
    telemetry_lost_timing: int | None = field("timing chunks given up", default=None,
                                              event=_GIVEN_UP)
    delivery_resent: int | None = field("chunks put again after a receipt lacked them",
                                        default=None, event="a chunk lost on the way")
    delivery_unconfirmed_dropped: int | None = field(
        "chunks dropped unconfirmed (the hold-back buffer full)", default=None,
        event="a recorder out of reach for long")
    halted: str | None = field("why the car was brought to rest from outside its law (a ROS 2 "
                               "body without fresh odometry); null otherwise", default=None,
                               event=_BODY)
    ros2_view_published: int | None = field("states published on the ROS 2 view (--ros2)",
                                            default=None, event=_VIEW)
    ros2_view_put_failed: int | None = field("ROS 2 view puts that failed", default=None,
                                             event=_VIEW)
    body_cmd_sent: int | None = field("Twists sent to the car's ROS 2 robot", default=None,
                                      event=_BODY)
    body_cmd_put_failed: int | None = field("Twist puts that failed", default=None,
                                            event=_BODY)
    body_odom_accepted: int | None = field("robot odometry messages taken", default=None,
                                           event=_BODY)
    body_odom_reordered: int | None = field("robot odometry older than one already taken "
                                            "(not used)", default=None, event=_BODY)
    body_odom_rejected_malformed_cdr: int | None = field(
        "robot odometry refused: not one CDR Odometry", default=None, event=_BODY)
    body_odom_rejected_non_finite: int | None = field(
        "robot odometry refused: NaN or infinite pose or twist", default=None, event=_BODY)
    body_odom_rejected_type_hash: int | None = field(
        "robot odometry refused: another type hash (another definition)", default=None,
        event=_BODY)
    body_odom_rejected_attachment: int | None = field(
        "robot odometry refused: no or a malformed rmw_zenoh attachment", default=None,
        event=_BODY)


class FinalReport(_Model):
    """A car process's final report, as the recorder received it (what the tables cannot
    say); its guards, history outcomes and rejections are in `CarMetrics` and `LinkMetrics`."""

    state: Literal["stopped", "failed"] = field("how the process ended")
    t_s: Opt = field("its last tick, s")
    message: str = field("why it failed or stopped early ('' for a normal end)")
    chunks: dict[str, int] = field("telemetry chunks it sent, per table it writes")
    runtime: CarRuntime | None = field("what it applied and did; null if not reported")


class DistributedRun(_Model):
    """A run of one process per car (``formation run``), as its recorder saw it."""

    mode: Literal["distributed"] = field("one process per car on the bus",
                                         default="distributed")
    run_id: str = field("the run id (the bus key prefix formation/<run_id>/)")
    clock: Literal["real", "virtual"] = field("the cars' run clock")
    epoch_unix_s: float = field("UNIX time of run-clock t = 0, s")
    rejected_telemetry_chunks: int = field(
        "telemetry chunks the recorder rejected (malformed, for an unknown car)",
        event="a malformed or foreign telemetry chunk")
    missing_chunks: dict[str, dict[str, int]] = field(
        "car id -> table -> chunks announced but never received (empty: tables complete)",
        event="telemetry that never reached the recorder")
    final_reports: dict[str, FinalReport] = field(
        "per car id that sent one (a killed car does not)")


class InprocessRun(_Model):
    """A run of every car in one process (``formation run --inprocess``), wall-clock costs."""

    mode: Literal["inprocess"] = field("every car in one process (the harness)",
                                       default="inprocess")
    simulate_wall_s: Opt = field("wall time of the simulation (null: not measured), s",
                                 default=None)
    write_wall_s: Opt = field("wall time of writing the tables, metrics and recording (null: "
                              "not measured), s", default=None)
    plots_wall_s: Opt = field("wall time of the figures (null: none drawn), s", default=None)


RunInfo = Annotated[DistributedRun | InprocessRun, Field(discriminator="mode")]


# ------------------------------------------------------------------------------ the file
class TableMetrics(_Model):
    """What the tables of a run say (`formation.analysis.metrics.compute_metrics`)."""

    end_s: float = field("last telemetry time over all cars, s")
    chain: list[str] = field("car ids from the leader down, by (depth, file order)")
    cars: dict[str, CarMetrics] = field("per car id")
    links: dict[str, LinkMetrics] = field('per link "<src>-><dst>"')


class _Versioned(_Model):
    schema_version: int = Field(SCHEMA_VERSION, description="the version of this file's layout",
                                json_schema_extra={"const": SCHEMA_VERSION})

    @field_validator("schema_version")
    @classmethod
    def _this_version(cls, v: int) -> int:
        if v != SCHEMA_VERSION:
            raise ValueError(f"this version of formation reads schema_version {SCHEMA_VERSION}")
        return v


class Metrics(TableMetrics, _Versioned):  # bases in this order: schema_version comes first
    """``metrics.json``: the tables' figures, the verdicts and the run's own account."""

    model_config = ConfigDict(title="metrics.json")

    recovery: RecoveryVerdict = field("did every car recover from the run's faults")
    realtime: RealtimeVerdict | None = field(
        "did every car hold real time; null unless distributed on the real clock", kinds=REAL)
    run: RunInfo = field("how the run ran")

    @classmethod
    def assemble(cls, tables: TableMetrics, *, run: DistributedRun | InprocessRun,
                 recovery: RecoveryVerdict, realtime: RealtimeVerdict | None = None
                 ) -> Metrics:
        """The whole file from the tables' figures and what only the run knows."""
        return cls(**dict(tables), run=run, recovery=recovery, realtime=realtime)


def metrics_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of ``metrics.json``."""
    schema = Metrics.model_json_schema(mode="serialization")
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", **schema}


def metrics_schema_text() -> str:
    """:func:`metrics_schema` as the text of ``docs/metrics.schema.json``
    (``formation metrics schema -o docs/metrics.schema.json`` writes it)."""
    return json.dumps(metrics_schema(), indent=2) + "\n"


__all__ = [
    "DISTRIBUTED", "ECHO", "EVENT", "FOLLOWER", "KINDS", "REAL", "ROLES", "SCHEMA_VERSION",
    "SIMULATED", "CarMetrics", "ObserverErrors", "ObserverMetrics", "RunKind",
    "CarRealtime", "CarRuntime", "DistributedRun", "FinalReport", "GuardCounts", "GuardTicks",
    "HistoryOutcomes", "InprocessRun", "LinkMetrics", "LoopCosts", "Metrics", "ModeTicks",
    "Opt", "RealtimeVerdict", "Recovery", "RecoveryVerdict", "RunInfo", "TableMetrics",
    "declared", "field", "metrics_schema", "metrics_schema_text",
]
