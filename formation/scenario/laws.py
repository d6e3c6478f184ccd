"""Finding a user law: ``"package.module:Class"`` or an entry point of ``formation.controllers``.

``[cars.controller] law`` names a built-in law (``agents.config.BUILTIN_LAWS``) or a user law.
A user law is found, in this order:

1. ``"package.module:Class"`` (a ``:`` in the name): ``package.module`` is imported (it must be
   importable in every process of the run: installed, or its directory on ``PYTHONPATH``, which
   the launcher's children inherit) and ``Class`` (a dotted attribute path) taken from it;
2. otherwise an entry point of that name in the group :data:`GROUP` (a package declares
   ``[project.entry-points."formation.controllers"] my_law = "my_pkg.laws:MyLaw"``).

The class is the law's whole contract (docs/controllers.md): it is called as
``cls(cfg, options)`` with the car's ``agents.config.CarConfig`` and its options, and returns an
``agents.controller.Controller``. Optional class attributes:

- ``Options``: a pydantic model of the law's options. ``[cars.controller.options]`` is validated
  by it (an error names the field: ``cars[1] (F1).controller.options.k_p: ...``) and the law gets
  the model instance; without ``Options`` the law takes no options and gets None.
- ``roles``: the roles the law serves (default both, ``("leader", "follower")``).

Nothing is cached across scenario files but the import itself (``sys.modules``).
"""

from __future__ import annotations

import difflib
import importlib
import importlib.metadata
import inspect
from typing import Any

from pydantic import BaseModel, ValidationError

from agents.config import BUILTIN_LAWS

GROUP = "formation.controllers"
#: The methods of ``agents.controller.Controller`` a user law's class must have.
PROTOCOL_METHODS = ("start", "advance", "control", "hold", "resync", "restart", "velocity",
                    "heading")
BOTH_ROLES = ("leader", "follower")


class LawError(ValueError):
    """A law name that names no usable law; the message says why and what would do."""


def entry_point_names() -> list[str]:
    """The names of the entry points of group ``formation.controllers`` installed now."""
    return sorted({ep.name for ep in importlib.metadata.entry_points(group=GROUP)})


def _import_class(spec: str) -> Any:
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise LawError(f"{spec!r}: a user law is written \"package.module:Class\"")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise LawError(f"{spec!r}: cannot import {module_name!r} ({exc}); the module must be "
                       "importable in every process of the run: installed, or its directory "
                       "on PYTHONPATH (docs/controllers.md)") from None
    obj: Any = module
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise LawError(f"{spec!r}: module {module_name!r} has no {attr!r}") from None
    return obj


def _entry_point(name: str) -> Any:
    found = [ep for ep in importlib.metadata.entry_points(group=GROUP) if ep.name == name]
    if not found:
        known = [*BUILTIN_LAWS, *entry_point_names()]
        close = difflib.get_close_matches(name, known, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise LawError(
            f"{name!r} is not a built-in law ({', '.join(BUILTIN_LAWS)}), nor an entry point of "
            f"group {GROUP!r} (installed: {', '.join(entry_point_names()) or 'none'}), nor "
            f"\"package.module:Class\"{hint}")
    try:
        return found[0].load()
    except Exception as exc:  # noqa: BLE001 - any failure of a third-party import is reported
        raise LawError(f"{name!r}: the entry point {found[0].value!r} of group {GROUP!r} does "
                       f"not load ({type(exc).__name__}: {exc})") from None


def resolve_law(name: str) -> type:
    """The class of user law ``name`` (module docstring); LawError saying why not."""
    obj = _import_class(name) if ":" in name else _entry_point(name)
    if not inspect.isclass(obj):
        raise LawError(f"{name!r} is a {type(obj).__name__}, not a class")
    missing = [m for m in PROTOCOL_METHODS if not callable(getattr(obj, m, None))]
    if missing:
        raise LawError(f"{name!r}: {obj.__qualname__} is not an agents.controller.Controller "
                       f"(no {', '.join(missing)}; agents.laws.base.EstimatingLaw implements "
                       "all but the command)")
    roles = law_roles(obj)
    if not roles or not set(roles) <= set(BOTH_ROLES):
        raise LawError(f"{name!r}: roles must name 'leader' and/or 'follower', got {roles!r}")
    model = options_model(obj)
    if model is not None and not (inspect.isclass(model) and issubclass(model, BaseModel)):
        raise LawError(f"{name!r}: {obj.__qualname__}.Options must be a pydantic model")
    return obj


def law_roles(cls: type) -> tuple[str, ...]:
    """The roles a user law serves (its ``roles``, default both)."""
    return tuple(getattr(cls, "roles", BOTH_ROLES))


def options_model(cls: type) -> type[BaseModel] | None:
    """The user law's own options model (its ``Options``), or None."""
    return getattr(cls, "Options", None)


def validate_options(cls: type, options: dict[str, Any] | None) -> BaseModel | None:
    """``[cars.controller.options]`` validated by the law's model; ValueError with one
    ``field: problem`` line per error (the scenario error names ``...controller.options.field``).
    """
    model = options_model(cls)
    if model is None:
        if options:
            raise ValueError(f"{', '.join(sorted(options))}: {cls.__qualname__} takes no "
                             "options (it has no Options model)")
        return None
    try:
        return model.model_validate(options or {})
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            where = ".".join(str(k) for k in err["loc"]) or "(options)"
            msg = err["msg"].removeprefix("Value error, ")
            if err["type"] not in ("missing", "extra_forbidden") and "input" in err \
                    and not isinstance(err["input"], dict | list):
                msg = f"{msg} (got {err['input']!r})"
            lines.append(f"{where}: {msg}")
        raise ValueError("\n".join(lines)) from None


__all__ = ["GROUP", "LawError", "entry_point_names", "law_roles", "options_model",
           "resolve_law", "validate_options"]
