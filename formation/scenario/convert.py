"""Conversion of a validated scenario into `agents.config` dataclasses and back to a dict.

The car tables are converted generically (each derived section builds its own dataclass, see
`formation.scenario.models`); what is resolved here is what a file may leave out: a follower's
initial state (docs/equations.md's offset rule, in chain order) and a car's noise seed.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel

from agents import config as ac
from agents.plant import check_initial_speed
from formation.scenario.models import CarSection

if TYPE_CHECKING:
    from formation.scenario.document import Scenario


def merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """Deep merge: tables merge key by key; any other value in `over` replaces `base`'s."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = merge(out[k], v)
        else:
            out[k] = v
    return out


def car_config(c: CarSection, initial: ac.InitialState, seed: int) -> ac.CarConfig:
    """The `agents.config.CarConfig` of one car section, with its resolved initial state."""
    options = {name: getattr(c, name) for name in ac.options_of(ac.CarConfig)}
    tables = {name: getattr(c, name).to_config() for name in ac.CAR_TABLES}
    return ac.CarConfig(car_id=c.id, role=c.role, follows=c.follows, initial=initial, seed=seed,
                        **options, **tables)


def car_configs(scn: Scenario) -> dict[str, ac.CarConfig]:
    """CarConfig per car id (file order), initial states resolved (offset rule,
    ``agents.formation_graph``) in chain order."""
    graph = scn.graph()
    initials = graph.resolve_initials(
        {c.id: None if c.initial is None else c.initial.to_config() for c in scn.cars},
        {c.id: c.delay_s for c in scn.cars},
    )
    resolved: dict[str, ac.CarConfig] = {}
    for car_id in graph.order:
        c = scn.car(car_id)
        initial = initials[car_id]
        if c.initial is None:
            try:
                check_initial_speed(initial, c.limits.to_config())
            except ValueError as exc:
                raise ValueError(f"cars: {c.id}: offset-rule {exc}") from None
        resolved[car_id] = car_config(c, initial, scn.car_seed(car_id))
    return {i: resolved[i] for i in scn.car_ids}


def sim_config(scn: Scenario) -> ac.SimConfig:
    """The whole formation as `agents.config.SimConfig` (cars in file order)."""
    return ac.SimConfig(
        cars=tuple(car_configs(scn).values()),
        reference=ac.ReferenceConfig(kind=scn.reference.kind, params=scn.reference.params()),
        timing=scn.scenario.to_config(),
        seed=scn.scenario.seed,
    )


def _dump(model: Any) -> Any:
    if isinstance(model, BaseModel):
        return model.model_dump(mode="json", by_alias=True)
    if dataclasses.is_dataclass(model) and not isinstance(model, type):
        return dataclasses.asdict(model)
    return model


def resolved_dict(scn: Scenario) -> dict[str, Any]:
    """Every field resolved (defaults applied, initial states and seeds filled), JSON-able.

    The result is itself a valid scenario (``parse_scenario(resolved_dict())`` gives the same
    `to_sim_config()`); it is what the run directory's ``scenario.resolved.json`` holds.
    """
    cfgs = car_configs(scn)
    cars = []
    for c in scn.cars:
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
    seeds = scn.link_seeds()
    out = {
        "scenario": scn.scenario.model_dump(mode="json"),
        "bus": scn.bus.model_dump(mode="json"),
        "reference": scn.reference.model_dump(mode="json"),
        "ros2": scn.ros2.model_dump(mode="json"),
        "cars": cars,
        "links": [
            {"from": src, "to": dst, "impairment": _dump(imp), "seed": seeds[(src, dst)]}
            for (src, dst), imp in scn.link_impairments().items()
        ],
    }
    return json.loads(json.dumps(out, allow_nan=False))

