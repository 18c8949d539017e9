"""The seed note's 2D example (section 2.1), in 3D with z = 0: sphere centre
(5, 5) radius 3, hit (5, 8) with normal (0, 1), light (9, 11), the sphere
moving up by p. The hit point moves with the sphere, so
dG/dp = dG/dx . (0, 1, 0) = 0.00064 at p = 0. (The kernel's light term is
G / pi: the Lambertian BRDF's 1/pi is folded into it.)"""
import math

import numpy as np
import pytest
from torchigd import _tracer


def _G(p):
    return (3 - p) / (16 + (3 - p) ** 2) ** 1.5


def test_per_sample_shading_derivative():
    x = np.array([5.0, 8.0, 0.0])
    n = np.array([0.0, 1.0, 0.0])
    light = np.array([9.0, 11.0, 0.0])
    g, dg_dx, dg_dn, dg_dlight = (math.pi * np.asarray(v) for v in _tracer.light_term(0, x, n, light, 1e-9))
    assert g == pytest.approx(_G(0.0), rel=1e-12)
    np.testing.assert_allclose(dg_dlight, -dg_dx, rtol=1e-15)  # moving the light is the inverse motion
    dG_dp = float(np.dot(dg_dx, [0.0, 1.0, 0.0]))
    assert round(dG_dp, 5) == 0.00064
    assert dG_dp == pytest.approx((_G(1e-6) - _G(-1e-6)) / 2e-6, rel=1e-6)
    # the normal's derivative: d/dn of n.d / |d|^3 = d / |d|^3
    np.testing.assert_allclose(dg_dn, (light - x) / 125.0, rtol=1e-12)


def test_light_behind_surface_contributes_nothing():
    g, dg_dx, dg_dn, _ = _tracer.light_term(0, np.array([5.0, 8.0, 0.0]), np.array([0.0, -1.0, 0.0]),
                                            np.array([9.0, 11.0, 0.0]), 1e-9)
    assert g == 0 and not any(dg_dx) and not any(dg_dn)
