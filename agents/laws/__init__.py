"""The control laws, by name, and the one function that builds a car's law.

``[cars.controller] law`` (``agents.config.ControllerDesign.law``) names the law:

- ``"gpi"`` (default): the paper's, ``agents/laws/gpi.py`` (leader eq. (13)-(15), follower
  eq. (22)-(25));
- ``"kanayama"``: Kanayama et al. (1990), ``agents/laws/kanayama.py``;
- ``"dfl_pd"``: dynamic feedback linearisation with a PD law, De Luca, Oriolo, Vendittelli,
  ``agents/laws/dfl_pd.py``;
- ``"desai"``: the l-psi law of Desai, Ostrowski, Kumar (2001), followers only,
  ``agents/laws/desai.py``;
- anything else is a user law the scenario layer resolved (``formation/scenario/laws.py``:
  ``"package.module:Class"`` or an entry point of group ``formation.controllers``) into
  ``ControllerDesign.plugin``, built as ``cls(cfg, options)``.

Every law is an ``agents.controller.Controller``; the runtime around it is the same for all.
"""

from __future__ import annotations

from collections.abc import Callable

from agents.config import BUILTIN_LAWS, CarConfig
from agents.controller import Controller
from agents.laws.desai import DesaiLaw
from agents.laws.dfl_pd import DflPdLaw
from agents.laws.gpi import GPIFollowerLaw, GPILeaderLaw
from agents.laws.kanayama import KanayamaLaw
from linklog.column import Column

BOTH = ("leader", "follower")
#: Built-in law name -> (the roles it serves, its class for each role).
_BUILTIN: dict[str, dict[str, Callable[[CarConfig], Controller]]] = {
    "gpi": {"leader": GPILeaderLaw, "follower": GPIFollowerLaw},
    "kanayama": {"leader": KanayamaLaw, "follower": KanayamaLaw},
    "dfl_pd": {"leader": DflPdLaw, "follower": DflPdLaw},
    "desai": {"follower": DesaiLaw},
}
if tuple(_BUILTIN) != BUILTIN_LAWS:  # pragma: no cover - a coding error
    raise RuntimeError("agents.laws must build every agents.config.BUILTIN_LAWS entry")


def builtin_roles(name: str) -> tuple[str, ...]:
    """The roles built-in law ``name`` serves (KeyError for a name that is not built in)."""
    return tuple(_BUILTIN[name])


def law_class(cfg: CarConfig) -> Callable[..., Controller]:
    """The class :func:`make_law` builds for this car (its ``columns`` without building it)."""
    spec = cfg.controller
    if spec.law in _BUILTIN:
        classes = _BUILTIN[spec.law]
        if cfg.role not in classes:
            raise ValueError(f"controller.law: {spec.law!r} is a {' and '.join(classes)} law, "
                             f"{cfg.car_id!r} is a {cfg.role}")
        return classes[cfg.role]
    if spec.plugin is None or spec.plugin.name != spec.law:
        raise ValueError(
            f"controller.law: {spec.law!r} is not a built-in law ({', '.join(BUILTIN_LAWS)}); "
            "a user law is resolved by the scenario layer (formation.scenario.laws)")
    cls: Callable[..., Controller] = spec.plugin.cls
    return cls


def make_law(cfg: CarConfig) -> Controller:
    """The control law of car ``cfg`` (``cfg.controller``), ready to :meth:`start`."""
    cls = law_class(cfg)
    if cfg.controller.law in _BUILTIN:
        return cls(cfg)
    plugin = cfg.controller.plugin
    assert plugin is not None  # law_class checked it
    return cls(cfg, plugin.options)


def law_columns(cfg: CarConfig) -> tuple[str, ...]:
    """The law's own telemetry columns for car ``cfg`` (``Controller.columns``)."""
    cols = getattr(law_class(cfg), "columns", ())
    return tuple(str(c) for c in cols)


def builtin_law_schema() -> tuple[Column, ...]:
    """Every built-in law's declared own columns (their ``schema``), each name once, in the
    order of ``BUILTIN_LAWS``."""
    out: dict[str, Column] = {}
    for classes in _BUILTIN.values():
        for cls in classes.values():
            for c in getattr(cls, "schema", ()):
                if isinstance(c, Column):
                    out.setdefault(c.name, c)
    return tuple(out.values())


def law_schema(cfg: CarConfig) -> tuple[Column | str, ...]:
    """The law's own telemetry columns for car ``cfg``, each as the law declares it (its
    optional ``schema``: ``linklog.column.Column`` entries with unit, meaning and dtype) or, if
    it does not, as its bare name (stored as float64, no unit)."""
    declared = {c.name: c for c in getattr(law_class(cfg), "schema", ())
                if isinstance(c, Column)}
    return tuple(declared.get(name, name) for name in law_columns(cfg))


__all__ = ["BOTH", "builtin_law_schema", "builtin_roles", "law_class", "law_columns", "law_schema",
           "make_law"]
