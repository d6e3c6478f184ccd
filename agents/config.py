"""Plain, frozen configuration of one car and of a one-process simulation.

This module is the contract between the scenario files (validated by pydantic in
``formation.scenario``) and the pure control core: the scenario layer converts a validated
file into these dataclasses, and everything in ``agents/`` reads only these. Units are SI
and are carried in the field names (``_s``, ``_m``, ``_rad``, ``_mps``, ``_radps``, ``_hz``).

The first value of every ``Literal`` option is the default documented in
``shared/design/equations.md`` ("Interpretation choices").
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

Role = Literal["leader", "follower"]


@dataclass(frozen=True, slots=True)
class ObserverDesign:
    """GPI observer gains, eq. (7), (27).

    Either explicit ``poles`` (rad/s, n + p of them, conjugate pairs as complex numbers) or the
    paper's factors, read for the fifth-order observer as
    (s^2 + 2 zeta wn s + wn^2)^2 (s + p). Defaults give (s + 20)^5.
    """

    zeta: float = 1.0
    wn_radps: float = 20.0
    p_radps: float = 20.0
    poles: tuple[complex, ...] | None = None
    disturbance_order: int = 3  # p in eq. (7): number of z states


@dataclass(frozen=True, slots=True)
class ControllerDesign:
    """Feedback gains from s^2 + 2 zeta_c wn_c s + wn_c^2: k1 = 2 zeta_c wn_c, k0 = wn_c^2."""

    zeta_c: float = 1.0
    wn_c_radps: float = 2.0


@dataclass(frozen=True, slots=True)
class ActuatorLimits:
    """Optional saturation of the car's inputs and speed (None = unlimited)."""

    v_min_mps: float | None = None  # speed floor (0.0 forbids reversing)
    v_max_mps: float | None = None
    w_max_radps: float | None = None
    a_max_mps2: float | None = None  # |v'|


@dataclass(frozen=True, slots=True)
class InitialState:
    """State (x, y, theta, v) of the car at t = 0, the end of its straight pre-roll."""

    x_m: float
    y_m: float
    theta_rad: float
    v_mps: float


@dataclass(frozen=True, slots=True)
class LeaderOptions:
    """Interpretation choices for the leader, eq. (13)-(15)."""

    clutch: Literal["velocity_error", "literal"] = "velocity_error"  # choice 1
    observer_on: Literal["tracking_error", "position"] = "tracking_error"  # "digital controller"
    cancel_disturbance: bool = False  # the "+ z1" variant of eq. (13)
    m_from: Literal["v_sm", "e2_hat"] = "v_sm"  # M from v_sm; "e2_hat": unsmoothed, (13)/(14)


@dataclass(frozen=True, slots=True)
class FollowerOptions:
    """Interpretation choices for the follower, eq. (22)-(25), (28)-(29)."""

    m_from: Literal["v_hat", "unclutched"] = "v_hat"  # choice 2
    use_disturbance: bool = True  # False: z = 0 (what the GPI observer buys)
    rest_decel_mps2: float = 0.5  # deceleration when the reference has timed out
    # "reference_acceleration": add p''_{k-1}(t - T) of the reconstruction fit to eq. (22)
    feedforward: Literal["none", "reference_acceleration"] = "none"


@dataclass(frozen=True, slots=True)
class ReconstructionOptions:
    """Delayed-reference reconstruction from the predecessor's timestamped samples."""

    half_window_s: float = 0.05  # two-sided least-squares window around t - T
    degree: int = 3  # polynomial degree of the local fit
    capacity: int = 4096  # samples kept (bounded history)
    max_extrapolation_s: float = 0.1  # horizon past the newest sample before holding
    stale_timeout_s: float = 0.5  # stale longer than this: the follower comes to rest


@dataclass(frozen=True, slots=True)
class DivergenceOptions:
    """Envelope of a plausible car (``agents/car.py``): a car whose measured tracking error
    (follower: local, |y - p_{k-1}(t - T)|; leader: |y - p*(t)|) exceeds ``max_error_m``, whose
    speed |v| exceeds ``max_speed_mps``, or whose state is not finite, is declared diverged
    (latched, mode 3) and braked to rest at ``stop_decel_mps2`` with w = 0."""

    max_error_m: float = 5.0
    max_speed_mps: float = 10.0
    stop_decel_mps2: float = 2.0


@dataclass(frozen=True, slots=True)
class CarConfig:
    """Everything one car process needs to know about itself."""

    car_id: str
    role: Role
    follows: str | None = None  # predecessor's car_id (followers only)
    delay_s: float = 0.5  # T
    observer: ObserverDesign = field(default_factory=ObserverDesign)
    controller: ControllerDesign = field(default_factory=ControllerDesign)
    clutch_eps_s: float = 2.5  # epsilon of eq. (28), (29)
    s_min_mps: float = 0.1  # speed floor used to build M (singularity guard)
    leader: LeaderOptions = field(default_factory=LeaderOptions)
    follower: FollowerOptions = field(default_factory=FollowerOptions)
    reconstruction: ReconstructionOptions = field(default_factory=ReconstructionOptions)
    initial: InitialState | None = None  # None: the design notes' offset rule
    sensor_noise_std_m: float = 0.0  # Gaussian, per axis, on every measured position
    limits: ActuatorLimits = field(default_factory=ActuatorLimits)
    seed: int = 0
    divergence: DivergenceOptions = field(default_factory=DivergenceOptions)


@dataclass(frozen=True, slots=True)
class ReferenceConfig:
    """The leader's reference trajectory, by kind, with its parameters (SI units)."""

    kind: Literal["paper_blend", "circle", "figure_eight", "line"] = "paper_blend"
    params: tuple[tuple[str, float], ...] = ()  # (name, value) pairs; kind-specific


@dataclass(frozen=True, slots=True)
class TimingConfig:
    """Rates and integration of a run (one process or distributed)."""

    duration_s: float = 40.0
    control_rate_hz: float = 1000.0
    publish_rate_hz: float = 100.0
    rk4_substeps: int = 1  # plant RK4 steps per control tick
    preroll_s: float | None = None  # None: T_max + reconstruction window + margin


@dataclass(frozen=True, slots=True)
class SimConfig:
    """A whole formation: the reference, the cars, the timing and the master seed."""

    cars: tuple[CarConfig, ...]
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    timing: TimingConfig = field(default_factory=TimingConfig)
    seed: int = 0
