import math

import numpy as np
import pytest

from compliantvla import impedance as imp


def test_alpha_is_one_below_soft_threshold_and_min_at_limit():
    a = imp.alpha_force(np.array([0.0, 14.9, -15.0]), soft_threshold_n=15, limit_n=30)
    assert np.allclose(a, 1.0)
    a = imp.alpha_force(np.array([30.0, -45.0, 1e6]), soft_threshold_n=15, limit_n=30)
    assert np.allclose(a, 0.2)


def test_alpha_is_linear_between_thresholds_and_monotone():
    f = np.linspace(15, 30, 7)
    a = np.array([imp.alpha_force(np.array([x, 0, 0]), 15, 30)[0] for x in f])
    assert np.allclose(a, 1 - 0.8 * (f - 15) / 15)
    assert np.all(np.diff(a) < 0)
    assert imp.alpha_force(np.array([22.5, 0, 0]), 15, 30)[0] == pytest.approx(0.6)


def test_alpha_norm_mode_scales_all_axes_together():
    a = imp.alpha_force(np.array([18.0, 18.0, 0.0]), 15, 30, mode="norm")  # |f| = 25.46
    assert np.allclose(a, a[0]) and a[0] == pytest.approx(1 - 0.8 * (np.hypot(18, 18) - 15) / 15)
    axis = imp.alpha_force(np.array([18.0, 18.0, 0.0]), 15, 30, mode="axis")
    assert axis[2] == 1.0 and axis[0] > a[0]


def test_alpha_nan_force_is_most_compliant_and_bad_args_raise():
    assert imp.alpha_force(np.array([np.nan, 0, 0]))[0] == pytest.approx(0.2)
    with pytest.raises(ValueError):
        imp.alpha_force(np.zeros(3), soft_threshold_n=30, limit_n=30)
    with pytest.raises(ValueError):
        imp.alpha_force(np.zeros(3), mode="max")


def test_critical_damping_formula():
    k = np.array([100.0, 400.0, 900.0])
    m = np.array([1.0, 2.0, 4.0])
    d = imp.critical_damping(k, m, zeta=0.7)
    assert np.allclose(d, 2 * 0.7 * np.sqrt(k * m))
    # zeta = 1 gives a double pole: d^2 = 4 k m
    assert np.allclose(imp.critical_damping(k, m, 1.0) ** 2, 4 * k * m)


def test_orientation_coupling():
    k = np.array([1000.0, 2000.0, 500.0])
    ko = imp.orientation_stiffness(k)
    assert np.allclose(ko, 0.15 * k)
    assert np.allclose(imp.orientation_damping(ko), 2 * 0.707 * np.sqrt(ko))


def test_effective_mass_is_diag_of_lambda():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(7, 7))
    mass = a @ a.T + 7 * np.eye(7)
    jac = rng.normal(size=(6, 7))
    lam = np.linalg.inv(jac @ np.linalg.inv(mass) @ jac.T)
    assert np.allclose(imp.effective_mass(jac, mass), np.diag(lam), rtol=1e-3)  # 1e-6 regularisation


def test_clamps_to_hardware_range_and_reports():
    lim = imp.GainLimits()
    k, clamped = lim.clamp(np.array([-5.0, 1e9, 500.0]))
    assert clamped and np.allclose(k, [10.0, 3000.0, 500.0])
    k, clamped = lim.clamp(np.array([np.nan, 100.0, 200.0]))
    assert clamped and k[0] == 10.0
    k, clamped = lim.clamp(np.array([100.0, 200.0, 300.0]))
    assert not clamped
    assert np.allclose(lim.clamp_rot(np.array([0.0, 150.0, 1e4])), [1.0, 150.0, 300.0])


def test_filter_time_constant_matches_franka_ros():
    tau = imp.FirstOrderFilter.time_constant_s(0.005, 0.001)
    assert tau == pytest.approx(0.1995, abs=1e-3)
    f = imp.FirstOrderFilter(np.zeros(3), 0.005)
    n = 0
    while f.value[0] < 1 - math.exp(-1):
        f.step(np.ones(3))
        n += 1
    assert n * 0.001 == pytest.approx(tau, abs=0.0015)
    assert imp.FirstOrderFilter.coefficient_for(tau, 0.001) == pytest.approx(0.005, rel=1e-6)


def test_energy_tank_pays_for_increases_and_holds_when_empty():
    tank = imp.EnergyTank(energy_j=0.5, min_j=0.01)
    e = np.array([0.05, 0.0, 0.0])
    k_old = np.array([500.0, 500.0, 500.0])
    out = tank.guard(e, k_old, np.array([1500.0, 2000.0, 100.0]))
    # 0.5 * 0.05^2 * 1000 = 1.25 J > 0.49 J available: x held; y (e = 0) free; z decrease free.
    assert np.allclose(out, [500.0, 2000.0, 100.0])
    assert tank.energy_j == pytest.approx(0.5)
    out = tank.guard(e, k_old, np.array([800.0, 500.0, 500.0]))  # costs 0.375 J
    assert out[0] == 800.0 and tank.energy_j == pytest.approx(0.125)
    tank.refill(10.0, 0.001)
    assert tank.energy_j == pytest.approx(0.125 + 0.009)
    tank.refill(1e9, 1.0)
    assert tank.energy_j == tank.max_j
