"""Option profiles: a set of car options chosen with one line, ``profile = "robust"``.

``profile`` is a car field (``[[cars]]`` or ``[defaults.car]``, like any other). A profile's
options replace the file's values for the cars that run it (they are applied last, after
``[defaults.car]`` and the car's own table), so one line is enough even in a file that spells
out every default, as ``scenarios/paper.toml`` does; ``formation scenario resolve`` shows the
result. To change one of a profile's options, leave the profile out and write its options (the
table below) yourself.

``"paper"`` (the default): nothing changes, the paper's options.

``"robust"``: bounded at 1 cm of Gaussian position noise per axis on every measurement (the
paper pair over 20 seeds: ``tests/test_noise_profile.py``, docs/controllers.md "Noise"), at a
cost in bandwidth. The paper's defaults reverse and diverge in most seeds at that noise: the
observer's (s + 20)^5 passes the noise to the inputs and the +-50 ms fit of the delayed
reference passes the predecessor's. The profile, every option documented in docs/scenarios.md:

- the observer at (s + 10)^5 (``observer.wn_radps = p_radps = 10``, ``zeta = 1``; any
  ``poles`` of the file are dropped);
- a +-0.25 s fit window for the delayed reference (``reconstruction.half_window_s``; T = 0.5 s
  allows it), which cuts the noise of p_{k-1}(t - T) and its rate at a small bias on curves;
- M built from the unclutched velocity estimate (``follower.m_from = "unclutched"``);
- actuator limits: no reversing (``limits.v_min_mps = 0.05``), |w| <= 3 rad/s, |v'| <= 3 m/s^2.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

Profile = Literal["paper", "robust"]

PROFILES: dict[str, dict[str, dict[str, Any]]] = {
    "paper": {},
    "robust": {
        "observer": {"zeta": 1.0, "wn_radps": 10.0, "p_radps": 10.0},
        "reconstruction": {"half_window_s": 0.25},
        "follower": {"m_from": "unclutched"},
        "limits": {"v_min_mps": 0.05, "w_max_radps": 3.0, "a_max_mps2": 3.0},
    },
}


def apply_profile(car: Mapping[str, Any]) -> Mapping[str, Any]:
    """A car's table (``[defaults.car]`` merged in) with its profile's options applied; as
    given when the profile is unknown (the model reports it) or adds nothing."""
    name = car.get("profile", "paper")
    options = PROFILES.get(name) if isinstance(name, str) else None
    if not options:
        return car
    out = dict(car)
    for table, values in options.items():
        mine = out.get(table)
        merged = dict(mine) if isinstance(mine, Mapping) else {}
        if table == "observer":
            merged.pop("poles", None)  # the profile's factors replace the file's design
        merged.update(values)
        out[table] = merged
    return out


__all__ = ["PROFILES", "Profile", "apply_profile"]
