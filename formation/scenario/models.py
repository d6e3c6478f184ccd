"""The pydantic models of a scenario file, one per table (see `formation.scenario.document`).

Every car option is declared once, in `agents.config` (:func:`agents.config.option`: default,
range, unit, doc). The models of the car tables and ``[defaults.car]`` are derived from those
declarations here (:func:`section_model`), so a scenario file is checked against exactly the
ranges a car checks when it is built. Only the table structure, the identity fields (id, role,
follows, seed), the observer's ``poles`` and the cross-field checks are written here.
"""

from __future__ import annotations

import re
from dataclasses import MISSING, fields
from typing import Annotated, Any, ClassVar, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationInfo,
    create_model,
    field_validator,
    model_validator,
)

from agents import config as ac
from agents.gains import observer_poles  # the same check the controller applies
from agents.laws import builtin_roles  # the roles each built-in law serves
from agents.plant import check_initial_speed  # the check the car's plant applies
from agents.references import (
    POSITIVE_PARAMETERS,
    make_reference,  # the same checks the run applies
    reference_parameters,
)
from bus.impairment import ImpairmentConfig
from bus.rmw_zenoh import fully_qualified, validate_ros_name
from formation.scenario.laws import LawError, law_roles, resolve_law, validate_options
from formation.scenario.profiles import Profile

_ID_RE = re.compile(r"^[A-Za-z0-9_-]+$")
_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


def _matching(v: str, what: str, pattern: re.Pattern[str]) -> str:
    """``v`` when it matches ``pattern`` (anchored), else ValueError naming ``what``."""
    if not pattern.match(v):
        raise ValueError(f"{what} {v!r} must match {pattern.pattern[1:-1]}")
    return v

PosFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]


class _Model(BaseModel):
    """Base of every section: unknown fields are errors; no str -> number coercion."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, populate_by_name=True)


# --------------------------------------------------------------------------- derivation
def option_annotation(spec: ac.OptionSpec) -> Any:
    """The pydantic annotation of a declared option (its type and bounds; floats finite)."""
    base = spec.base
    inner: Any
    if base is float:
        inner = Annotated[float, Field(allow_inf_nan=False, **spec.bounds)]  # type: ignore[call-overload]  # bounds: ge/gt/le/lt only
    elif base is int:
        inner = Annotated[int, Field(**spec.bounds)]  # type: ignore[call-overload]  # ge/gt/le/lt
    else:  # a Literal or bool: no bounds
        inner = base
    return inner | None if spec.optional else inner


def option_field(spec: ac.OptionSpec, *, optional: bool = False) -> tuple[Any, Any]:
    """(annotation, FieldInfo) of a declared option; ``optional``: every value may be absent."""
    ann = option_annotation(spec)
    if optional:
        return ann | None, Field(default=None, description=spec.description)
    if spec.default is MISSING:
        return ann, Field(description=spec.description)
    return ann, Field(default=spec.default, description=spec.description)


class _Section(_Model):
    """A table derived from an `agents.config` dataclass; `to_config` builds that dataclass."""

    config_class: ClassVar[type]

    def to_config(self) -> Any:
        """The `agents.config` dataclass of this table (its declared options)."""
        opts = ac.options_of(self.config_class)
        return self.config_class(**{name: getattr(self, name) for name in opts})


def section_model(cls: type) -> type[_Section]:
    """A base model with one field per declared option of dataclass ``cls``, in order."""
    specs = ac.options_of(cls)
    model = create_model(  # type: ignore[call-overload]  # field definitions built at run time
        f"_{cls.__name__}Fields",
        __base__=_Section,
        **{name: option_field(spec) for name, spec in specs.items()},
    )
    model.config_class = cls
    return model


# --------------------------------------------------------------------------- [scenario]
# a base made by create_model:
class ScenarioSection(section_model(ac.TimingConfig)):  # type: ignore[misc]
    """Run-wide settings: duration, master seed, rates (Hz), plant integration."""

    name: str = Field(description="run name, [A-Za-z0-9_.-]+ (used in the run directory name)")
    description: str = ""
    seed: Annotated[int, Field(ge=0)] = 0
    clock: Literal["real", "virtual"] = Field(
        default="real",
        description="run clock of a distributed run (formation/process/virtual_clock.py)",
    )

    _check_name = field_validator("name")(lambda v: _matching(v, "name", _NAME_RE))

    @model_validator(mode="after")
    def _check_rates(self) -> ScenarioSection:
        ac.check_rates(self.publish_rate_hz, self.control_rate_hz)  # the car's own rule
        return self


# --------------------------------------------------------------------------- [reference]
class _RefBase(_Model):
    def params(self) -> tuple[tuple[str, float], ...]:
        """(name, value) pairs of `agents.config.ReferenceConfig.params`, in declared order."""
        return tuple(
            (name, float(getattr(self, name))) for name in type(self).model_fields if name != "kind"
        )


class _CheckedRef(_RefBase):
    @model_validator(mode="after")
    def _check_buildable(self) -> _CheckedRef:
        # params: the validated reference fields:
        make_reference(ac.ReferenceConfig(kind=self.kind, params=self.params()))  # type: ignore[attr-defined]
        return self


def _ref_model(kind: str) -> type[_CheckedRef]:
    """The fields of a [reference] kind, from `agents.references` (its one declaration)."""

    fields: dict[str, Any] = {"kind": (Literal[kind], ...)}
    for name, default in reference_parameters(kind).items():
        fields[name] = (PosFloat if name in POSITIVE_PARAMETERS else FiniteFloat, default)
    return create_model(f"_{kind}Fields", __base__=_CheckedRef, **fields)


class PaperBlendRef(_ref_model("paper_blend")):  # type: ignore[misc]  # a base made by create_model
    """The paper's section IV: x* = a(t) cos(w t), y* = b(t) sin(w t); a, b blend from
    (a_start_m, b_start_m) to (a_end_m, b_end_m) over [blend_start_s, blend_end_s]."""


class CircleRef(_ref_model("circle")):  # type: ignore[misc]  # a base made by create_model
    """p*(t) = center + radius (cos(w t + phase), sin(w t + phase)); w > 0 counter-clockwise."""


# a base made by create_model:
class FigureEightRef(_ref_model("figure_eight")):  # type: ignore[misc]
    """Lemniscate of Gerono: p*(t) = center + (A sin q, (B / 2) sin 2q), q = w t + phase."""


class LineRef(_ref_model("line")):  # type: ignore[misc]  # a base made by create_model
    """Straight line at constant velocity: p*(t) = (x0, y0) + (vx, vy) t."""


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


# a base made by create_model:
class ObserverSection(section_model(ac.ObserverDesign)):  # type: ignore[misc]
    """GPI observer design, eq. (7), (27): either ``poles`` or (zeta, wn_radps, p_radps).

    ``poles``: rad/s, n + p = 2 + disturbance_order of them, each a real number or [re, im]
    (complex poles in conjugate pairs, all in the open left half plane).
    """

    poles: list[Any] | None = None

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

        observer_poles(self.to_config())
        return self

    def to_config(self) -> ac.ObserverDesign:
        """The `agents.config.ObserverDesign` (with the poles as a tuple)."""
        poles = None if self.poles is None else tuple(self.poles)
        return ac.ObserverDesign(
            **{name: getattr(self, name) for name in ac.options_of(ac.ObserverDesign)},
            poles=poles,
        )


# a base made by create_model:
class KanayamaSection(section_model(ac.KanayamaOptions)):  # type: ignore[misc]
    """The options of ``law = "kanayama"`` (Kanayama et al. 1990, ``agents/laws/kanayama.py``)."""


# a base made by create_model:
class DflPdSection(section_model(ac.DflPdOptions)):  # type: ignore[misc]
    """The options of ``law = "dfl_pd"`` (dynamic feedback linearisation + PD, De Luca, Oriolo,
    Vendittelli; ``agents/laws/dfl_pd.py``)."""


# a base made by create_model:
class DesaiSection(section_model(ac.DesaiOptions)):  # type: ignore[misc]
    """The options of ``law = "desai"`` (the l-psi law of Desai, Ostrowski, Kumar 2001, followers
    only; ``agents/laws/desai.py``)."""


#: The option table of each built-in baseline, by its law name (``[cars.controller.<name>]``).
LAW_SECTIONS: dict[str, type[_Section]] = {
    "kanayama": KanayamaSection,
    "dfl_pd": DflPdSection,
    "desai": DesaiSection,
}


# a base made by create_model:
class ControllerSection(section_model(ac.ControllerDesign)):  # type: ignore[misc]
    """The car's control law (``law``, docs/controllers.md) and its options.

    ``law``: a built-in law (``gpi``, the paper's and the default; ``kanayama``, ``dfl_pd``,
    ``desai``), ``"package.module:Class"`` or the name of an entry point of group
    ``formation.controllers`` (``formation/scenario/laws.py``). The gains at the top are the
    GPI law's: s^2 + 2 zeta_c wn_c s + wn_c^2, k1 = 2 zeta_c wn_c, k0 = wn_c^2. Every other
    built-in law has its own table, named after it (``[cars.controller.kanayama]``, ...); a user
    law's options are ``[cars.controller.options]``, validated by the law's own ``Options``
    model. A car reads only the table of the law it runs: the tables of the other built-in laws
    are checked all the same and left unused, and ``options`` is left unused by a car running a
    built-in law. So ``[defaults.car.controller]`` can hold the options of several laws and one
    car changes law with one line, ``law = "kanayama"``.
    """

    kanayama: KanayamaSection = Field(default_factory=KanayamaSection)
    dfl_pd: DflPdSection = Field(default_factory=DflPdSection)
    desai: DesaiSection = Field(default_factory=DesaiSection)
    options: dict[str, Any] | None = Field(
        default=None, description="a user law's options, validated by its Options model")

    _plugin: ac.PluginLaw | None = PrivateAttr(default=None)

    @field_validator("law")
    @classmethod
    def _check_law(cls, v: str) -> str:
        if v not in ac.BUILTIN_LAWS:
            try:
                resolve_law(v)
            except LawError as exc:
                raise ValueError(str(exc)) from None
        return v

    @field_validator("options")
    @classmethod
    def _check_options(cls, v: dict[str, Any] | None, info: ValidationInfo
                       ) -> dict[str, Any] | None:
        law = info.data.get("law")
        if law is None or law in ac.BUILTIN_LAWS:
            return v  # a law that failed its check, or a built-in one: options unused
        model = validate_options(resolve_law(law), v)
        return None if model is None else model.model_dump(mode="json")

    @model_validator(mode="after")
    def _build_plugin(self) -> ControllerSection:
        if self.law not in ac.BUILTIN_LAWS:
            cls = resolve_law(self.law)
            self._plugin = ac.PluginLaw(self.law, cls, validate_options(cls, self.options))
        return self

    def roles(self) -> tuple[str, ...]:
        """The roles the law serves."""
        if self.law in ac.BUILTIN_LAWS:
            return builtin_roles(self.law)
        return law_roles(resolve_law(self.law))

    def to_config(self) -> ac.ControllerDesign:
        """The `agents.config.ControllerDesign`: the law, the GPI gains, every built-in law's
        table and a user law's class and options (``plugin``)."""
        return ac.ControllerDesign(
            **{name: getattr(self, name) for name in ac.options_of(ac.ControllerDesign)},
            **{name: getattr(self, name).to_config() for name in LAW_SECTIONS},
            plugin=self._plugin,
        )


# a base made by create_model:
class LeaderSection(section_model(ac.LeaderOptions)):  # type: ignore[misc]
    """Interpretation choices of the leader law, eq. (13)-(15)."""


# a base made by create_model:
class FollowerSection(section_model(ac.FollowerOptions)):  # type: ignore[misc]
    """Interpretation choices of the follower law, eq. (22)-(25), (28)-(29)."""


# a base made by create_model:
class ReconstructionSection(section_model(ac.ReconstructionOptions)):  # type: ignore[misc]
    """Delayed-reference reconstruction: local least-squares fit around t - T."""


# a base made by create_model:
class InitialSection(section_model(ac.InitialState)):  # type: ignore[misc]
    """State (x, y, theta, v) at t = 0, the end of the car's straight pre-roll."""


# a base made by create_model:
class LimitsSection(section_model(ac.ActuatorLimits)):  # type: ignore[misc]
    """Actuator and speed limits (absent = unlimited)."""

    @model_validator(mode="after")
    def _check_range(self) -> LimitsSection:
        try:
            self.to_config()  # v_min_mps < v_max_mps: the check ActuatorLimits applies
        except ValueError as exc:
            why = str(exc).removeprefix("ActuatorLimits.v_min_mps ")
            raise ValueError(f"v_min_mps: {why}") from None
        return self


# a base made by create_model:
class DivergenceSection(section_model(ac.DivergenceOptions)):  # type: ignore[misc]
    """The envelope of a plausible car; outside it the car is declared diverged and brought to
    rest (``agents.config.DivergenceOptions``)."""


class ClockSection(_Model):
    """The car's run clock relative to the shared epoch (to study unsynchronised clocks).

    The car reads t_car = (1 + drift_ppm 1e-6) t + offset_s (see `bus.clock.RunClock`).
    """

    offset_s: Annotated[float, Field(ge=-60.0, le=60.0)] = 0.0
    drift_ppm: Annotated[float, Field(ge=-1e4, le=1e4)] = 0.0


class BodySection(_Model):
    """What moves the car: its own simulated plant (``kind = "sim"``, the default), or a ROS 2
    robot (``kind = "ros2"``) driven through rmw_zenoh (docs/ros2.md). A ROS 2 body runs no
    integrator: each tick the car sends ``cmd_vel`` (``geometry_msgs/msg/Twist``: v from the
    commanded acceleration, w) and takes the robot's ``odom`` (``nav_msgs/msg/Odometry``, stamped
    on arrival) as its measured position. It needs ``[cars.limits] v_max_mps``."""

    kind: Literal["sim", "ros2"] = Field(default="sim", description="the car's body")
    namespace: str = Field(default="", description="the robot's ROS 2 namespace (\"\": none)")
    cmd_vel: str = Field(default="cmd_vel", description="the robot's Twist topic (relative to "
                         "the namespace unless it starts with /)")
    odom: str = Field(default="odom", description="the robot's Odometry topic (relative to the "
                      "namespace unless it starts with /)")

    @model_validator(mode="after")
    def _check_names(self) -> BodySection:
        fully_qualified(self.namespace, self.cmd_vel)
        fully_qualified(self.namespace, self.odom)
        return self


#: The model of each car sub-table, by CarConfig field (plus the scenario-only [cars.clock]).
CAR_SECTIONS: dict[str, type[_Model]] = {
    "observer": ObserverSection,
    "controller": ControllerSection,
    "leader": LeaderSection,
    "follower": FollowerSection,
    "reconstruction": ReconstructionSection,
    "limits": LimitsSection,
    "divergence": DivergenceSection,
    "clock": ClockSection,
    "body": BodySection,
}
if set(CAR_SECTIONS) - {"clock", "body"} != set(ac.CAR_TABLES):  # pragma: no cover - a coding error
    raise RuntimeError("CAR_SECTIONS must name every agents.config.CAR_TABLES entry")

#: CarSection fields that [defaults.car] cannot set (they identify one car).
CAR_FIELDS_NOT_IN_DEFAULTS = frozenset({"id", "role", "follows", "initial", "seed", "body"})


def _shared_car_fields(optional: bool) -> dict[str, tuple[Any, Any]]:
    """The car fields [defaults.car] may set, in CarConfig order: options and sub-tables."""
    specs = ac.options_of(ac.CarConfig)
    out: dict[str, tuple[Any, Any]] = {}
    for f in fields(ac.CarConfig):
        if f.name in specs:
            out[f.name] = option_field(specs[f.name], optional=optional)
        elif f.name in CAR_SECTIONS:
            section = CAR_SECTIONS[f.name]
            out[f.name] = ((section | None, None) if optional
                           else (section, Field(default_factory=section)))
    out["profile"] = ((Profile | None, None) if optional else (Profile, Field(
        default="paper", description="a set of options chosen with one line: \"paper\" (none) "
        "or \"robust\" (bounded at 1 cm of position noise; formation/scenario/profiles.py)")))
    out["clock"] = ((ClockSection | None, None) if optional
                    else (ClockSection, Field(default_factory=ClockSection)))
    return out


class CarSection(create_model(  # type: ignore[misc]  # a base made by create_model
    "_CarFields",
    __base__=_Model,
    id=(str, Field(description="car id, [A-Za-z0-9_-]+, unique")),
    role=(Literal["leader", "follower"], ...),
    follows=(str | None, Field(default=None, description="predecessor's id (followers only)")),
    **_shared_car_fields(optional=False),
    initial=(InitialSection | None, Field(
        default=None, description="absent for a follower: docs/equations.md's offset rule")),
    seed=(Annotated[int, Field(ge=0)] | None, Field(
        default=None, description="noise seed (default: the car's index in [[cars]])")),
    body=(BodySection, Field(default_factory=BodySection)),
)):
    """One [[cars]] entry (after [defaults.car] has been merged in)."""

    _check_id = field_validator("id")(lambda v: _matching(v, "id", _ID_RE))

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
        ac.check_role_options(self.role, self.observer.to_config(), self.follower.to_config())
        if self.body.kind == "ros2" and self.limits.v_max_mps is None:
            raise ValueError("limits: a ROS 2 body needs [cars.limits] v_max_mps (the speed "
                             "command never exceeds it)")
        law, roles = self.controller.law, self.controller.roles()
        if self.role not in roles:
            fit = [n for n in ac.BUILTIN_LAWS if self.role in builtin_roles(n)]
            raise ValueError(f"controller.law: {law!r} is a {' and '.join(roles)} law; a "
                             f"{self.role} runs one of {', '.join(fit)} or a user law")
        if self.initial is not None:

            try:
                check_initial_speed(self.initial.to_config(), self.limits.to_config())
            except ValueError as exc:
                raise ValueError(f"initial: {exc}") from None
        return self


class CarDefaults(create_model(  # type: ignore[misc]  # a base made by create_model
    "_CarDefaultFields", __base__=_Model, **_shared_car_fields(optional=True)
)):
    """[defaults.car]: the car fields shared by every car (applied before each car's table).

    Validated on its own so a bad value is reported once, at ``defaults.car.<field>``.
    """


class DefaultsSection(_Model):
    """[defaults]: only ``car`` for now."""

    car: CarDefaults = Field(default_factory=CarDefaults)


# --------------------------------------------------------------------------- [ros2]
class Ros2Section(_Model):
    """The ROS 2 view of a run (docs/ros2.md): while it lasts, every car publishes its pose
    (``geometry_msgs/msg/PoseStamped``), odometry (``nav_msgs/msg/Odometry``) and transform
    (``/tf``), the leader its planned path (``nav_msgs/msg/Path``), through rmw_zenoh's format.
    ``domain_id`` is also the domain of every ROS 2 body. ``formation run --ros2`` turns it on."""

    enabled: bool = Field(default=False, description="publish the ROS 2 view")
    domain_id: Annotated[int, Field(ge=0, le=232)] = Field(
        default=0, description="ROS_DOMAIN_ID of the view and of every ROS 2 body")
    namespace: str = Field(default="formation", description="namespace of the cars' topics "
                           "(/<namespace>/<car>/pose ...; \"\": none)")

    @field_validator("namespace")
    @classmethod
    def _check_namespace(cls, v: str) -> str:
        return validate_ros_name(v, "namespace") if v.strip("/") else ""


# --------------------------------------------------------------------------- [[links]]
class LinkSection(_Model):
    """One [[links]] entry: receive-side impairment of the samples ``from`` -> ``to``."""

    from_: str = Field(alias="from", description="the predecessor's id (publisher)")
    to: str = Field(description="the follower's id (receiver)")
    impairment: ImpairmentConfig = Field(default_factory=ImpairmentConfig)
    seed: Annotated[int, Field(ge=0)] | None = Field(
        default=None, description="impairment seed (default: derived from [scenario] seed)"
    )
