"""The leader's reference trajectories p*(t) with exact first and second derivatives.

Paper section IV (``PaperBlend``): x* = a(t) cos(w t), y* = b(t) sin(w t), w = 0.5 rad/s,
a: 2 -> 4 m, b: 1 -> 4 m, blended over [15, 20] s with
phi(tau) = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7, tau = (t - t0) / (t1 - t0) (zero first
three derivatives at both ends). Also ``Circle``, ``FigureEight`` (lemniscate of Gerono) and
``StraightLine``. :func:`make_reference` builds one from a ``ReferenceConfig``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from agents.config import ReferenceConfig


@dataclass(frozen=True, slots=True)
class RefPoint:
    """A reference sample: p (m), dp (m/s), ddp (m/s^2), each shape (2,)."""

    p: np.ndarray
    dp: np.ndarray
    ddp: np.ndarray


class Reference(Protocol):
    """A trajectory p*(t) with exact derivatives up to the second."""

    def evaluate(self, t_s: float) -> RefPoint:
        """p*(t), p*'(t), p*''(t) at time t (s)."""
        ...


def _finite(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return v


def _positive(name: str, value: float) -> float:
    v = _finite(name, value)
    if v <= 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return v


def _rate_center_phase(
    omega_radps: float, center: tuple[float, float], phase_rad: float
) -> tuple[float, np.ndarray, float]:
    """Validated (omega rad/s, non-zero; center (2,) m; phase rad) of a periodic reference."""
    omega = _finite("omega_radps", omega_radps)
    if omega == 0.0:
        raise ValueError("omega_radps must be non-zero")
    c = np.array([_finite("center_x_m", center[0]), _finite("center_y_m", center[1])])
    return omega, c, _finite("phase_rad", phase_rad)


def blend_phi(tau: float) -> tuple[float, float, float]:
    """phi(tau) = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7 and its two derivatives.

    tau is clamped to [0, 1] (phi = 0 before, 1 after, derivatives 0 outside).
    """
    if tau <= 0.0:
        return 0.0, 0.0, 0.0
    if tau >= 1.0:
        return 1.0, 0.0, 0.0
    t2 = tau * tau
    t3 = t2 * tau
    t4 = t3 * tau
    phi = t4 * (35.0 - 84.0 * tau + 70.0 * t2 - 20.0 * t3)
    dphi = t3 * (140.0 - 420.0 * tau + 420.0 * t2 - 140.0 * t3)
    ddphi = t2 * (420.0 - 1680.0 * tau + 2100.0 * t2 - 840.0 * t3)
    return phi, dphi, ddphi


#: The parameters of each reference kind with their defaults (SI units): their one declaration
#: (the classes' defaults and the scenario's [reference] models are read from here).
_DEFAULTS: dict[str, dict[str, float]] = {
    "paper_blend": {
        "omega_radps": 0.5, "a_start_m": 2.0, "b_start_m": 1.0, "a_end_m": 4.0,
        "b_end_m": 4.0, "blend_start_s": 15.0, "blend_end_s": 20.0,
    },
    "circle": {
        "radius_m": 4.0, "omega_radps": 0.5, "center_x_m": 0.0, "center_y_m": 0.0,
        "phase_rad": 0.0,
    },
    "figure_eight": {
        "amplitude_x_m": 4.0, "amplitude_y_m": 4.0, "omega_radps": 0.25, "center_x_m": 0.0,
        "center_y_m": 0.0, "phase_rad": 0.0,
    },
    "line": {"x0_m": 0.0, "y0_m": 0.0, "vx_mps": 0.5, "vy_mps": 0.0},
}
#: The parameters that must be > 0 (the others need only be finite).
POSITIVE_PARAMETERS = frozenset(
    {"a_start_m", "b_start_m", "a_end_m", "b_end_m", "radius_m", "amplitude_x_m", "amplitude_y_m"}
)


class PaperBlend:
    """Paper section IV: x* = a(t) cos(w t), y* = b(t) sin(w t), ellipse blending to a circle.

    a(t) = a_start + (a_end - a_start) phi(tau), b(t) likewise, tau = (t - t0) / (t1 - t0).

    Parameters
    ----------
    omega_radps : float
        w, rad/s (0.5; counter-clockwise when > 0).
    a_start_m, b_start_m, a_end_m, b_end_m : float
        Semi-axes before and after the blend, m (2, 1, 4, 4).
    blend_start_s, blend_end_s : float
        Blend interval [t0, t1], s (15, 20).
    """

    def __init__(
        self,
        omega_radps: float = _DEFAULTS["paper_blend"]["omega_radps"],
        a_start_m: float = _DEFAULTS["paper_blend"]["a_start_m"],
        b_start_m: float = _DEFAULTS["paper_blend"]["b_start_m"],
        a_end_m: float = _DEFAULTS["paper_blend"]["a_end_m"],
        b_end_m: float = _DEFAULTS["paper_blend"]["b_end_m"],
        blend_start_s: float = _DEFAULTS["paper_blend"]["blend_start_s"],
        blend_end_s: float = _DEFAULTS["paper_blend"]["blend_end_s"],
    ) -> None:
        self.omega = _finite("omega_radps", omega_radps)
        self.a0 = _positive("a_start_m", a_start_m)
        self.b0 = _positive("b_start_m", b_start_m)
        self.a1 = _positive("a_end_m", a_end_m)
        self.b1 = _positive("b_end_m", b_end_m)
        self.t0 = _finite("blend_start_s", blend_start_s)
        self.t1 = _finite("blend_end_s", blend_end_s)
        if not self.t1 > self.t0:
            raise ValueError(f"blend_end_s {self.t1} must exceed blend_start_s {self.t0}")

    def evaluate(self, t_s: float) -> RefPoint:
        """p*(t), p*'(t), p*''(t) (exact, including the blend terms)."""
        t = float(t_s)
        span = self.t1 - self.t0
        phi, dphi, ddphi = blend_phi((t - self.t0) / span)
        da, db = self.a1 - self.a0, self.b1 - self.b0
        a, a_d, a_dd = self.a0 + da * phi, da * dphi / span, da * ddphi / (span * span)
        b, b_d, b_dd = self.b0 + db * phi, db * dphi / span, db * ddphi / (span * span)
        w = self.omega
        c, s = math.cos(w * t), math.sin(w * t)
        p = np.array([a * c, b * s])
        dp = np.array([a_d * c - a * w * s, b_d * s + b * w * c])
        ddp = np.array([
            a_dd * c - 2.0 * a_d * w * s - a * w * w * c,
            b_dd * s + 2.0 * b_d * w * c - b * w * w * s,
        ])
        return RefPoint(p, dp, ddp)


class Circle:
    """p*(t) = center + radius (cos(w t + phase), sin(w t + phase)).

    Parameters
    ----------
    radius_m : float
    omega_radps : float
        Angular rate, rad/s (> 0 counter-clockwise), non-zero.
    center : tuple[float, float]
        m.
    phase_rad : float
    """

    _D = _DEFAULTS["circle"]

    def __init__(
        self, radius_m: float = _D["radius_m"], omega_radps: float = _D["omega_radps"],
        center: tuple[float, float] = (_D["center_x_m"], _D["center_y_m"]),
        phase_rad: float = _D["phase_rad"],
    ) -> None:
        self.radius = _positive("radius_m", radius_m)
        self.omega, self.center, self.phase = _rate_center_phase(omega_radps, center, phase_rad)

    def evaluate(self, t_s: float) -> RefPoint:
        """p*(t), p*'(t), p*''(t)."""
        ang = self.omega * float(t_s) + self.phase
        c, s = math.cos(ang), math.sin(ang)
        r, w = self.radius, self.omega
        return RefPoint(
            self.center + np.array([r * c, r * s]),
            np.array([-r * w * s, r * w * c]),
            np.array([-r * w * w * c, -r * w * w * s]),
        )


class FigureEight:
    """Lemniscate of Gerono: p*(t) = center + (A sin(q), (B / 2) sin(2 q)), q = w t + phase.

    Its speed never vanishes (x' = 0 needs cos q = 0, where y' = B w cos 2q = -B w).

    Parameters
    ----------
    amplitude_x_m, amplitude_y_m : float
        A, B, m.
    omega_radps : float
        w, rad/s, non-zero.
    center : tuple[float, float]
    phase_rad : float
    """

    _D = _DEFAULTS["figure_eight"]

    def __init__(
        self, amplitude_x_m: float = _D["amplitude_x_m"],
        amplitude_y_m: float = _D["amplitude_y_m"], omega_radps: float = _D["omega_radps"],
        center: tuple[float, float] = (_D["center_x_m"], _D["center_y_m"]),
        phase_rad: float = _D["phase_rad"],
    ) -> None:
        self.ax = _positive("amplitude_x_m", amplitude_x_m)
        self.ay = _positive("amplitude_y_m", amplitude_y_m)
        self.omega, self.center, self.phase = _rate_center_phase(omega_radps, center, phase_rad)

    def evaluate(self, t_s: float) -> RefPoint:
        """p*(t), p*'(t), p*''(t)."""
        q = self.omega * float(t_s) + self.phase
        w, A, B = self.omega, self.ax, self.ay
        s1, c1 = math.sin(q), math.cos(q)
        s2, c2 = math.sin(2.0 * q), math.cos(2.0 * q)
        return RefPoint(
            self.center + np.array([A * s1, 0.5 * B * s2]),
            np.array([A * w * c1, B * w * c2]),
            np.array([-A * w * w * s1, -2.0 * B * w * w * s2]),
        )


class StraightLine:
    """p*(t) = p0 + velocity t (dp constant, ddp = 0).

    Parameters
    ----------
    p0 : tuple[float, float]
        Position at t = 0, m.
    velocity : tuple[float, float]
        m/s, non-zero.
    """

    def __init__(
        self,
        p0: tuple[float, float] = (_DEFAULTS["line"]["x0_m"], _DEFAULTS["line"]["y0_m"]),
        velocity: tuple[float, float] = (_DEFAULTS["line"]["vx_mps"], _DEFAULTS["line"]["vy_mps"]),
    ) -> None:
        self.p0 = np.array([_finite("x0_m", p0[0]), _finite("y0_m", p0[1])])
        self.velocity = np.array([_finite("vx_mps", velocity[0]),
                                  _finite("vy_mps", velocity[1])])
        if not np.any(self.velocity != 0.0):
            raise ValueError("StraightLine: velocity must be non-zero")

    def evaluate(self, t_s: float) -> RefPoint:
        """p*(t), p*'(t), p*''(t)."""
        return RefPoint(self.p0 + self.velocity * float(t_s), self.velocity.copy(), np.zeros(2))


def reference_parameters(kind: str) -> dict[str, float]:
    """The parameter names of a reference kind with their defaults (SI units)."""
    if kind not in _DEFAULTS:
        raise ValueError(f"unknown reference kind {kind!r}; known: {sorted(_DEFAULTS)}")
    return dict(_DEFAULTS[kind])


def make_reference(cfg: ReferenceConfig) -> Reference:
    """Build the reference named by ``cfg.kind`` with ``cfg.params`` overriding its defaults.

    Raises
    ------
    ValueError
        Unknown kind, unknown or repeated parameter name (named in the message), or an
        invalid value.
    """
    values = reference_parameters(cfg.kind)
    seen: set[str] = set()
    for name, value in cfg.params:
        if name not in values:
            raise ValueError(
                f"unknown parameter {name!r} for reference kind {cfg.kind!r}; "
                f"known: {sorted(values)}"
            )
        if name in seen:
            raise ValueError(f"parameter {name!r} given twice for reference {cfg.kind!r}")
        seen.add(name)
        values[name] = _finite(name, value)
    v = values
    if cfg.kind == "paper_blend":
        return PaperBlend(**v)
    if cfg.kind == "circle":
        return Circle(v["radius_m"], v["omega_radps"], (v["center_x_m"], v["center_y_m"]),
                      v["phase_rad"])
    if cfg.kind == "figure_eight":
        return FigureEight(v["amplitude_x_m"], v["amplitude_y_m"], v["omega_radps"],
                           (v["center_x_m"], v["center_y_m"]), v["phase_rad"])
    return StraightLine((v["x0_m"], v["y0_m"]), (v["vx_mps"], v["vy_mps"]))
