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

Defaults and ranges of every car option come from their one declaration in `agents.config`,
except a car's ``seed`` (default: its index in ``[[cars]]``, so cars draw independent noise)
and ``initial`` (default for a follower: docs/equations.md's offset rule, resolved by
`Scenario.to_sim_config`).

This module is the entry point; the work is split by job: the table models
(`formation.scenario.models`), their conversion into `agents.config`
(`formation.scenario.convert`), the formation-graph checks (`formation.scenario.graph`) and the
error lines (`formation.scenario.errors`). Their public names are re-exported here.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import Field, PrivateAttr, ValidationError, model_validator

from agents import config as ac
from agents.formation_graph import FormationGraph
from bus.config import BusSettings
from bus.impairment import ImpairmentConfig
from bus.rmw_zenoh import validate_ros_name
from formation.scenario import convert as _convert
from formation.scenario.budget import duration_problem
from formation.scenario.chaos import ChaosSection
from formation.scenario.errors import ScenarioError
from formation.scenario.errors import problems as _problems
from formation.scenario.faults import (
    FaultSection,
    fault_problems,
    fault_problems_of_data,
    with_partitions,
)
from formation.scenario.graph import formation_problems as _formation_problems
from formation.scenario.models import (
    CAR_FIELDS_NOT_IN_DEFAULTS,
    CarDefaults,
    CarSection,
    CircleRef,
    ClockSection,
    ControllerSection,
    DefaultsSection,
    FigureEightRef,
    FollowerSection,
    InitialSection,
    LeaderSection,
    LimitsSection,
    LineRef,
    LinkSection,
    ObserverSection,
    PaperBlendRef,
    ReconstructionSection,
    ReferenceSection,
    Ros2Section,
    ScenarioSection,
    _Model,
)
from formation.scenario.profiles import apply_profile

__all__ = [
    "DEFAULT_SCENARIO",
    "SCENARIO_DIR",
    "ScenarioError",
    "Scenario",
    "CarDefaults",
    "CarSection",
    "CircleRef",
    "ClockSection",
    "ControllerSection",
    "DefaultsSection",
    "FigureEightRef",
    "FollowerSection",
    "InitialSection",
    "LeaderSection",
    "LimitsSection",
    "LineRef",
    "LinkSection",
    "ObserverSection",
    "PaperBlendRef",
    "ReconstructionSection",
    "ScenarioSection",
    "json_schema",
    "as_scenario",
    "load_scenario",
    "parse_scenario",
    "packaged_scenario",
]

#: The repository's scenarios/ directory (works from any working directory).
SCENARIO_DIR: Path = Path(__file__).resolve().parents[2] / "scenarios"
#: The default scenario of `formation run`: the paper's section IV.
DEFAULT_SCENARIO: Path = SCENARIO_DIR / "paper.toml"


def packaged_scenario(name: str) -> Path:
    """Path of a shipped scenario by stem (``"paper"``) or file name (``"paper.toml"``)."""
    stem = name[:-5] if name.endswith(".toml") else name
    path = SCENARIO_DIR / f"{stem}.toml"
    if not path.is_file():
        shipped = sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))
        raise ValueError(f"no shipped scenario {name!r}; shipped: {', '.join(shipped)}")
    return path



class Scenario(_Model):
    """A validated scenario file. Build with `load_scenario` or `parse_scenario`."""

    scenario: ScenarioSection
    bus: BusSettings = Field(default_factory=BusSettings)
    reference: ReferenceSection = Field(default_factory=lambda: PaperBlendRef(kind="paper_blend"))
    defaults: DefaultsSection = Field(default_factory=DefaultsSection)
    cars: list[CarSection] = Field(min_length=1)
    links: list[LinkSection] = Field(default_factory=list)
    faults: list[FaultSection] = Field(default_factory=list)  # formation/scenario/faults.py
    ros2: Ros2Section = Field(default_factory=Ros2Section)  # docs/ros2.md
    chaos: ChaosSection | None = None  # formation/scenario/chaos.py (formation chaos only)

    _source: Path | None = PrivateAttr(default=None)

    @model_validator(mode="before")
    @classmethod
    def _apply_defaults(cls, data: Any) -> Any:
        if not isinstance(data, Mapping):
            return data
        defaults = data.get("defaults")
        car_defaults = defaults.get("car") if isinstance(defaults, Mapping) else None
        cars = data.get("cars")
        if not isinstance(cars, list):
            return data
        if not isinstance(car_defaults, Mapping):  # a car's own profile still applies
            return {**data, "cars": [apply_profile(c) if isinstance(c, Mapping) else c
                                     for c in cars]}
        shared = {k: v for k, v in car_defaults.items() if k not in CAR_FIELDS_NOT_IN_DEFAULTS}
        out = dict(data)
        out["cars"] = [apply_profile(_convert.merge(shared, c)) if isinstance(c, Mapping) else c
                       for c in cars]
        return out

    @model_validator(mode="after")
    def _check_formation(self) -> Scenario:
        problems = list(_formation_problems(self))
        problems += fault_problems(self.faults, self.car_ids)
        problems += self._ros2_problems()
        s = self.scenario
        if (why := duration_problem(len(self.cars), s.duration_s, s.control_rate_hz)):
            problems.append(why)
        if problems:
            raise ValueError("\n".join(problems))
        return self

    def _ros2_problems(self) -> list[str]:
        """A ROS 2 body is restarted by nobody (the robot lives on), and its car id names ROS 2
        topics and frames."""
        out = []
        for i, c in enumerate(self.cars):
            if c.body.kind != "ros2":
                continue
            if any(f.car == c.id and f.kind == "restart" for f in self.faults):
                out.append(f"cars[{i}].body: a car with a ROS 2 body cannot be restarted "
                           f"([[faults]] kind = \"restart\")")
            out += ros2_name_problems([c.id], f"cars[{i}].id")
        return out

    def ros2_problems(self) -> list[str]:
        """Why this scenario cannot publish the ROS 2 view (its car ids are not ROS 2 names)."""
        return [p for i, c in enumerate(self.cars)
                for p in ros2_name_problems([c.id], f"cars[{i}].id")]

    @property
    def ros2_bodies(self) -> tuple[str, ...]:
        """The ids of the cars whose body is a ROS 2 robot."""
        return tuple(c.id for c in self.cars if c.body.kind == "ros2")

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

    def graph(self) -> FormationGraph:
        """The formation graph (``agents.formation_graph``)."""
        return FormationGraph.of(self.cars)

    def depth(self, car_id: str) -> int:
        """k: number of links from the leader to `car_id` (0 for the leader)."""
        self.car(car_id)
        return self.graph().depth[car_id]

    def chain_order(self) -> tuple[str, ...]:
        """Car ids so that every car comes after the car it follows (stable in file order)."""
        return self.graph().order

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
        return with_partitions(out, self.faults)  # [[faults]] kind = "partition"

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

    def car_seed(self, car_id: str) -> int:
        """The noise seed of `car_id`: its own ``seed``, else its index in [[cars]]."""
        c = self.car(car_id)
        return self.car_ids.index(car_id) if c.seed is None else c.seed

    # ---- conversion (formation.scenario.convert)
    def car_configs(self) -> dict[str, ac.CarConfig]:
        """CarConfig per car id, with initial states resolved (offset rule) in chain order."""
        return _convert.car_configs(self)

    def car_config(self, car_id: str) -> ac.CarConfig:
        """The resolved CarConfig of one car."""
        self.car(car_id)
        return self.car_configs()[car_id]

    def to_sim_config(self) -> ac.SimConfig:
        """The whole formation as `agents.config.SimConfig` (cars in file order)."""
        return _convert.sim_config(self)

    def resolved_dict(self) -> dict[str, Any]:
        """Every field resolved (defaults applied, initial states and seeds filled), JSON-able.

        The result is itself a valid scenario (``parse_scenario(resolved_dict())`` gives the same
        `to_sim_config()`); it is what the run directory's ``scenario.resolved.json`` holds.
        """
        return _convert.resolved_dict(self)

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


def ros2_name_problems(ids: list[str], where: str) -> list[str]:
    """``where: ...`` for each id that is not one ROS 2 name token (a letter, then letters,
    digits and ``_``): it names the car's topics and its ``<car>/base_link`` frame."""
    out = []
    for cid in ids:
        try:
            validate_ros_name(cid, "car id")
        except ValueError as exc:
            out.append(f"{where}: {exc} (the ROS 2 view and bodies name topics after cars)")
    return out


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
        problems = _problems(exc, data, Scenario)
        problems += [p for p in _formation_problems(data) if p not in problems]
        problems += [p for p in fault_problems_of_data(data) if p not in problems]
        problems += [p for p in _duration_problems_of_data(data) if p not in problems]
        raise ScenarioError(str(source), problems) from None
    except ValueError as exc:  # raised outside pydantic's wrapping (should not happen)
        raise ScenarioError(str(source), [str(exc)]) from None
    if isinstance(source, Path):
        scn._source = source
    return scn


def _duration_problems_of_data(data: Any) -> list[str]:
    """The memory bound of ``scenario.duration_s`` (`formation.scenario.budget`) from raw
    data, when its fields are numbers."""
    sec = data.get("scenario") if isinstance(data, Mapping) else None
    cars = data.get("cars") if isinstance(data, Mapping) else None
    if not isinstance(sec, Mapping) or not isinstance(cars, list):
        return []
    rate = sec.get("control_rate_hz", ac.TimingConfig().control_rate_hz)
    why = duration_problem(len(cars), sec.get("duration_s", 0.0), rate)
    return [why] if why else []


def as_scenario(scenario: Scenario | str | Path) -> Scenario:
    """``scenario`` itself, or the scenario file at that path (:func:`load_scenario`)."""
    return load_scenario(scenario) if isinstance(scenario, str | Path) else scenario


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
