"""Plain, frozen configuration of one car and of a one-process simulation.

This module is the contract between the scenario files (validated by pydantic in
``formation.scenario.document``) and the pure control core: the scenario layer converts a validated
file into these dataclasses, and everything in ``agents/`` reads only these. Units are SI
and are carried in the field names (``_s``, ``_m``, ``_rad``, ``_mps``, ``_radps``, ``_hz``).

Only this module owns a car option: every option is declared once, with :func:`option`, giving
its default, its range, its unit and its documentation. The dataclasses check their values
against that declaration when they are built (so a car rejects an out-of-range value with a
message naming the field), and the scenario models of ``formation.scenario.models`` are derived
from the same declaration (see :func:`options_of`), so ``formation scenario check`` accepts
exactly what a car accepts.

The first value of every ``Literal`` option is the default documented in
``docs/equations.md`` ("Interpretation choices").
"""

from __future__ import annotations

import math
import typing
from dataclasses import MISSING, dataclass, field, fields, replace
from functools import cache
from typing import Any, Literal, cast

Role = Literal["leader", "follower"]

#: Highest degree of the delayed-reference fit: the normal equations on tau in [-1, 1] stay
#: well conditioned up to here (``agents.delayed_reference``).
MAX_FIT_DEGREE = 5


@dataclass(frozen=True, slots=True)
class OptionSpec:
    """The declaration of one option: type, default, closed/open bounds, unit and doc.

    ``annotation`` is the resolved type (``float``, ``int``, ``bool``, a ``Literal``, or one of
    these ``| None``); ``default`` is ``dataclasses.MISSING`` for a required option. Floats are
    always finite.
    """

    name: str
    annotation: Any
    default: Any
    doc: str
    unit: str = ""
    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None

    @property
    def optional(self) -> bool:
        """True when None is a valid value (``X | None``)."""
        return type(None) in typing.get_args(self.annotation)

    @property
    def base(self) -> Any:
        """The annotation without ``| None``."""
        if not self.optional:
            return self.annotation
        args = [a for a in typing.get_args(self.annotation) if a is not type(None)]
        return args[0] if len(args) == 1 else typing.Union[tuple(args)]  # noqa: UP007

    @property
    def bounds(self) -> dict[str, float]:
        """The bounds that are set, as keyword arguments (``ge``, ``gt``, ``le``, ``lt``)."""
        out = {"ge": self.ge, "gt": self.gt, "le": self.le, "lt": self.lt}
        return {k: v for k, v in out.items() if v is not None}

    @property
    def description(self) -> str:
        """The doc with the unit, as the scenario schema shows it."""
        return f"{self.doc} ({self.unit})" if self.unit else self.doc

    def problem(self, value: Any) -> str | None:
        """Why ``value`` is not a valid value of this option (None when it is)."""
        if value is None:
            return None if self.optional else "must not be None"
        base = self.base
        if typing.get_origin(base) is Literal:
            choices = typing.get_args(base)
            return None if value in choices else f"must be one of {list(choices)}, got {value!r}"
        if base is bool:
            return None if isinstance(value, bool) else f"must be a bool, got {value!r}"
        if base is int and (isinstance(value, bool) or not isinstance(value, int)):
            return f"must be an int, got {value!r}"
        if base is float:
            if isinstance(value, bool) or not isinstance(value, int | float):
                return f"must be a number, got {value!r}"
            if not math.isfinite(value):
                return f"must be finite, got {value!r}"
        for op, bound in self.bounds.items():
            ok = {"ge": value >= bound, "gt": value > bound, "le": value <= bound,
                  "lt": value < bound}[op]
            if not ok:
                sym = {"ge": ">=", "gt": ">", "le": "<=", "lt": "<"}[op]
                return f"must be {sym} {bound:g}, got {value!r}"
        return None


def option(
    default: Any = MISSING,
    doc: str = "",
    *,
    unit: str = "",
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
) -> Any:
    """Declare a dataclass field as an option (its one declaration; see :class:`OptionSpec`)."""
    meta = {"option": {"doc": doc, "unit": unit, "ge": ge, "gt": gt, "le": le, "lt": lt}}
    return field(default=default, metadata=meta)


@cache
def options_of(cls: type) -> dict[str, OptionSpec]:
    """The declared options of a dataclass, by field name, in declared order."""
    hints = typing.get_type_hints(cls)
    out: dict[str, OptionSpec] = {}
    for f in fields(cls):
        meta = f.metadata.get("option")
        if meta is not None:
            out[f.name] = OptionSpec(f.name, hints[f.name], f.default, **meta)
    return out


def check_options(obj: Any) -> None:
    """Raise ValueError naming the field when an option of ``obj`` is out of its declared range."""
    name = type(obj).__name__
    for spec in options_of(cast(type, type(obj))).values():
        why = spec.problem(getattr(obj, spec.name))
        if why is not None:
            raise ValueError(f"{name}.{spec.name} {why}")


def _checked(cls: type) -> type:
    """Class decorator: check the declared options after ``__init__`` (frozen dataclasses)."""
    if "__post_init__" not in cls.__dict__:
        cls.__post_init__ = check_options  # type: ignore[attr-defined]  # added to the class
    return cls


@dataclass(frozen=True, slots=True)
@_checked
class ObserverDesign:
    """GPI observer gains, eq. (7), (27).

    Either explicit ``poles`` (rad/s, n + p of them, conjugate pairs as complex numbers) or the
    paper's factors, read for the fifth-order observer as
    (s^2 + 2 zeta wn s + wn^2)^2 (s + p). Defaults give (s + 20)^5.
    """

    zeta: float = option(1.0, "damping of the observer's quadratic factors", gt=0.0)
    wn_radps: float = option(20.0, "natural frequency of the quadratic factors", unit="rad/s",
                             gt=0.0)
    p_radps: float = option(20.0, "real pole of the observer", unit="rad/s", gt=0.0)
    poles: tuple[complex, ...] | None = None  # checked by agents.gains.observer_poles
    disturbance_order: int = option(3, "p in eq. (7): number of z states (>= 1 where z1 is used)",
                                    ge=0, le=10)


@dataclass(frozen=True, slots=True)
@_checked
class KanayamaOptions:
    """Kanayama et al. (1990), "A stable tracking control method for an autonomous mobile
    robot": the gains of its law on the error posture (``agents/laws/kanayama.py``)."""

    k_x_per_s: float = option(2.0, "K_x: v = v_r cos(theta_e) + K_x x_e", unit="1/s", gt=0.0)
    k_y_per_m2: float = option(
        4.0, "K_y: w = w_r + v_r (K_y y_e + K_theta sin(theta_e))", unit="1/m^2", gt=0.0)
    k_theta_per_m: float = option(4.0, "K_theta (K_theta^2 = 4 K_y: critically damped at every "
                                  "speed)", unit="1/m", gt=0.0)
    speed_gain_per_s: float = option(
        10.0, "k_v of the dynamic extension: a = v_r' + k_v (v - v_hat)", unit="1/s", gt=0.0)
    observer_wn_radps: float = option(
        20.0, "the position observer that estimates the car's velocity and heading, poles "
        "(s + wn)^2 (agents/laws/base.py)", unit="rad/s", gt=0.0)


@dataclass(frozen=True, slots=True)
@_checked
class DflPdOptions:
    """Dynamic feedback linearisation with a PD law on the flat output and no disturbance
    observer (De Luca, Oriolo, Vendittelli, "Control of wheeled mobile robots: an experimental
    overview"; ``agents/laws/dfl_pd.py``): e'' + 2 zeta wn e' + wn^2 e = 0."""

    zeta: float = option(1.0, "damping of the error dynamics", gt=0.0)
    wn_radps: float = option(2.0, "natural frequency of the error dynamics", unit="rad/s",
                             gt=0.0)
    observer_wn_radps: float = option(
        20.0, "the position observer that estimates the car's velocity, poles (s + wn)^2 "
        "(agents/laws/base.py)", unit="rad/s", gt=0.0)


@dataclass(frozen=True, slots=True)
@_checked
class DesaiOptions:
    """Separation-bearing (l-psi) control of Desai, Ostrowski, Kumar (2001), "Modeling and
    control of formations of nonholonomic mobile robots" (``agents/laws/desai.py``): the point
    d ahead of the follower's axle is held at distance l_d and bearing psi_d from its leader,
    here the virtual leader at the delayed reference p_{k-1}(t - T)."""

    d_m: float = option(0.3, "d: distance of the controlled point ahead of the axle", unit="m",
                        gt=0.0)
    l_d_m: float | None = option(None, "l_d: the desired separation (default d_m: the axle on "
                                 "the delayed reference)", unit="m", gt=0.0)
    psi_d_rad: float = option(0.0, "psi_d: the desired bearing from the leader's heading",
                              unit="rad", ge=-math.pi, le=math.pi)
    alpha_l_per_s: float = option(2.0, "alpha_1: l' = alpha_1 (l_d - l)", unit="1/s", gt=0.0)
    alpha_psi_per_s: float = option(2.0, "alpha_2: psi' = alpha_2 (psi_d - psi)", unit="1/s",
                                    gt=0.0)
    speed_gain_per_s: float = option(
        10.0, "k_v of the dynamic extension: a = v_r' + k_v (v - v_hat)", unit="1/s", gt=0.0)
    observer_wn_radps: float = option(
        20.0, "the position observer that estimates the car's velocity and heading, poles "
        "(s + wn)^2 (agents/laws/base.py)", unit="rad/s", gt=0.0)


@dataclass(frozen=True)
class PluginLaw:
    """A law outside this package, resolved by the scenario layer
    (``formation/scenario/laws.py``): its class and its validated options.

    Attributes
    ----------
    name : str
        The ``law`` string it was found by (``package.module:Class`` or an entry point).
    cls : type
        Called as ``cls(cfg, options)``; returns an ``agents.controller.Controller``.
    options : Any
        The options as the law's own model validated them (None: the law takes none).
    """

    name: str
    cls: type
    options: Any = None


#: The built-in laws (``agents/laws/``), by the name ``[cars.controller] law`` takes.
BUILTIN_LAWS: tuple[str, ...] = ("gpi", "kanayama", "dfl_pd", "desai")


@dataclass(frozen=True, slots=True)
@_checked
class ControllerDesign:
    """The car's control law and its options.

    ``law`` picks the law; the top-level gains are the GPI law's (the paper's, the default):
    s^2 + 2 zeta_c wn_c s + wn_c^2, k1 = 2 zeta_c wn_c, k0 = wn_c^2. Each baseline has its own
    table, named after it; a user law's options are ``plugin.options``.
    """

    law: str = option("gpi", "the control law: a built-in name (gpi, kanayama, dfl_pd, desai), "
                      "\"package.module:Class\" or an entry point of group "
                      "formation.controllers (docs/controllers.md)")
    zeta_c: float = option(1.0, "damping of the tracking-error dynamics", gt=0.0)
    wn_c_radps: float = option(2.0, "natural frequency of the tracking-error dynamics",
                               unit="rad/s", gt=0.0)
    kanayama: KanayamaOptions = field(default_factory=KanayamaOptions)
    dfl_pd: DflPdOptions = field(default_factory=DflPdOptions)
    desai: DesaiOptions = field(default_factory=DesaiOptions)
    plugin: PluginLaw | None = None


@dataclass(frozen=True, slots=True)
@_checked
class ActuatorLimits:
    """Optional saturation of the car's inputs and speed (None = unlimited)."""

    v_min_mps: float | None = option(None, "speed floor (0.0 forbids reversing)", unit="m/s")
    v_max_mps: float | None = option(None, "speed ceiling", unit="m/s", gt=0.0)
    w_max_radps: float | None = option(None, "turn-rate limit |w|", unit="rad/s", gt=0.0)
    a_max_mps2: float | None = option(None, "acceleration limit |v'|", unit="m/s^2", gt=0.0)

    def __post_init__(self) -> None:
        check_options(self)
        lo, hi = self.v_min_mps, self.v_max_mps
        if lo is not None and hi is not None and lo >= hi:
            raise ValueError(f"ActuatorLimits.v_min_mps must be < v_max_mps ({hi:g}), got {lo!r}")


@dataclass(frozen=True, slots=True)
@_checked
class InitialState:
    """State (x, y, theta, v) of the car at t = 0, the end of its straight pre-roll."""

    x_m: float = option(doc="x at t = 0", unit="m")
    y_m: float = option(doc="y at t = 0", unit="m")
    theta_rad: float = option(doc="heading at t = 0", unit="rad")
    v_mps: float = option(doc="speed at t = 0", unit="m/s")


@dataclass(frozen=True, slots=True)
@_checked
class LeaderOptions:
    """Interpretation choices for the leader, eq. (13)-(15)."""

    clutch: Literal["velocity_error", "literal"] = option(
        "velocity_error", "interpretation choice 1: what the clutch multiplies")
    observer_on: Literal["tracking_error", "position"] = option(
        "tracking_error", "the observer's input (the paper's \"digital controller\")")
    cancel_disturbance: bool = option(False, "the \"+ z1\" variant of eq. (13)")
    m_from: Literal["v_sm", "e2_hat"] = option(
        "v_sm", "M built from v_sm, or from the unsmoothed e2_hat of eq. (13)/(14)")


@dataclass(frozen=True, slots=True)
@_checked
class FollowerOptions:
    """Interpretation choices for the follower, eq. (22)-(25), (28)-(29)."""

    m_from: Literal["v_hat", "unclutched"] = option(
        "v_hat", "interpretation choice 2: the velocity M is built from")
    use_disturbance: bool = option(True, "False: z = 0 (what the GPI observer buys)")
    rest_decel_mps2: float = option(0.5, "deceleration when the reference has timed out",
                                    unit="m/s^2", gt=0.0)
    rest_lat_accel_mps2: float = option(
        2.0, "lateral acceleration bound while stopping along the path (agents/outage.py)",
        unit="m/s^2", gt=0.0)
    catchup_accel_mps2: float = option(
        2.0, "bound on the catch-up offset's acceleration after a loss, and after a restart "
        "(the leader's too: its [cars.follower] table; agents/outage.py)",
        unit="m/s^2", gt=0.0)
    catchup_speed_mps: float = option(
        3.0, "bound on the catch-up offset's speed |D'| (or its speed at the resume, if larger): "
        "the car's speed stays within its reference's plus this (agents/outage.py)",
        unit="m/s", gt=0.0)
    feedforward: Literal["none", "reference_acceleration"] = option(
        "none", "\"reference_acceleration\": add p''_{k-1}(t - T) of the reconstruction fit to "
        "eq. (22) (scenarios/chain20.toml); \"none\": the paper's law")


@dataclass(frozen=True, slots=True)
@_checked
class ReconstructionOptions:
    """Delayed-reference reconstruction from the predecessor's timestamped samples."""

    half_window_s: float = option(0.05, "two-sided least-squares window around t - T",
                                  unit="s", gt=0.0)
    degree: int = option(3, "polynomial degree of the local fit", ge=1, le=MAX_FIT_DEGREE)
    capacity: int = option(4096, "samples kept (bounded history)", ge=16, le=10_000_000)
    max_extrapolation_s: float = option(0.1, "horizon past the newest sample before holding",
                                        unit="s", ge=0.0)
    stale_timeout_s: float = option(0.5, "stale longer than this: the follower comes to rest",
                                    unit="s", gt=0.0)
    max_gap_s: float = option(1.0, "samples further apart are never fitted across",
                              unit="s", gt=0.0)


@dataclass(frozen=True, slots=True)
@_checked
class DivergenceOptions:
    """Envelope of a plausible car (``agents/car.py``): a car whose measured tracking error
    (follower: local, |y - p_{k-1}(t - T)|; leader: |y - p*(t)|) exceeds ``max_error_m``, whose
    speed |v| exceeds ``max_speed_mps``, or whose state is not finite, is declared diverged
    (latched, mode 3) and braked to rest at ``stop_decel_mps2`` with w = 0."""

    max_error_m: float = option(5.0, "largest plausible measured tracking error", unit="m",
                                gt=0.0)
    max_speed_mps: float = option(10.0, "largest plausible speed |v|", unit="m/s", gt=0.0)
    stop_decel_mps2: float = option(2.0, "braking of a diverged car to rest", unit="m/s^2",
                                    gt=0.0)


@dataclass(frozen=True, slots=True)
@_checked
class CarConfig:
    """Everything one car process needs to know about itself."""

    car_id: str
    role: Role
    follows: str | None = None  # predecessor's car_id (followers only)
    delay_s: float = option(0.5, "T: the delay behind the predecessor", unit="s", gt=0.0)
    observer: ObserverDesign = field(default_factory=ObserverDesign)
    controller: ControllerDesign = field(default_factory=ControllerDesign)
    clutch_eps_s: float = option(2.5, "epsilon of eq. (28), (29)", unit="s", gt=0.0)
    s_min_mps: float = option(0.1, "speed floor used to build M (singularity guard)",
                              unit="m/s", gt=0.0)
    leader: LeaderOptions = field(default_factory=LeaderOptions)
    follower: FollowerOptions = field(default_factory=FollowerOptions)
    reconstruction: ReconstructionOptions = field(default_factory=ReconstructionOptions)
    initial: InitialState | None = None  # None: docs/equations.md's offset rule
    sensor_noise_std_m: float = option(0.0, "Gaussian, per axis, on every measured position",
                                       unit="m", ge=0.0)
    limits: ActuatorLimits = field(default_factory=ActuatorLimits)
    seed: int = 0
    divergence: DivergenceOptions = field(default_factory=DivergenceOptions)

    def __post_init__(self) -> None:
        check_options(self)
        check_role_options(self.role, self.observer, self.follower)


def check_role_options(role: str, observer: ObserverDesign, follower: FollowerOptions) -> None:
    """Raise ValueError for an option a car of this role cannot run with (cross-field rules).

    The laws read the disturbance estimate z1 (eq. (13), (22)), so the observer needs p >= 1,
    except for a follower with ``use_disturbance = False``, which builds its observer with
    p = 0 whatever ``disturbance_order`` says.
    """
    uses_z = role == "leader" or follower.use_disturbance
    if uses_z and observer.disturbance_order < 1:
        raise ValueError(
            f"observer.disturbance_order: a {role} that uses the disturbance estimate z1 needs "
            f">= 1, got {observer.disturbance_order}"
            + (" (or set follower.use_disturbance = false)" if role == "follower" else "")
        )


#: The sub-tables of a car: CarConfig field -> its dataclass (the scenario's [cars.<name>]).
CAR_TABLES: dict[str, type] = {
    "observer": ObserverDesign,
    "controller": ControllerDesign,
    "leader": LeaderOptions,
    "follower": FollowerOptions,
    "reconstruction": ReconstructionOptions,
    "limits": ActuatorLimits,
    "divergence": DivergenceOptions,
}


@dataclass(frozen=True, slots=True)
class ReferenceConfig:
    """The leader's reference trajectory, by kind, with its parameters (SI units)."""

    kind: Literal["paper_blend", "circle", "figure_eight", "line"] = "paper_blend"
    params: tuple[tuple[str, float], ...] = ()  # (name, value) pairs; kind-specific


@dataclass(frozen=True, slots=True)
@_checked
class TimingConfig:
    """Rates and integration of a run (one process or distributed)."""

    duration_s: float = option(40.0, "run length after t = 0", unit="s", gt=0.0)
    control_rate_hz: float = option(1000.0, "control ticks per second of every car", unit="Hz",
                                    gt=0.0)
    publish_rate_hz: float = option(100.0, "pose samples per second of every car", unit="Hz",
                                    gt=0.0)
    rk4_substeps: int = option(1, "plant RK4 steps per control tick", ge=1, le=1000)
    preroll_s: float | None = option(
        None, "straight drive before t = 0 (default: T_max + window + margin)", unit="s", ge=0.0)

    def __post_init__(self) -> None:
        check_options(self)
        check_rates(self.publish_rate_hz, self.control_rate_hz)


def check_rates(publish_rate_hz: float, control_rate_hz: float) -> None:
    """A publish instant is served by a control tick: publish_rate_hz <= control_rate_hz (Hz).

    The one rule for the car (``TimingConfig``) and ``formation scenario check``.
    """
    if publish_rate_hz > control_rate_hz:
        raise ValueError(f"publish_rate_hz: {publish_rate_hz:g} Hz must be <= control_rate_hz "
                         f"({control_rate_hz:g} Hz)")


@dataclass(frozen=True, slots=True)
class SimConfig:
    """A whole formation: the reference, the cars, the timing and the master seed."""

    cars: tuple[CarConfig, ...]
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    timing: TimingConfig = field(default_factory=TimingConfig)
    seed: int = 0


#: Margin added to the default pre-roll, s (see :func:`preroll_s`).
PREROLL_MARGIN_S = 0.25


def with_duration(cfg: SimConfig, duration_s: float | None) -> SimConfig:
    """``cfg`` with its run length overridden (``--duration``, ``duration_s=``), s; None: as is.

    The one place an override enters a run; ``TimingConfig`` checks the value.
    """
    if duration_s is None:
        return cfg
    return replace(cfg, timing=replace(cfg.timing, duration_s=float(duration_s)))


def preroll_s(cfg: SimConfig) -> float:
    """The straight pre-roll before t = 0, s: the one definition every runner uses.

    ``TimingConfig.preroll_s`` when given, else max T (followers) + max half_window_s +
    :data:`PREROLL_MARGIN_S`, so every follower's first reconstruction window lies in the pre-roll.
    """
    if cfg.timing.preroll_s is not None:
        return float(cfg.timing.preroll_s)
    t_max = max((c.delay_s for c in cfg.cars if c.role == "follower"), default=0.0)
    w_max = max(c.reconstruction.half_window_s for c in cfg.cars)
    return t_max + w_max + PREROLL_MARGIN_S
