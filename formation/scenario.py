"""Scenario files: TOML, validated by pydantic, converted into `agents.config` dataclasses.

Only this module reads scenario files. A file has these sections (names carry units)::

    [scenario]        name, description, duration_s, seed, control_rate_hz, publish_rate_hz,
                      rk4_substeps, preroll_s
    [bus]             bus.config.BusSettings (mode, connect, listen, lease_ms, keep_alive, ...)
    [reference]       kind = "paper_blend" | "circle" | "figure_eight" | "line" and its parameters
    [defaults.car]    any car field except id, role, follows, initial, seed: applied to every car
                      before the car's own table (a nested table is merged key by key)
    [[cars]]          id, role, follows, delay_s, clutch_eps_s, s_min_mps, sensor_noise_std_m, seed,
                      [cars.observer], [cars.controller], [cars.leader], [cars.follower],
                      [cars.reconstruction], [cars.initial], [cars.limits], [cars.clock]
    [[links]]         from, to, seed, [links.impairment] (bus.impairment.ImpairmentConfig);
                      a follower without a [[links]] entry receives its predecessor ideally

Every model forbids unknown fields, so a misspelt name is an error instead of a silent default.
`load_scenario` turns every problem (TOML syntax, types, ranges, the formation graph) into one
`ScenarioError` whose message has one line per problem: ``FILE: FIELD.PATH: what is wrong``.

Defaults come from the dataclasses of `agents.config` (one source of truth), except a car's
``seed`` (default: its index in ``[[cars]]``, so cars draw independent noise) and ``initial``
(default for a follower: the design notes' offset rule, resolved by `Scenario.to_sim_config`).
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import re
import tomllib
import typing
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    field_validator,
    model_validator,
)

from agents import config as ac
from bus.config import BusSettings
from bus.impairment import ImpairmentConfig

__all__ = [
    "DEFAULT_SCENARIO",
    "SCENARIO_DIR",
    "ScenarioError",
    "Scenario",
    "CarSection",
    "ClockSection",
    "LinkSection",
    "json_schema",
    "load_scenario",
    "parse_scenario",
    "packaged_scenario",
]

#: The repository's scenarios/ directory (works from any working directory).
SCENARIO_DIR: Path = Path(__file__).resolve().parent.parent / "scenarios"
#: The default scenario of `formation run`: the paper's section IV.
DEFAULT_SCENARIO: Path = SCENARIO_DIR / "paper.toml"

_ID_RE = re.compile(r"^[A-Za-z0-9_-]+$")
_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]+$")
_SUBPATH_RE = re.compile(r"^([a-z_][a-z0-9_]*): (.*)$", re.S)  # "field: problem" messages


def packaged_scenario(name: str) -> Path:
    """Path of a shipped scenario by stem (``"paper"``) or file name (``"paper.toml"``)."""
    stem = name[:-5] if name.endswith(".toml") else name
    path = SCENARIO_DIR / f"{stem}.toml"
    if not path.is_file():
        shipped = sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))
        raise ValueError(f"no shipped scenario {name!r}; shipped: {', '.join(shipped)}")
    return path


def _default(cls: type, name: str) -> Any:
    """Default value of field `name` of dataclass `cls` (works with slots=True)."""
    for f in dataclasses.fields(cls):
        if f.name == name:
            if f.default is not dataclasses.MISSING:
                return f.default
            if f.default_factory is not dataclasses.MISSING:
                return f.default_factory()
    raise KeyError(f"{cls.__name__}.{name} has no default")


PosFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Probability = Annotated[float, Field(ge=0.0, le=1.0)]


class _Model(BaseModel):
    """Base of every section: unknown fields are errors; no str -> number coercion."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, populate_by_name=True)


# --------------------------------------------------------------------------- [scenario]
class ScenarioSection(_Model):
    """Run-wide settings: duration, master seed, rates (Hz), plant integration."""

    name: str = Field(description="run name, [A-Za-z0-9_.-]+ (used in the run directory name)")
    description: str = ""
    duration_s: PosFloat = _default(ac.TimingConfig, "duration_s")
    seed: Annotated[int, Field(ge=0)] = 0
    control_rate_hz: PosFloat = _default(ac.TimingConfig, "control_rate_hz")
    publish_rate_hz: PosFloat = _default(ac.TimingConfig, "publish_rate_hz")
    rk4_substeps: Annotated[int, Field(ge=1, le=1000)] = _default(ac.TimingConfig, "rk4_substeps")
    preroll_s: NonNegFloat | None = Field(
        default=None, description="straight drive before t = 0 (default: T_max + window + margin)"
    )
    clock: Literal["real", "virtual"] = Field(
        default="real", description="run clock of a distributed run (formation/virtual_clock.py)"
    )

    @field_validator("name")
    @classmethod
    def _check_name(cls, v: str) -> str:
        if not _NAME_RE.match(v):
            raise ValueError(f"name {v!r} must match [A-Za-z0-9_.-]+")
        return v

    @model_validator(mode="after")
    def _check_rates(self) -> ScenarioSection:
        if self.publish_rate_hz > self.control_rate_hz:
            raise ValueError(
                f"publish_rate_hz: {self.publish_rate_hz:g} Hz must be <= control_rate_hz "
                f"({self.control_rate_hz:g} Hz)"
            )
        return self


# --------------------------------------------------------------------------- [reference]
class _RefBase(_Model):
    def params(self) -> tuple[tuple[str, float], ...]:
        """(name, value) pairs of `agents.config.ReferenceConfig.params`, in declared order."""
        return tuple(
            (name, float(getattr(self, name))) for name in type(self).model_fields if name != "kind"
        )


def _ref_default(kind: str, name: str) -> float:
    from agents.references import reference_parameters

    return reference_parameters(kind)[name]


class _CheckedRef(_RefBase):
    @model_validator(mode="after")
    def _check_buildable(self) -> _CheckedRef:
        from agents.references import make_reference  # the same checks the run applies

        make_reference(ac.ReferenceConfig(kind=self.kind, params=self.params()))  # type: ignore
        return self


class PaperBlendRef(_CheckedRef):
    """The paper's section IV: x* = a(t) cos(w t), y* = b(t) sin(w t); a, b blend from
    (a_start_m, b_start_m) to (a_end_m, b_end_m) over [blend_start_s, blend_end_s]."""

    kind: Literal["paper_blend"]
    omega_radps: FiniteFloat = _ref_default("paper_blend", "omega_radps")
    a_start_m: PosFloat = _ref_default("paper_blend", "a_start_m")
    b_start_m: PosFloat = _ref_default("paper_blend", "b_start_m")
    a_end_m: PosFloat = _ref_default("paper_blend", "a_end_m")
    b_end_m: PosFloat = _ref_default("paper_blend", "b_end_m")
    blend_start_s: FiniteFloat = _ref_default("paper_blend", "blend_start_s")
    blend_end_s: FiniteFloat = _ref_default("paper_blend", "blend_end_s")


class CircleRef(_CheckedRef):
    """p*(t) = center + radius (cos(w t + phase), sin(w t + phase)); w > 0 counter-clockwise."""

    kind: Literal["circle"]
    radius_m: PosFloat = _ref_default("circle", "radius_m")
    omega_radps: FiniteFloat = _ref_default("circle", "omega_radps")
    center_x_m: FiniteFloat = _ref_default("circle", "center_x_m")
    center_y_m: FiniteFloat = _ref_default("circle", "center_y_m")
    phase_rad: FiniteFloat = _ref_default("circle", "phase_rad")


class FigureEightRef(_CheckedRef):
    """Lemniscate of Gerono: p*(t) = center + (A sin q, (B / 2) sin 2q), q = w t + phase."""

    kind: Literal["figure_eight"]
    amplitude_x_m: PosFloat = _ref_default("figure_eight", "amplitude_x_m")
    amplitude_y_m: PosFloat = _ref_default("figure_eight", "amplitude_y_m")
    omega_radps: FiniteFloat = _ref_default("figure_eight", "omega_radps")
    center_x_m: FiniteFloat = _ref_default("figure_eight", "center_x_m")
    center_y_m: FiniteFloat = _ref_default("figure_eight", "center_y_m")
    phase_rad: FiniteFloat = _ref_default("figure_eight", "phase_rad")


class LineRef(_CheckedRef):
    """Straight line at constant velocity: p*(t) = (x0, y0) + (vx, vy) t."""

    kind: Literal["line"]
    x0_m: FiniteFloat = _ref_default("line", "x0_m")
    y0_m: FiniteFloat = _ref_default("line", "y0_m")
    vx_mps: FiniteFloat = _ref_default("line", "vx_mps")
    vy_mps: FiniteFloat = _ref_default("line", "vy_mps")


ReferenceSection = Annotated[
    PaperBlendRef | CircleRef | FigureEightRef | LineRef, Field(discriminator="kind")
]


# --------------------------------------------------------------------------- car sub-tables
def _to_pole(q: Any, i: int) -> complex:
    if isinstance(q, bool):
        raise ValueError(f"pole {i}: expected a number or [re, im], got {q!r}")
    if isinstance(q, int | float):
        return complex(float(q), 0.0)
    if isinstance(q, complex):
        return q
    if isinstance(q, list | tuple) and len(q) == 2 and all(
        isinstance(x, int | float) and not isinstance(x, bool) for x in q
    ):
        return complex(float(q[0]), float(q[1]))
    raise ValueError(f"pole {i}: expected a number or [re, im], got {q!r}")


class ObserverSection(_Model):
    """GPI observer design, eq. (7), (27): either ``poles`` or (zeta, wn_radps, p_radps).

    ``poles``: rad/s, n + p = 2 + disturbance_order of them, each a real number or [re, im]
    (complex poles in conjugate pairs, all in the open left half plane).
    """

    zeta: PosFloat = _default(ac.ObserverDesign, "zeta")
    wn_radps: PosFloat = _default(ac.ObserverDesign, "wn_radps")
    p_radps: PosFloat = _default(ac.ObserverDesign, "p_radps")
    poles: list[Any] | None = None
    disturbance_order: Annotated[int, Field(ge=0, le=10)] = _default(
        ac.ObserverDesign, "disturbance_order"
    )

    @field_validator("poles", mode="after")
    @classmethod
    def _check_poles(cls, v: list[Any] | None) -> list[Any] | None:
        if v is None:
            return None
        return [_to_pole(q, i) for i, q in enumerate(v)]

    @model_validator(mode="after")
    def _check_design(self) -> ObserverSection:
        factors = {"zeta", "wn_radps", "p_radps"} & self.model_fields_set
        if self.poles is not None and factors:
            raise ValueError(
                f"poles: give either poles or zeta/wn_radps/p_radps, not both (also set: "
                f"{', '.join(sorted(factors))})"
            )
        from agents.gains import observer_poles  # the same check the controller applies

        observer_poles(self.to_design())
        return self

    def to_design(self) -> ac.ObserverDesign:
        """The `agents.config.ObserverDesign`."""
        return ac.ObserverDesign(
            zeta=self.zeta,
            wn_radps=self.wn_radps,
            p_radps=self.p_radps,
            poles=None if self.poles is None else tuple(self.poles),
            disturbance_order=self.disturbance_order,
        )


class ControllerSection(_Model):
    """Feedback gains from s^2 + 2 zeta_c wn_c s + wn_c^2 (k1 = 2 zeta_c wn_c, k0 = wn_c^2)."""

    zeta_c: PosFloat = _default(ac.ControllerDesign, "zeta_c")
    wn_c_radps: PosFloat = _default(ac.ControllerDesign, "wn_c_radps")


class LeaderSection(_Model):
    """Interpretation choices of the leader law, eq. (13)-(15)."""

    clutch: Literal["velocity_error", "literal"] = _default(ac.LeaderOptions, "clutch")
    observer_on: Literal["tracking_error", "position"] = _default(ac.LeaderOptions, "observer_on")
    cancel_disturbance: bool = _default(ac.LeaderOptions, "cancel_disturbance")
    m_from: Literal["v_sm", "e2_hat"] = _default(ac.LeaderOptions, "m_from")


class FollowerSection(_Model):
    """Interpretation choices of the follower law, eq. (22)-(25), (28)-(29)."""

    m_from: Literal["v_hat", "unclutched"] = _default(ac.FollowerOptions, "m_from")
    use_disturbance: bool = _default(ac.FollowerOptions, "use_disturbance")
    rest_decel_mps2: PosFloat = _default(ac.FollowerOptions, "rest_decel_mps2")


class ReconstructionSection(_Model):
    """Delayed-reference reconstruction: local least-squares fit around t - T."""

    half_window_s: PosFloat = _default(ac.ReconstructionOptions, "half_window_s")
    degree: Annotated[int, Field(ge=1, le=7)] = _default(ac.ReconstructionOptions, "degree")
    capacity: Annotated[int, Field(ge=16, le=10_000_000)] = _default(
        ac.ReconstructionOptions, "capacity"
    )
    max_extrapolation_s: NonNegFloat = _default(ac.ReconstructionOptions, "max_extrapolation_s")
    stale_timeout_s: PosFloat = _default(ac.ReconstructionOptions, "stale_timeout_s")


class InitialSection(_Model):
    """State (x, y, theta, v) at t = 0, the end of the car's straight pre-roll."""

    x_m: FiniteFloat
    y_m: FiniteFloat
    theta_rad: FiniteFloat
    v_mps: FiniteFloat

    def to_initial(self) -> ac.InitialState:
        return ac.InitialState(self.x_m, self.y_m, self.theta_rad, self.v_mps)


class LimitsSection(_Model):
    """Actuator and speed limits (absent = unlimited)."""

    v_min_mps: FiniteFloat | None = None
    v_max_mps: PosFloat | None = None
    w_max_radps: PosFloat | None = None
    a_max_mps2: PosFloat | None = None

    @model_validator(mode="after")
    def _check_range(self) -> LimitsSection:
        if (
            self.v_min_mps is not None
            and self.v_max_mps is not None
            and self.v_min_mps >= self.v_max_mps
        ):
            raise ValueError(
                f"v_min_mps: {self.v_min_mps:g} must be < v_max_mps ({self.v_max_mps:g})"
            )
        return self


class ClockSection(_Model):
    """The car's run clock relative to the shared epoch (to study unsynchronised clocks).

    The car reads t_car = (1 + drift_ppm 1e-6) t + offset_s (see `bus.clock.RunClock`).
    """

    offset_s: Annotated[float, Field(ge=-60.0, le=60.0)] = 0.0
    drift_ppm: Annotated[float, Field(ge=-1e4, le=1e4)] = 0.0


_CAR_FIELDS_NOT_IN_DEFAULTS = frozenset({"id", "role", "follows", "initial", "seed"})


class CarDefaults(_Model):
    """[defaults.car]: the car fields shared by every car (applied before each car's table).

    Validated on its own so a bad value is reported once, at ``defaults.car.<field>``.
    """

    delay_s: PosFloat | None = None
    observer: ObserverSection | None = None
    controller: ControllerSection | None = None
    clutch_eps_s: PosFloat | None = None
    s_min_mps: PosFloat | None = None
    leader: LeaderSection | None = None
    follower: FollowerSection | None = None
    reconstruction: ReconstructionSection | None = None
    sensor_noise_std_m: NonNegFloat | None = None
    limits: LimitsSection | None = None
    clock: ClockSection | None = None


class CarSection(_Model):
    """One [[cars]] entry (after [defaults.car] has been merged in)."""

    id: str = Field(description="car id, [A-Za-z0-9_-]+, unique")
    role: Literal["leader", "follower"]
    follows: str | None = Field(default=None, description="predecessor's id (followers only)")
    delay_s: PosFloat = Field(default=_default(ac.CarConfig, "delay_s"), description="T (s)")
    observer: ObserverSection = Field(default_factory=ObserverSection)
    controller: ControllerSection = Field(default_factory=ControllerSection)
    clutch_eps_s: PosFloat = _default(ac.CarConfig, "clutch_eps_s")
    s_min_mps: PosFloat = _default(ac.CarConfig, "s_min_mps")
    leader: LeaderSection = Field(default_factory=LeaderSection)
    follower: FollowerSection = Field(default_factory=FollowerSection)
    reconstruction: ReconstructionSection = Field(default_factory=ReconstructionSection)
    initial: InitialSection | None = Field(
        default=None, description="absent for a follower: the design notes' offset rule"
    )
    sensor_noise_std_m: NonNegFloat = _default(ac.CarConfig, "sensor_noise_std_m")
    limits: LimitsSection = Field(default_factory=LimitsSection)
    clock: ClockSection = Field(default_factory=ClockSection)
    seed: Annotated[int, Field(ge=0)] | None = Field(
        default=None, description="noise seed (default: the car's index in [[cars]])"
    )

    @field_validator("id")
    @classmethod
    def _check_id(cls, v: str) -> str:
        if not _ID_RE.match(v):
            raise ValueError(f"id {v!r} must match [A-Za-z0-9_-]+")
        return v

    @model_validator(mode="after")
    def _check_role(self) -> CarSection:
        if self.role == "leader":
            if self.follows is not None:
                raise ValueError("follows: a leader follows no car; remove it or use role = "
                                 "\"follower\"")
            if self.initial is None:
                raise ValueError("initial: the leader needs [cars.initial] (x_m, y_m, theta_rad, "
                                 "v_mps); only followers default to the offset rule")
        elif self.follows is None:
            raise ValueError("follows: a follower needs the id of the car it follows")
        return self




class DefaultsSection(_Model):
    """[defaults]: only ``car`` for now."""

    car: CarDefaults = Field(default_factory=CarDefaults)


# --------------------------------------------------------------------------- [[links]]
class LinkSection(_Model):
    """One [[links]] entry: receive-side impairment of the samples ``from`` -> ``to``."""

    from_: str = Field(alias="from", description="the predecessor's id (publisher)")
    to: str = Field(description="the follower's id (receiver)")
    impairment: ImpairmentConfig = Field(default_factory=ImpairmentConfig)
    seed: Annotated[int, Field(ge=0)] | None = Field(
        default=None, description="impairment seed (default: derived from [scenario] seed)"
    )


# --------------------------------------------------------------------------- Scenario
def _merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """Deep merge: tables merge key by key; any other value in `over` replaces `base`'s."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


class Scenario(_Model):
    """A validated scenario file. Build with `load_scenario` or `parse_scenario`."""

    scenario: ScenarioSection
    bus: BusSettings = Field(default_factory=BusSettings)
    reference: ReferenceSection = Field(default_factory=lambda: PaperBlendRef(kind="paper_blend"))
    defaults: DefaultsSection = Field(default_factory=DefaultsSection)
    cars: list[CarSection] = Field(min_length=1)
    links: list[LinkSection] = Field(default_factory=list)

    _source: Path | None = PrivateAttr(default=None)

    @model_validator(mode="before")
    @classmethod
    def _apply_defaults(cls, data: Any) -> Any:
        if not isinstance(data, Mapping):
            return data
        defaults = data.get("defaults")
        car_defaults = defaults.get("car") if isinstance(defaults, Mapping) else None
        cars = data.get("cars")
        if not isinstance(car_defaults, Mapping) or not isinstance(cars, list):
            return data
        shared = {k: v for k, v in car_defaults.items() if k not in _CAR_FIELDS_NOT_IN_DEFAULTS}
        out = dict(data)
        out["cars"] = [_merge(shared, c) if isinstance(c, Mapping) else c for c in cars]
        return out

    @model_validator(mode="after")
    def _check_formation(self) -> Scenario:
        problems = list(_formation_problems(self))
        if problems:
            raise ValueError("\n".join(problems))
        return self

    # ---- queries
    @property
    def source(self) -> Path | None:
        """The file this scenario was loaded from (None for `parse_scenario` without a path)."""
        return self._source

    @property
    def name(self) -> str:
        return self.scenario.name

    @property
    def car_ids(self) -> tuple[str, ...]:
        return tuple(c.id for c in self.cars)

    @property
    def leader_id(self) -> str:
        return next(c.id for c in self.cars if c.role == "leader")

    def car(self, car_id: str) -> CarSection:
        """The car section of `car_id` (ValueError naming the known ids otherwise)."""
        for c in self.cars:
            if c.id == car_id:
                return c
        raise ValueError(f"no car {car_id!r} in scenario {self.name!r}; cars: "
                         f"{', '.join(self.car_ids)}")

    def depth(self, car_id: str) -> int:
        """k: number of links from the leader to `car_id` (0 for the leader)."""
        k, c = 0, self.car(car_id)
        while c.follows is not None:
            k, c = k + 1, self.car(c.follows)
        return k

    def chain_order(self) -> tuple[str, ...]:
        """Car ids so that every car comes after the car it follows (stable in file order)."""
        return tuple(sorted(self.car_ids, key=lambda i: (self.depth(i), self.car_ids.index(i))))

    def link(self, src: str, dst: str) -> LinkSection | None:
        """The [[links]] entry for (src -> dst), or None (an ideal link)."""
        return next((lk for lk in self.links if lk.from_ == src and lk.to == dst), None)

    def link_impairments(self) -> dict[tuple[str, str], Any]:
        """ImpairmentConfig per (predecessor, follower) pair of every follower (ideal if absent)."""
        out: dict[tuple[str, str], Any] = {}
        for c in self.cars:
            if c.follows is not None:
                lk = self.link(c.follows, c.id)
                out[(c.follows, c.id)] = lk.impairment if lk is not None else ImpairmentConfig()
        return out

    def link_seeds(self) -> dict[tuple[str, str], int]:
        """Seed of `bus.impairment.LinkImpairment` per (predecessor, follower) pair.

        A link's own ``seed`` if given, else ``1_000_003 * scenario.seed + 1000 + i`` with i the
        follower's index in [[cars]] (distinct per link, reproducible, independent of file order
        of [[links]]).
        """
        out: dict[tuple[str, str], int] = {}
        for i, c in enumerate(self.cars):
            if c.follows is None:
                continue
            lk = self.link(c.follows, c.id)
            if lk is not None and lk.seed is not None:
                out[(c.follows, c.id)] = lk.seed
            else:
                out[(c.follows, c.id)] = 1_000_003 * self.scenario.seed + 1000 + i
        return out

    # ---- conversion
    def car_configs(self) -> dict[str, ac.CarConfig]:
        """CarConfig per car id, with initial states resolved (offset rule) in chain order."""
        resolved: dict[str, ac.CarConfig] = {}
        for car_id in self.chain_order():
            c = self.car(car_id)
            if c.initial is not None:
                initial = c.initial.to_initial()
            else:
                if c.follows is None:  # unreachable: CarSection._check_role
                    raise ValueError(f"cars: {c.id} needs either initial or follows")
                initial = _offset_rule(resolved[c.follows].initial, c.delay_s, self.depth(car_id))
            resolved[car_id] = ac.CarConfig(
                car_id=c.id,
                role=c.role,
                follows=c.follows,
                delay_s=c.delay_s,
                observer=c.observer.to_design(),
                controller=ac.ControllerDesign(**c.controller.model_dump()),
                clutch_eps_s=c.clutch_eps_s,
                s_min_mps=c.s_min_mps,
                leader=ac.LeaderOptions(**c.leader.model_dump()),
                follower=ac.FollowerOptions(**c.follower.model_dump()),
                reconstruction=ac.ReconstructionOptions(**c.reconstruction.model_dump()),
                initial=initial,
                sensor_noise_std_m=c.sensor_noise_std_m,
                limits=ac.ActuatorLimits(**c.limits.model_dump()),
                seed=self.car_ids.index(c.id) if c.seed is None else c.seed,
            )
        return {i: resolved[i] for i in self.car_ids}

    def car_config(self, car_id: str) -> ac.CarConfig:
        """The resolved CarConfig of one car."""
        self.car(car_id)
        return self.car_configs()[car_id]

    def to_sim_config(self) -> ac.SimConfig:
        """The whole formation as `agents.config.SimConfig` (cars in file order)."""
        s = self.scenario
        return ac.SimConfig(
            cars=tuple(self.car_configs().values()),
            reference=ac.ReferenceConfig(kind=self.reference.kind, params=self.reference.params()),
            timing=ac.TimingConfig(
                duration_s=s.duration_s,
                control_rate_hz=s.control_rate_hz,
                publish_rate_hz=s.publish_rate_hz,
                rk4_substeps=s.rk4_substeps,
                preroll_s=s.preroll_s,
            ),
            seed=s.seed,
        )

    def resolved_dict(self) -> dict[str, Any]:
        """Every field resolved (defaults applied, initial states and seeds filled), JSON-able.

        The result is itself a valid scenario (``parse_scenario(resolved_dict())`` gives the same
        `to_sim_config()`); it is what the run directory's ``scenario.resolved.json`` holds.
        """
        cfgs = self.car_configs()
        cars = []
        for c in self.cars:
            d = c.model_dump(mode="python", by_alias=True)
            cfg = cfgs[c.id]
            d["initial"] = dataclasses.asdict(cfg.initial) if cfg.initial is not None else None
            d["seed"] = cfg.seed
            if c.observer.poles is not None:
                d["observer"] = {
                    "poles": [[q.real, q.imag] for q in c.observer.poles or ()],
                    "disturbance_order": c.observer.disturbance_order,
                }
            else:
                d["observer"].pop("poles", None)
            if c.follows is None:
                d.pop("follows")
            cars.append(d)
        seeds = self.link_seeds()
        out = {
            "scenario": self.scenario.model_dump(mode="json"),
            "bus": self.bus.model_dump(mode="json"),
            "reference": self.reference.model_dump(mode="json"),
            "cars": cars,
            "links": [
                {"from": src, "to": dst, "impairment": _dump(imp), "seed": seeds[(src, dst)]}
                for (src, dst), imp in self.link_impairments().items()
            ],
        }
        return json.loads(json.dumps(out, allow_nan=False))

    def summary(self) -> str:
        """One line: name, cars and who follows whom, reference, duration and rates, links."""
        parts = []
        for c in self.cars:
            if c.role == "leader":
                parts.append(f"{c.id} leads")
            else:
                parts.append(f"{c.id} follows {c.follows} T={c.delay_s:g}s")
        impaired = sum(1 for lk in self.links if not lk.impairment.is_ideal)
        s = self.scenario
        return (
            f"{s.name}: {len(self.cars)} cars ({'; '.join(parts)}), {self.reference.kind} "
            f"reference, {s.duration_s:g} s at {s.control_rate_hz:g} Hz control / "
            f"{s.publish_rate_hz:g} Hz publish, {impaired} impaired link(s)"
        )


def _dump(model: Any) -> Any:
    if isinstance(model, BaseModel):
        return model.model_dump(mode="json", by_alias=True)
    if dataclasses.is_dataclass(model) and not isinstance(model, type):
        return dataclasses.asdict(model)
    return model


def _offset_rule(pred: ac.InitialState | None, delay_s: float, k: int) -> ac.InitialState:
    """Design notes: p_{k-1}(-T) + s_k (0.3, -0.3), heading theta_{k-1}(0) - 0.3 s_k, 0.32 m/s."""
    if pred is None:
        raise ValueError("offset rule: the predecessor has no initial state")
    from agents.plant import offset_rule_initial

    return offset_rule_initial(pred, delay_s, k)


_CarNode = tuple[str | None, str | None, str | None]  # (id, role, follows); None if not a str


def _graph_of(data: Any) -> tuple[list[_CarNode], list[tuple[str | None, str | None]]]:
    """The formation graph read leniently from raw or validated data (non-strings -> None)."""
    def text(x: Any) -> str | None:
        return x if isinstance(x, str) else None

    def get(obj: Any, key: str) -> Any:
        if isinstance(obj, Mapping):
            return obj.get(key)
        return getattr(obj, key if key != "from" else "from_", None)

    cars_raw = get(data, "cars")
    links_raw = get(data, "links")
    cars = [(text(get(c, "id")), text(get(c, "role")), text(get(c, "follows")))
            for c in (cars_raw if isinstance(cars_raw, list) else [])]
    links = [(text(get(lk, "from")), text(get(lk, "to")))
             for lk in (links_raw if isinstance(links_raw, list) else [])]
    return cars, links


def _formation_problems(data: Any) -> Iterator[str]:
    """Cross-field checks of the formation graph, each ``path: message``.

    Exactly one leader; unique ids; every follower's ``follows`` names another existing car; no
    cycles; a link joins a follower to the car it follows, at most once per pair.
    """
    cars, links = _graph_of(data)
    ids = [c[0] for c in cars]
    where: dict[str, int] = {}
    for i, (cid, _, _) in enumerate(cars):
        if cid is None:
            continue
        if cid in where:
            yield f"cars[{i}].id: duplicate id {cid!r} (also cars[{where[cid]}])"
        else:
            where[cid] = i
    known = ", ".join(c for c in ids if c is not None)
    leaders = [i for i, c in enumerate(cars) if c[1] == "leader"]
    if not leaders and cars:
        yield "cars: no car has role = \"leader\"; exactly one is needed"
    elif len(leaders) > 1:
        names = ", ".join(f"cars[{i}] ({cars[i][0]})" for i in leaders)
        yield f"cars: exactly one leader is allowed, found {len(leaders)}: {names}"
    graph_ok = True
    for i, (cid, role, follows) in enumerate(cars):
        if follows is None or role == "leader":
            continue
        if follows not in where:
            graph_ok = False
            close = difflib.get_close_matches(follows, list(where), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            yield f"cars[{i}] ({cid}).follows: no car has id {follows!r}{hint}; cars: {known}"
        elif follows == cid:
            graph_ok = False
            yield f"cars[{i}] ({cid}).follows: a car cannot follow itself"
    if graph_ok:
        reported: set[frozenset[str]] = set()
        for i, (cid, role, follows) in enumerate(cars):
            if cid is None or role == "leader":
                continue
            seen = [cid]
            cur = follows
            while cur is not None:
                if cur in seen:
                    cycle = seen[seen.index(cur):]
                    if frozenset(cycle) not in reported:
                        reported.add(frozenset(cycle))
                        chain = " -> ".join([*cycle, cur])
                        yield (f"cars[{i}] ({cid}).follows: cycle ({chain}, where '->' reads "
                               "'follows'); every chain must end at the leader")
                    break
                seen.append(cur)
                nxt = cars[where[cur]]
                cur = nxt[2] if nxt[1] != "leader" else None
    by_pair: dict[tuple[str, str], int] = {}
    for j, (src, dst) in enumerate(links):
        if dst is None or src is None:
            continue  # a type error, reported by the field validation
        if dst not in where:
            yield f"links[{j}].to: no car has id {dst!r}; cars: {known}"
            continue
        if src not in where:
            yield f"links[{j}].from: no car has id {src!r}; cars: {known}"
            continue
        d_role, d_follows = cars[where[dst]][1], cars[where[dst]][2]
        if d_role == "leader" or d_follows != src:
            want = f"{dst} follows {d_follows!r}" if d_role != "leader" else f"{dst} is the leader"
            yield (f"links[{j}]: a link joins a follower to the car it follows ({src} -> {dst} "
                   f"given, but {want})")
            continue
        if (src, dst) in by_pair:
            yield f"links[{j}]: duplicate link {src} -> {dst} (also links[{by_pair[(src, dst)]}])"
        by_pair[(src, dst)] = j


# --------------------------------------------------------------------------- loading, errors
class ScenarioError(ValueError):
    """Every problem of one scenario file; ``str()`` is one line per problem.

    Attributes
    ----------
    source : str
        The file name (or ``"<scenario>"``).
    problems : list[str]
        ``FIELD.PATH: message`` per problem (without the file name).
    """

    def __init__(self, source: str, problems: Sequence[str]) -> None:
        self.source = source
        self.problems = list(problems)
        super().__init__("\n".join(f"{source}: {p}" for p in self.problems))


def _models_in(annotation: Any) -> list[type[BaseModel]]:
    """The pydantic model classes an annotation can hold (through Optional, list, unions)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    out: list[type[BaseModel]] = []
    for arg in typing.get_args(annotation):
        out.extend(_models_in(arg))
    return out


def _allowed_fields(loc: Sequence[int | str], raw: Any) -> list[str]:
    """Field names allowed where the unknown field at `loc` was found (empty if unknown)."""
    candidates: list[type[BaseModel]] = [Scenario]
    node = raw
    for key in loc[:-1]:
        if isinstance(key, int):
            node = node[key] if isinstance(node, list) and 0 <= key < len(node) else None
            continue
        nxt: list[type[BaseModel]] = []
        for m in candidates:
            for fname, f in m.model_fields.items():
                if key in (fname, f.alias):
                    nxt.extend(_models_in(f.annotation))
        if not nxt and isinstance(node, Mapping) and node.get("kind") == key:
            continue  # discriminator tag inserted by pydantic
        node = node.get(key) if isinstance(node, Mapping) else None
        if len(nxt) > 1 and isinstance(node, Mapping) and "kind" in node:
            nxt = [m for m in nxt if "kind" in m.model_fields
                   and node["kind"] in typing.get_args(m.model_fields["kind"].annotation)] or nxt
        candidates = nxt
    names: list[str] = []
    for m in candidates[:1]:
        names.extend(f.alias or fname for fname, f in m.model_fields.items())
    return names


def _format_loc(loc: Sequence[int | str], raw: Any) -> tuple[str, str]:
    """(dotted path, car note) from a pydantic loc, dropping discriminator tags."""
    parts: list[str] = []
    node = raw
    note = ""
    for key in loc:
        if isinstance(node, Mapping) and isinstance(key, str) and key not in node \
                and node.get("kind") == key:
            continue  # the tag pydantic adds for a discriminated union
        if isinstance(key, int):
            parts[-1:] = [f"{parts[-1]}[{key}]"] if parts else [f"[{key}]"]
            if len(parts) == 1 and parts[0].startswith("cars[") and isinstance(node, list) \
                    and 0 <= key < len(node) and isinstance(node[key], Mapping) \
                    and isinstance(node[key].get("id"), str):
                note = f" ({node[key]['id']})"
        else:
            key = "from" if key == "from_" else key
            parts.append(key)
        if isinstance(node, Mapping):
            node = node.get(key if key != "from_" else "from")
        elif isinstance(node, list) and isinstance(key, int) and 0 <= key < len(node):
            node = node[key]
        else:
            node = None
    path = ".".join(parts)
    if note and path.startswith("cars["):
        head, _, tail = path.partition(".")
        path = f"{head}{note}" + (f".{tail}" if tail else "")
    return path or "(top level)", note


def _from_defaults(loc: Sequence[int | str], raw: Any) -> bool:
    """True when the value at cars[i].<rest> was absent in the car's table (came from defaults)."""
    if len(loc) < 3 or loc[0] != "cars" or not isinstance(loc[1], int):
        return False
    cars = raw.get("cars") if isinstance(raw, Mapping) else None
    if not isinstance(cars, list) or not 0 <= loc[1] < len(cars):
        return False
    node: Any = cars[loc[1]]
    for key in loc[2:]:
        if isinstance(node, Mapping) and key in node:
            node = node[key]
        elif isinstance(node, list) and isinstance(key, int) and 0 <= key < len(node):
            node = node[key]
        else:
            return True
        if not isinstance(node, Mapping | list):
            return False
    return False


def _problems(exc: ValidationError, raw: Any) -> list[str]:
    out: list[str] = []
    has_defaults_error = any(e["loc"][:2] == ("defaults", "car") for e in exc.errors())
    for err in exc.errors():
        loc = err["loc"]
        if not loc and err["type"] == "value_error":
            continue  # the formation checks: parse_scenario reports them from the raw data
        if has_defaults_error and _from_defaults(loc, raw):
            continue  # reported once, at defaults.car.<field>
        path, _ = _format_loc(loc, raw)
        msg = err["msg"]
        kind = err["type"]
        if kind == "value_error":
            msg = msg.removeprefix("Value error, ")
        if kind == "extra_forbidden":
            field = str(loc[-1]) if loc else ""
            allowed = _allowed_fields(loc, raw)
            close = difflib.get_close_matches(field, allowed, n=1, cutoff=0.7)
            msg = "unknown field" + (f" (did you mean {close[0]!r}?)" if close else "")
            if allowed:
                msg += f"; allowed: {', '.join(allowed)}"
        elif kind not in ("value_error", "missing", "model_type") and not isinstance(
            err.get("input"), Mapping | list
        ):
            msg = f"{msg} (got {err.get('input')!r})"
        m = _SUBPATH_RE.match(msg) if kind == "value_error" else None
        if m:  # a model-level check naming its field: "publish_rate_hz: must be ..."
            path = f"{path}.{m.group(1)}" if path != "(top level)" else m.group(1)
            msg = m.group(2)
        if "\n" in msg:
            out.extend(f"{path}: {line}" for line in msg.split("\n") if line)
        else:
            out.append(f"{path}: {msg}")
    seen: set[str] = set()
    return [p for p in out if not (p in seen or seen.add(p))]


def parse_scenario(data: Mapping[str, Any], source: str | Path = "<scenario>") -> Scenario:
    """Validate a scenario given as a dict (a parsed TOML file, or `Scenario.resolved_dict()`).

    Raises
    ------
    ScenarioError
        One line per problem, ``SOURCE: FIELD.PATH: message``.
    """
    try:
        scn = Scenario.model_validate(data)
    except ValidationError as exc:
        problems = _problems(exc, data)
        problems += [p for p in _formation_problems(data) if p not in problems]
        raise ScenarioError(str(source), problems) from None
    except ValueError as exc:  # raised outside pydantic's wrapping (should not happen)
        raise ScenarioError(str(source), [str(exc)]) from None
    if isinstance(source, Path):
        scn._source = source
    return scn


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a TOML scenario file.

    Parameters
    ----------
    path : str or Path
        The ``.toml`` file.

    Returns
    -------
    Scenario
        Validated; ``scenario.source`` is the resolved path.

    Raises
    ------
    ScenarioError
        Missing file, TOML syntax error (with line and column), or validation problems: one line
        per problem, naming the file and the field path.
    """
    p = Path(path)
    name = str(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(name, ["file not found"]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(name, [f"cannot read: {exc}"]) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(name, [f"TOML syntax error: {exc}"]) from None
    scn = parse_scenario(data, name)
    scn._source = p.resolve()
    return scn


def json_schema() -> dict[str, Any]:
    """JSON schema of a scenario file (as validated; ``[defaults.car]`` tables are free-form)."""
    schema = Scenario.model_json_schema(by_alias=True, mode="validation")
    schema["title"] = "formation scenario file"
    return schema
