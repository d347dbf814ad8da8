"""Stage model: Bouc-Wen hysteresis, exact integration, contact, sensors."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from piezo_fp_control.errors import ConfigError
from piezo_fp_control.plant import BoucWen, Stage, StageParams

QUIET = dict(position_noise_m=0.0, position_resolution_m=0.0, force_noise_n=0.0,
             force_resolution_n=0.0, force_bias_n=0.0)


def test_bouc_wen_exact_step_equals_many_small_steps():
    p = StageParams()
    a, b = BoucWen(p), BoucWen(p)
    a.reset(10.0, 120.0)
    b.reset(10.0, 120.0)
    for target in (60.0, 35.0, 100.0, -20.0, 5.0):
        ya = a.step(target)
        for v in np.linspace(b.v, target, 20001)[1:]:
            b.step(float(v))
        assert ya == pytest.approx(b.output(), abs=1e-12)


def test_true_loop_is_realistic():
    """Major loop 10-15 % of span, span near the 420 um travel, loop asymmetric."""
    bw = BoucWen(StageParams())
    bw.reset(-20.0, 120.0)
    bw.step(-20.0)
    v = np.linspace(-20.0, 120.0, 701)
    up = bw.run(v)
    down = bw.run(v[::-1])[::-1]
    span = np.ptp(up)
    width = down - up
    assert 0.10 <= np.max(width) / span <= 0.15
    assert 360e-6 <= span <= 460e-6
    # A classical PI loop is point-symmetric about its centre: up(c + a) + down(c - a) = 2 y_c.
    centre = 0.5 * (up[0] + up[-1])
    asymmetry = np.max(np.abs(up + down[::-1] - 2 * centre)) / span
    assert asymmetry > 0.03


def test_free_steady_state_is_the_hysteresis_output():
    stage = Stage(dataclasses.replace(StageParams(), object_enabled=False, **QUIET))
    for _ in range(300):
        out = stage.step(40.0)
    assert out.true_position_m == pytest.approx(out.hysteresis_m, rel=1e-9)
    assert abs(out.true_velocity_m_per_s) < 1e-9


def test_contact_steady_state_balances_the_object():
    p = dataclasses.replace(StageParams(), **QUIET)
    stage = Stage(p)
    for _ in range(400):
        out = stage.step(60.0)
    k, ke, xc = p.stiffness_n_per_m, p.object_stiffness_n_per_m, p.object_position_m
    expected_x = (k * out.hysteresis_m + ke * xc) / (k + ke)
    assert out.true_position_m == pytest.approx(expected_x, rel=1e-9)
    assert out.true_force_n == pytest.approx(ke * (expected_x - xc), rel=1e-7)
    assert out.force_n == pytest.approx(out.true_force_n, abs=1e-12)


def test_undamped_motion_conserves_energy():
    p = dataclasses.replace(StageParams(), object_enabled=False, damping_n_s_per_m=0.0, **QUIET)
    stage = Stage(p)
    stage.step(30.0)                               # a voltage step starts an oscillation
    energies = [stage.energy()]
    for _ in range(2000):
        stage.step(30.0)
        energies.append(stage.energy())
    energies = np.array(energies)
    assert energies[0] > 0
    np.testing.assert_allclose(energies, energies[0], rtol=1e-9)


def test_damped_motion_loses_energy_monotonically():
    stage = Stage(dataclasses.replace(StageParams(), object_enabled=False, **QUIET))
    stage.step(30.0)
    energies = [stage.energy()]
    for _ in range(200):
        stage.step(30.0)
        energies.append(stage.energy())
    assert np.all(np.diff(energies) <= 1e-18)
    assert energies[-1] < 1e-6 * energies[0]


def test_contact_event_agrees_with_an_ode_solver():
    """Crossing into the object inside a control period: sub-stepped exact integration vs a
    tight-tolerance ODE solution of the same piecewise-linear system."""
    p = dataclasses.replace(StageParams(), object_position_m=112.0e-6, **QUIET)
    stage = Stage(p)
    x0, v_hold = stage.x, 14.0
    y = copy.deepcopy(stage.hyst).step(v_hold)
    drive = p.stiffness_n_per_m * y

    def rhs(_, s):
        f = stage.contact_force(s[0], s[1])
        return [s[1], (drive - p.damping_n_s_per_m * s[1] - p.stiffness_n_per_m * s[0] - f)
                / p.mass_kg]

    n = 30
    for _ in range(n):
        stage.step(v_hold)
    sol = solve_ivp(rhs, (0.0, n * stage.dt), [x0, 0.0], rtol=1e-11, atol=1e-15,
                    max_step=stage.dt_phys / 4)
    assert stage.x > p.object_position_m          # it did cross
    assert stage.x == pytest.approx(sol.y[0, -1], abs=2e-10)


def test_sensors_are_seeded_and_quantised():
    a, b = Stage(StageParams(seed=3)), Stage(StageParams(seed=3))
    c = Stage(StageParams(seed=4))
    ra = [a.step(12.0).position_m for _ in range(50)]
    rb = [b.step(12.0).position_m for _ in range(50)]
    rc = [c.step(12.0).position_m for _ in range(50)]
    assert ra == rb and ra != rc
    q = StageParams().position_resolution_m
    assert np.allclose(np.round(np.array(ra) / q) * q, ra, atol=1e-15)
    f = [a.step(12.0).force_n for _ in range(500)]
    lsb = StageParams().force_resolution_n
    steps = np.unique(np.round(np.diff(f) / lsb, 6))
    assert np.allclose(steps, np.round(steps))


def test_force_noise_and_tare():
    p = StageParams(seed=5)
    stage = Stage(p)
    raw = np.array([stage.measure().force_n for _ in range(4000)])
    assert np.mean(raw) == pytest.approx(p.force_bias_n, abs=5e-4)
    std_expected = np.hypot(p.force_noise_n, p.force_resolution_n / np.sqrt(12))
    assert np.std(raw) == pytest.approx(std_expected, rel=0.1)
    stage.tare_force(2000)
    tared = np.array([stage.measure().force_n for _ in range(4000)])
    assert abs(np.mean(tared)) < 2e-4


def test_tare_is_refused_in_contact_and_nan_voltage_refused():
    stage = Stage(dataclasses.replace(StageParams(), object_position_m=100e-6))
    with pytest.raises(ValueError, match='contact'):
        stage.tare_force()
    with pytest.raises(ValueError, match='finite'):
        stage.step(float('nan'))


def test_voltage_is_clamped_to_the_drive_range():
    stage = Stage(StageParams())
    stage.step(500.0)
    assert stage.voltage == StageParams().v_max_v


@pytest.mark.parametrize('field, value', [
    ('mass_kg', 0.0), ('stiffness_n_per_m', -1.0), ('force_noise_n', -1e-3),
    ('physics_rate_hz', 1500.0), ('v_home_v', 200.0), ('bw_gamma_per_v', 1.0),
    ('damping_n_s_per_m', float('nan')), ('seed', -1),
])
def test_validate_names_the_bad_field(field, value):
    with pytest.raises(ConfigError, match=field):
        dataclasses.replace(StageParams(), **{field: value}).validate()
