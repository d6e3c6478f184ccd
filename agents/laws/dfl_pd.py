"""Dynamic feedback linearisation with a PD law on the flat output, no disturbance observer.

A. De Luca, G. Oriolo, M. Vendittelli, "Control of wheeled mobile robots: an experimental
overview" (in RAMSETE, LNCIS 270, Springer 2001), section on trajectory tracking by dynamic
feedback linearisation. With the speed as the compensator's state (here the car's own: v' = a)
the flat output p = (x, y) obeys p'' = M(v) u (equations.md, "Car model"), so

    a_vec = r'' + k_d (r' - v_hat) + k_p (r - y)      k_d = 2 zeta wn, k_p = wn^2
    u     = (a, w) = M(v_hat)^-1 a_vec                 eq. (18), (19)

makes the tracking error e = p - r obey e'' + k_d e' + k_p e = 0 exactly when the state is known
and v != 0 (the paper's property; ``tests/test_baselines.py`` checks it on the true state). It is
the GPI follower law with the disturbance estimate z1 replaced by the reference's acceleration
r'' (``Target``: the leader's p*''; a follower's fit p''_{k-1}) and the velocity from the plain
observer of ``agents.laws.base.EstimatingLaw`` (no disturbance states, no clutch).
M is built from v_hat raised to s_min in its heading's direction when slower (the guard).
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from agents.config import CarConfig
from agents.controller import Target
from agents.flatness import u_from_flat
from agents.laws.base import EstimatingLaw, reference_acceleration


def dfl_pd_law(yx: float, yy: float, vx: float, vy: float, rx: float, ry: float, drx: float,
               dry: float, ddrx: float, ddry: float, kp: float, kd: float
               ) -> tuple[float, float]:
    """The flat acceleration (m/s^2) a_vec = r'' + k_d (r' - v) + k_p (r - y)."""
    return (ddrx + kd * (drx - vx) + kp * (rx - yx),
            ddry + kd * (dry - vy) + kp * (ry - yy))


class DflPdLaw(EstimatingLaw):
    """DFL + PD (module docstring) for either role.

    Parameters
    ----------
    cfg : CarConfig
        ``controller.dfl_pd`` (``agents.config.DflPdOptions``) and ``s_min_mps``.
    """

    columns: ClassVar[tuple[str, ...]] = ()

    def __init__(self, cfg: CarConfig) -> None:
        o = cfg.controller.dfl_pd
        super().__init__(cfg, o.observer_wn_radps)
        self.kp = o.wn_radps * o.wn_radps
        self.kd = 2.0 * o.zeta * o.wn_radps

    def command(self, t_s: float, dt_s: float, y: np.ndarray, target: Target
                ) -> tuple[float, float]:
        """u = M(v_hat)^-1 a_vec."""
        ddx, ddy = reference_acceleration(target)
        drx, dry = (0.0, 0.0) if target.held else (target.dpx, target.dpy)
        vx, vy = self.velocity_hat
        ax, ay = dfl_pd_law(float(y[0]), float(y[1]), vx, vy, target.px, target.py, drx, dry,
                            ddx, ddy, self.kp, self.kd)
        s = max(self.speed_hat, self.s_min)
        dx, dy = self.direction
        u = u_from_flat(s * dx, s * dy, s, ax, ay)
        return float(u[0]), float(u[1])
