"""Sliding-mode laws, observer and handover on the nominal model; settings validation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from piezo_fp_control.compensator import Compensator, CompensatorParams
from piezo_fp_control.control import ControllerParams, FPController, HighGainObserver, sat
from piezo_fp_control.errors import ConfigError
from piezo_fp_control.hysteresis import DeadZoneMap, default_thresholds, ModifiedPI, PIModel
from piezo_fp_control.plant import Stage, StageParams
from piezo_fp_control.simulation import IdentifyParams, run_experiment, SimConfig
from piezo_fp_control.supervisor import Mode, Phase
from piezo_fp_control.task import TaskParams
from piezo_fp_control.trajectory import ForceProfile, Move

QUIET = dict(position_noise_m=0.0, position_resolution_m=0.0, force_noise_n=0.0,
             force_resolution_n=0.0, force_bias_n=0.0)


def zoh_error_bound(cp, speed):
    """Peak tracking error that sampling alone causes at ``speed``: the measured-position
    terms (K y) are held for a period while the stage moves on, a force error of about
    K v T / 2 that the loop's stiffness (eta_eff lambda_1 + M lambda_2) must absorb before
    the integral removes it."""
    eta_eff = cp.eta_1_n_s_per_m + cp.eta_2_n / cp.boundary_layer_1_m_per_s
    stiffness = eta_eff * cp.lambda_1_per_s + cp.nominal_mass_kg * cp.lambda_2_per_s2
    return cp.nominal_stiffness_n_per_m * speed / cp.control_rate_hz / 2 / stiffness


def nominal_setup():
    """A stage without hysteresis whose M, C, K the controller knows exactly, and the exact
    linear compensator: the closed loop is then the textbook one (no perturbation)."""
    sp = dataclasses.replace(StageParams(), bw_alpha=0.0, bw_d2_m_per_v2=0.0, **QUIET)
    cp = dataclasses.replace(ControllerParams(), nominal_mass_kg=sp.mass_kg,
                             nominal_damping_n_s_per_m=sp.damping_n_s_per_m,
                             nominal_stiffness_n_per_m=sp.stiffness_n_per_m)
    d1 = sp.bw_d1_m_per_v
    model = ModifiedPI(PIModel(default_thresholds(-20, 120, 2), [d1, 0.0], 20 * d1),
                       DeadZoneMap([], [1.0]), v0=-20.0)
    comp_p = dataclasses.replace(CompensatorParams(),
                                 nominal_stiffness_n_per_m=sp.stiffness_n_per_m)
    return sp, cp, model, comp_p


def test_sat():
    assert [sat(x) for x in (-3.0, -0.5, 0.0, 0.7, 9.0)] == [-1.0, -0.5, 0.0, 0.7, 1.0]


def test_observer_tracks_a_ramp_without_lag():
    dt = 1e-3
    obs = HighGainObserver(dt, 0.003, 2.0, 1.0)
    obs.reset(0.0)
    speed = 30e-6
    for k in range(400):
        x, v = obs.update(speed * k * dt)
    assert v == pytest.approx(speed, rel=1e-9)
    assert x == pytest.approx(speed * 399 * dt, abs=1e-15)


def test_observer_attenuates_sensor_noise():
    rng = np.random.default_rng(0)
    obs = HighGainObserver(1e-3, 0.003, 2.0, 1.0)
    obs.reset(0.0)
    v = [obs.update(2e-9 * rng.standard_normal())[1] for _ in range(20000)]
    assert np.std(v[1000:]) < 2e-9 / 1e-3     # better than differencing the raw signal


def test_position_smc_converges_on_the_nominal_model():
    sp, cp, model, comp_p = nominal_setup()
    stage, comp, ctrl = Stage(sp), Compensator(model, comp_p), FPController(cp)
    meas = stage.measure()
    ctrl.reset(meas.position_m)
    move = Move(0.05, meas.position_m, meas.position_m + 5e-6, 50e-6, 5e-3)
    errors, surfaces = [], []
    for k in range(400):
        t = k * stage.dt
        out = ctrl.step(t, meas.position_m, meas.force_n, Phase.APPROACH, move,
                        ForceProfile(0.0, 1.0, 1.0))
        errors.append(out.x_ref_m - meas.true_position_m)
        surfaces.append(out.s_p)
        meas = stage.step(comp.step(out.effort_n))
    assert ctrl.mode is Mode.POSITION
    assert max(abs(e) for e in errors) < 1.5 * zoh_error_bound(cp, 50e-6)
    assert abs(errors[-1]) < 1e-12                       # and converged
    assert abs(surfaces[-1]) < 1e-9


def test_nominal_experiment_meets_tight_bounds():
    """Both laws, the switches and the spline on the exact model without noise: the
    remaining errors come only from sampling and the approach/contact transients."""
    sp, cp, model, comp_p = nominal_setup()
    cfg = SimConfig(sp, cp, comp_p, TaskParams(), IdentifyParams())
    series, summary = run_experiment(cfg, model)
    assert summary['mode_switches'] == 2
    speed = max(cfg.task.approach_speed_m_per_s, cfg.task.retract_speed_m_per_s)
    assert summary['position_error_max_m'] < 1.5 * zoh_error_bound(cp, speed)
    assert summary['force_error_max_n'] < 0.2e-3
    force_mode = series['mode'] == Mode.FORCE
    assert np.max(np.abs(series['s_f'][force_mode])) < 1e-4
    assert summary['cycle_completed']


def test_force_law_realises_the_target_impedance():
    """On S_f = 0 the contact force obeys M_c x'' + C_c x' = F_d - F_e; with a step in F_d
    the steady force equals F_d (integral action on the force error)."""
    sp, cp, model, comp_p = nominal_setup()
    stage, comp, ctrl = Stage(sp), Compensator(model, comp_p), FPController(cp)
    stage.x = sp.object_position_m + 3e-6              # start pressed into the object
    meas = stage.measure()
    ctrl.reset(meas.position_m)
    ctrl.supervisor.mode = Mode.FORCE
    ctrl.x_sw, ctrl.v_sw = meas.position_m, 0.0
    ctrl.u_hold = 0.0
    profile = ForceProfile(0.0, 0.05, 0.05)
    for k in range(1500):
        out = ctrl.step(k * stage.dt, meas.position_m, meas.force_n, Phase.HOLD, None,
                        profile)
        meas = stage.step(comp.step(out.effort_n))
    assert meas.true_force_n == pytest.approx(0.05, abs=1e-6)


def test_gain_change_takes_effect_and_bad_one_is_refused():
    ctrl = FPController(ControllerParams())
    new = dataclasses.replace(ControllerParams(), eta_1_n_s_per_m=50.0)
    ctrl.set_params(new)
    assert ctrl.p.eta_1_n_s_per_m == 50.0
    with pytest.raises(ConfigError, match='eta_2_n'):
        ctrl.set_params(dataclasses.replace(ControllerParams(), eta_2_n=-1.0))
    assert ctrl.p is new


@pytest.mark.parametrize('field, value', [
    ('lambda_1_per_s', -1.0), ('lambda_2_per_s2', 0.0), ('eta_1_n_s_per_m', -5.0),
    ('boundary_layer_1_m_per_s', 0.0), ('impedance_mass_kg', 0.0), ('f_p2f_n', float('nan')),
    ('debounce_samples', 0), ('spline_duration_s', 0.0005), ('f_f2p_n', 0.01),
    ('observer_epsilon_s', 0.0004), ('nominal_mass_kg', float('inf')),
])
def test_validate_names_the_bad_field(field, value):
    with pytest.raises(ConfigError, match=field):
        dataclasses.replace(ControllerParams(), **{field: value}).validate()


def test_compensator_clamps_counts_and_refuses_nan():
    sp, _, model, comp_p = nominal_setup()
    comp = Compensator(model, comp_p)
    assert comp.step(1e6) == comp_p.v_max_v
    assert comp.step(-1e6) == comp_p.v_min_v
    assert comp.clamp_count == 2
    with pytest.raises(ValueError, match='finite'):
        comp.step(float('nan'))


def test_compensator_slew_limit():
    _, _, model, comp_p = nominal_setup()
    comp = Compensator(model, dataclasses.replace(comp_p, slew_rate_v_per_s=1000.0))
    v0 = comp.voltage
    assert comp.step(1e6) == pytest.approx(v0 + 1.0)


def test_force_above_the_limit_retracts_in_position_mode():
    sp, cp, model, comp_p = nominal_setup()
    ctrl = FPController(cp)
    ctrl.reset(150e-6)
    ctrl.supervisor.mode = Mode.FORCE
    profile = ForceProfile(0.0, 0.15, 0.15)
    out = ctrl.step(0.0, 150e-6, cp.force_limit_n + 0.1, Phase.HOLD, None, profile)
    assert out.mode is Mode.POSITION and ctrl.tripped
    refs = [ctrl.step(k * 1e-3, 150e-6, 0.0, Phase.HOLD, None, profile).x_ref_m
            for k in range(1, 800)]
    assert np.all(np.diff(refs) <= 1e-15)              # always away from the object
    assert refs[-1] == pytest.approx(150e-6 - cp.safety_retract_m, abs=1e-9)
