"""References: exact derivatives (vs finite differences), blend continuity, the factory."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.clutch import clutch
from agents.config import ReferenceConfig
from agents.references import (
    Circle,
    FigureEight,
    PaperBlend,
    StraightLine,
    blend_phi,
    make_reference,
)

REFS = [
    PaperBlend(),
    PaperBlend(omega_radps=0.7, a_start_m=3.0, b_start_m=2.0, blend_start_s=1.0,
               blend_end_s=4.0),
    Circle(2.0, -0.8, (1.0, -2.0), 0.4),
    FigureEight(3.0, 2.0, 0.6, (0.5, 0.5), 0.2),
    StraightLine((1.0, 2.0), (0.3, -0.4)),
]
TIMES = [0.0, 3.3, 14.0, 15.0, 16.1, 17.5, 19.9, 20.0, 27.0]


@pytest.mark.parametrize("ref", REFS, ids=lambda r: type(r).__name__)
@pytest.mark.parametrize("t", TIMES)
def test_derivatives_match_central_differences(ref, t: float) -> None:
    h = 1e-4
    lo, mid, hi = ref.evaluate(t - h), ref.evaluate(t), ref.evaluate(t + h)
    # Central differences have O(h^2) truncation and O(eps/h) round-off error.
    np.testing.assert_allclose(mid.dp, (hi.p - lo.p) / (2 * h), atol=1e-6)
    np.testing.assert_allclose(mid.ddp, (hi.dp - lo.dp) / (2 * h), atol=1e-6)
    np.testing.assert_allclose(mid.ddp, (hi.p - 2 * mid.p + lo.p) / h**2, atol=2e-3)


def test_paper_blend_values_before_and_after() -> None:
    ref = PaperBlend()
    r = ref.evaluate(2.0)
    np.testing.assert_allclose(r.p, [2.0 * math.cos(1.0), 1.0 * math.sin(1.0)])
    r = ref.evaluate(30.0)
    np.testing.assert_allclose(r.p, [4.0 * math.cos(15.0), 4.0 * math.sin(15.0)])
    assert np.linalg.norm(r.dp) == pytest.approx(2.0)  # circle r = 4 at 0.5 rad/s


def test_blend_phi_is_smooth_at_both_ends() -> None:
    assert blend_phi(0.0) == (0.0, 0.0, 0.0) and blend_phi(1.0) == (1.0, 0.0, 0.0)
    for tau in (1e-3, 1 - 1e-3):
        phi, dphi, ddphi = blend_phi(tau)
        end = 0.0 if tau < 0.5 else 1.0
        d = min(tau, 1 - tau)
        assert abs(phi - end) < 40 * d**4 and abs(dphi) < 200 * d**3 and abs(ddphi) < 500 * d**2
    assert blend_phi(0.5)[0] == pytest.approx(0.5)


@pytest.mark.parametrize("edge", [15.0, 20.0])
def test_paper_blend_is_continuous_across_the_blend_edges(edge: float) -> None:
    ref = PaperBlend()
    for d in (1e-6, 1e-8):
        a, b = ref.evaluate(edge - d), ref.evaluate(edge + d)
        for fa, fb in ((a.p, b.p), (a.dp, b.dp), (a.ddp, b.ddp)):
            assert np.max(np.abs(fa - fb)) < 20 * d


def test_make_reference_overrides_and_errors() -> None:
    ref = make_reference(ReferenceConfig("circle", (("radius_m", 2.5), ("omega_radps", 1.0))))
    assert isinstance(ref, Circle)
    assert np.linalg.norm(ref.evaluate(1.3).p) == pytest.approx(2.5)
    assert isinstance(make_reference(ReferenceConfig()), PaperBlend)
    assert isinstance(make_reference(ReferenceConfig("figure_eight")), FigureEight)
    assert isinstance(make_reference(ReferenceConfig("line")), StraightLine)
    blend = make_reference(ReferenceConfig("paper_blend", (("a_end_m", 5.0),)))
    assert blend.evaluate(30.0).p[0] == pytest.approx(5.0 * math.cos(15.0))
    with pytest.raises(ValueError, match="'spiral'"):
        make_reference(ReferenceConfig("spiral"))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="'radius'"):
        make_reference(ReferenceConfig("circle", (("radius", 2.0),)))
    with pytest.raises(ValueError, match="twice"):
        make_reference(ReferenceConfig("circle", (("radius_m", 2.0), ("radius_m", 3.0))))
    with pytest.raises(ValueError, match="radius_m"):
        make_reference(ReferenceConfig("circle", (("radius_m", -1.0),)))


def test_figure_eight_never_stops() -> None:
    ref = FigureEight()
    speeds = [np.linalg.norm(ref.evaluate(t).dp) for t in np.linspace(0, 30, 3001)]
    assert min(speeds) > 0.5  # bounded away from 0 (Gerono: speed = 1 m/s where x' = 0)


def test_clutch() -> None:
    assert clutch(-1.0, 2.5) == 0.0 and clutch(0.0, 2.5) == 0.0
    assert clutch(2.5, 2.5) == 1.0 and clutch(10.0, 2.5) == 1.0
    assert clutch(1.25, 2.5) == pytest.approx(math.sin(math.pi / 4) ** 8)
    # Continuous at eps and monotone on [0, eps].
    assert clutch(2.5 - 1e-9, 2.5) == pytest.approx(1.0, abs=1e-12)
    vals = [clutch(t, 2.5) for t in np.linspace(0, 2.5, 101)]
    assert all(b >= a for a, b in zip(vals, vals[1:], strict=False))
    with pytest.raises(ValueError):
        clutch(1.0, 0.0)
