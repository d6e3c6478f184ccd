"""Separation-bearing (l-psi) control of Desai, Ostrowski and Kumar (2001).

J. P. Desai, J. P. Ostrowski, V. Kumar, "Modeling and control of formations of nonholonomic
mobile robots", IEEE Trans. Robotics and Automation 17(6), 2001, section III. The follower j
controls the point P_j = p_j + d (cos th_j, sin th_j) a distance d ahead of its axle; with the
leader i at p_i, heading th_i, speed v_i and turn rate w_i,

    P_j - p_i = l (cos(th_i + psi), sin(th_i + psi)),     gamma = th_i + psi - th_j

and its kinematics are l' = v_j cos(gamma) - v_i cos(psi) + d w_j sin(gamma),
psi' = (v_i sin(psi) - v_j sin(gamma) + d w_j cos(gamma) - l w_i) / l. The input-output
linearising law

    rho = (alpha_1 (l_d - l) + v_i cos(psi)) / cos(gamma)
    w_j = cos(gamma) / d (alpha_2 l (psi_d - psi) - v_i sin(psi) + l w_i + rho sin(gamma))
    v_j = rho - d w_j tan(gamma)

gives l' = alpha_1 (l_d - l), psi' = alpha_2 (psi_d - psi): both converge exponentially (the
paper's property; ``tests/test_baselines.py`` checks it on the kinematic model).

Here the leader is the virtual vehicle at the follower's reconstructed reference
p_{k-1}(t - T) (``Target``: position, velocity, acceleration of the fit; the catch-up included),
with th_i, v_i, w_i from its derivatives (``agents.laws.base.reference_motion``). The default
set-point l_d = d, psi_d = 0 puts P_j at r + d (cos th_r, sin th_r): the axle then sits on the
reference with the reference's heading (th_j = th_r keeps that set-point exactly, and it is the
stable solution while v_r > 0), so the law tracks the same delayed path as the GPI follower.
Other (l_d, psi_d) hold the follower off that path (a formation shape). th_j is the heading
estimate of ``agents.laws.base.EstimatingLaw``, p_j the measured position; v_j is realised by
a = v_r' + k_v (v_j - v_hat). Guards (the law's ``s_min``): |cos(gamma)| is kept >= 0.1 and
psi is taken as psi_d for l below 1 mm. A follower law only. Columns ``l_m``, ``psi_rad``.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from agents.config import CarConfig
from agents.controller import LawOutput, Target
from agents.laws.base import EstimatingLaw, reference_motion, speed_input, wrap_angle
from linklog.column import Column

COS_GAMMA_MIN = 0.1  # the guard on the law's singularity cos(gamma) = 0
L_MIN_M = 1e-3  # below this separation the bearing has no meaning, m


def separation_bearing(xj: float, yj: float, thj: float, xi: float, yi: float, thi: float,
                       d: float) -> tuple[float, float, float]:
    """(l m, psi rad, gamma rad) of follower j's point P_j relative to leader i."""
    px, py = xj + d * math.cos(thj), yj + d * math.sin(thj)
    l = math.hypot(px - xi, py - yi)
    psi = wrap_angle(math.atan2(py - yi, px - xi) - thi)
    return l, psi, wrap_angle(thi + psi - thj)


def desai_law(l: float, psi: float, gamma: float, vi: float, wi: float, l_d: float,
              psi_d: float, a1: float, a2: float, d: float) -> tuple[float, float, bool]:
    """(v_j m/s, w_j rad/s, guarded) of the l-psi law (module docstring)."""
    cg = math.cos(gamma)
    guarded = abs(cg) < COS_GAMMA_MIN
    if guarded:
        cg = math.copysign(COS_GAMMA_MIN, cg)
    sg = math.sin(gamma)
    rho = (a1 * (l_d - l) + vi * math.cos(psi)) / cg
    w = cg / d * (a2 * l * wrap_angle(psi_d - psi) - vi * math.sin(psi) + l * wi + rho * sg)
    return rho - d * w * sg / cg, w, guarded


class DesaiLaw(EstimatingLaw):
    """The l-psi law (module docstring): a follower on its delayed reference.

    Parameters
    ----------
    cfg : CarConfig
        role "follower"; ``controller.desai`` (``agents.config.DesaiOptions``).
    """

    columns: ClassVar[tuple[str, ...]] = ("l_m", "psi_rad")
    schema: ClassVar[tuple[Column, ...]] = (
        Column("l_m", "m", "Desai law: the separation l of the follower's point from the "
               "virtual leader"),
        Column("psi_rad", "rad", "Desai law: the bearing psi of that separation"),
    )
    roles = ("follower",)

    def __init__(self, cfg: CarConfig) -> None:
        if cfg.role != "follower":
            raise ValueError(f"controller.law: 'desai' is a follower law, {cfg.car_id!r} is a "
                             f"{cfg.role}")
        o = cfg.controller.desai
        super().__init__(cfg, o.observer_wn_radps)
        self.d = o.d_m
        self.l_d = o.d_m if o.l_d_m is None else o.l_d_m
        self.psi_d = o.psi_d_rad
        self.a1, self.a2 = o.alpha_l_per_s, o.alpha_psi_per_s
        self.kv = o.speed_gain_per_s
        self._guarded = False

    def command(self, t_s: float, dt_s: float, y: np.ndarray, target: Target
                ) -> tuple[float, float]:
        """(a, w) from l, psi relative to the virtual leader on the reference."""
        thr, vr, wr, dvr = reference_motion(target, self.direction)
        thj = math.atan2(self.direction[1], self.direction[0])
        l, psi, gamma = separation_bearing(float(y[0]), float(y[1]), thj, target.px,
                                           target.py, thr, self.d)
        if l < L_MIN_M:
            psi, gamma = self.psi_d, wrap_angle(thr + self.psi_d - thj)
        v, w, self._guarded = desai_law(l, psi, gamma, vr, wr, self.l_d, self.psi_d, self.a1,
                                        self.a2, self.d)
        self._guarded = self._guarded or l < L_MIN_M
        self.extra = (l, psi)
        return speed_input(v, dvr, self.speed_hat, self.kv), w

    def control(self, t_s: float, dt_s: float, y: np.ndarray, target: Target) -> LawOutput:
        """The base's, with the law's own singularity guards flagged as ``s_min``."""
        out = super().control(t_s, dt_s, y, target)
        out.guard_s_min = out.guard_s_min or self._guarded
        return out
