"""Kanayama et al. (1990): tracking the reference posture through the error posture.

Y. Kanayama, Y. Kimura, F. Miyazaki, T. Noguchi, "A stable tracking control method for an
autonomous mobile robot", IEEE ICRA 1990. The reference is a posture (x_r, y_r, theta_r) moving
with (v_r, w_r); here the tick's ``Target`` (the leader's p*(t), a follower's reconstructed
p_{k-1}(t - T)) gives theta_r, v_r and w_r from its velocity and acceleration
(``agents.laws.base.reference_motion``: the fit's derivatives for a follower). The error posture
in the car's frame and the law:

    x_e = cos(th) (x_r - x) + sin(th) (y_r - y)
    y_e = -sin(th) (x_r - x) + cos(th) (y_r - y),      th_e = th_r - th
    v   = v_r cos(th_e) + K_x x_e
    w   = w_r + v_r (K_y y_e + K_th sin(th_e))

With V = (x_e^2 + y_e^2) / 2 + (1 - cos(th_e)) / K_y the kinematic closed loop (x' = v cos th,
y' = v sin th, th' = w) gives V' = -K_x x_e^2 - v_r K_th sin^2(th_e) / K_y <= 0 for a feasible
reference (one a unicycle can drive, v_r >= 0): the paper's Lyapunov argument
(``tests/test_baselines.py`` checks it).

This car has a dynamic extension (inputs a = v', w): v is realised by
a = v_r' + k_v (v - v_hat) (``agents.laws.base.speed_input``). (x, y) is the measured position,
th and v_hat the estimates of ``agents.laws.base.EstimatingLaw``. Columns: the error posture
``xe_m, ye_m, thetae_rad`` and ``lyapunov_m2`` = V.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from agents.config import CarConfig
from agents.controller import Target
from agents.laws.base import EstimatingLaw, reference_motion, speed_input, wrap_angle
from linklog.column import Column


def error_posture(x: float, y: float, th: float, xr: float, yr: float, thr: float
                  ) -> tuple[float, float, float]:
    """(x_e m, y_e m, th_e rad): the reference posture in the car's frame, th_e in [-pi, pi)."""
    c, s = math.cos(th), math.sin(th)
    dx, dy = xr - x, yr - y
    return c * dx + s * dy, -s * dx + c * dy, wrap_angle(thr - th)


def kanayama_law(xe: float, ye: float, the: float, vr: float, wr: float, kx: float,
                 ky: float, kth: float) -> tuple[float, float]:
    """(v m/s, w rad/s) of Kanayama's law from the error posture and the reference's v_r, w_r."""
    return vr * math.cos(the) + kx * xe, wr + vr * (ky * ye + kth * math.sin(the))


def lyapunov(xe: float, ye: float, the: float, ky: float) -> float:
    """V = (x_e^2 + y_e^2) / 2 + (1 - cos th_e) / K_y, m^2."""
    return 0.5 * (xe * xe + ye * ye) + (1.0 - math.cos(the)) / ky


class KanayamaLaw(EstimatingLaw):
    """Kanayama's tracking law (module docstring) for either role.

    Parameters
    ----------
    cfg : CarConfig
        ``controller.kanayama`` (``agents.config.KanayamaOptions``) and ``s_min_mps``.
    """

    columns: ClassVar[tuple[str, ...]] = ("xe_m", "ye_m", "thetae_rad", "lyapunov_m2")
    schema: ClassVar[tuple[Column, ...]] = (
        Column("xe_m", "m", "Kanayama law: the error posture, along the car's heading"),
        Column("ye_m", "m", "Kanayama law: the error posture, across the car's heading"),
        Column("thetae_rad", "rad", "Kanayama law: the error posture, heading"),
        Column("lyapunov_m2", "m^2", "Kanayama law: the Lyapunov function V of the error"),
    )

    def __init__(self, cfg: CarConfig) -> None:
        o = cfg.controller.kanayama
        super().__init__(cfg, o.observer_wn_radps)
        self.kx, self.ky, self.kth = o.k_x_per_s, o.k_y_per_m2, o.k_theta_per_m
        self.kv = o.speed_gain_per_s

    def command(self, t_s: float, dt_s: float, y: np.ndarray, target: Target
                ) -> tuple[float, float]:
        """(a, w): the law on the measured position and the estimated heading."""
        thr, vr, wr, dvr = reference_motion(target, self.direction)
        th = math.atan2(self.direction[1], self.direction[0])
        xe, ye, the = error_posture(float(y[0]), float(y[1]), th, target.px, target.py, thr)
        v, w = kanayama_law(xe, ye, the, vr, wr, self.kx, self.ky, self.kth)
        self.extra = (xe, ye, the, lyapunov(xe, ye, the, self.ky))
        return speed_input(v, dvr, self.speed_hat, self.kv), w
