"""Play operator, PI and modified PI models, their analytic inverses, identification."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from piezo_fp_control.errors import ConfigError
from piezo_fp_control.hysteresis import (
    DeadZoneMap,
    default_thresholds,
    identify,
    load_weights,
    ModifiedPI,
    PIModel,
    play_operator,
    PlayBank,
    save_weights,
)
from piezo_fp_control.simulation import open_loop_check

V_MIN, V_MAX = -20.0, 120.0


def random_walk(rng, n, lo=V_MIN, hi=V_MAX, step=4.0):
    """A bounded, non-monotone input with reversals of every size."""
    return np.clip(np.cumsum(rng.normal(scale=step, size=n)) + 0.5 * (lo + hi), lo, hi)


def random_model(rng, n_play=10, with_shape=True):
    r = default_thresholds(V_MIN, V_MAX, n_play)
    w = np.abs(rng.normal(size=n_play)) * 1e-6
    w[0] = 0.5e-6 + w[0]
    shape = (DeadZoneMap([60e-6, 150e-6, 260e-6], [1.0, 1.3, 0.7, 1.1]) if with_shape
             else DeadZoneMap([], [1.0]))
    return ModifiedPI(PIModel(r, w, 5e-6), shape, v0=V_MIN)


def naive_play(x, r, z0):
    out, z = [], z0
    for xk in x:
        if xk - z > r:
            z = xk - r
        elif z - xk > r:
            z = xk + r
        out.append(z)
    return np.array(out)


@pytest.mark.parametrize('r', [0.0, 0.5, 7.0, 70.0])
def test_play_operator_matches_its_definition(r):
    rng = np.random.default_rng(1)
    x = random_walk(rng, 2000)
    z = play_operator(x, r, z0=x[0])
    np.testing.assert_allclose(z, naive_play(x, r, x[0]), rtol=0, atol=1e-12)
    assert np.all(np.abs(z - x) <= r + 1e-12)


def test_play_operator_is_rate_independent():
    """Refining a monotone segment with intermediate samples changes nothing at the old ones."""
    rng = np.random.default_rng(2)
    x = random_walk(rng, 300)
    fine = np.concatenate([np.linspace(a, b, 7)[:-1] for a, b in zip(x[:-1], x[1:])] + [x[-1:]])
    z = play_operator(x, 9.0, x[0])
    z_fine = play_operator(fine, 9.0, x[0])
    np.testing.assert_allclose(z_fine[::6], z, atol=1e-12)


def test_bank_streaming_equals_vectorised_and_scalar_operator():
    rng = np.random.default_rng(3)
    x = random_walk(rng, 1500)
    r = default_thresholds(V_MIN, V_MAX, 8)[1:]
    a, b = PlayBank(r, x[0]), PlayBank(r, x[0])
    rows = []
    for xk in x:
        a.step(float(xk))
        rows.append(a.z)
    np.testing.assert_array_equal(np.array(rows), b.run(x))
    for j, rj in enumerate(r):
        np.testing.assert_allclose(np.array(rows)[:, j], play_operator(x, rj, x[0]), atol=1e-12)


@pytest.mark.parametrize('with_shape', [False, True])
@pytest.mark.parametrize('seed', [4, 5, 6])
def test_model_of_inverse_is_identity(seed, with_shape):
    """model(inverse(y)) = y to 1e-9 of span on random non-monotone inputs, with history."""
    rng = np.random.default_rng(seed)
    model = random_model(rng, with_shape=with_shape)
    model.run(random_walk(rng, 1000))                    # arbitrary memory first
    y_span = model.run(np.linspace(V_MIN, V_MAX, 50))
    span = np.ptp(y_span)
    model.run(random_walk(rng, 500))
    inv = model.inverse()
    lo, hi = np.min(y_span), np.max(y_span)
    y = np.clip(np.cumsum(rng.normal(scale=0.02 * span, size=3000)) + 0.5 * (lo + hi), lo, hi)
    v = np.array([inv.step(float(yk)) for yk in y])       # streaming, one sample at a time
    y_back = model.run(v)
    assert np.max(np.abs(y_back - y)) <= 1e-9 * span


def test_inverse_of_model_is_identity():
    rng = np.random.default_rng(7)
    model = random_model(rng)
    model.run(random_walk(rng, 700))
    inv = model.inverse()
    v = random_walk(rng, 2000)
    np.testing.assert_allclose(inv.run(model.run(v)), v, atol=1e-9 * (V_MAX - V_MIN))


def test_inverse_model_weights_follow_the_closed_form():
    """For two operators the inverse is known by hand (a backlash with two slopes)."""
    pi = PIModel([0.0, 2.0], [1.0, 3.0])
    inv = pi.inverse()
    np.testing.assert_allclose(inv.thresholds, [0.0, 2.0])      # r'_1 = w_0 (r_1 - r_0)
    np.testing.assert_allclose(inv.weights, [1.0, -3.0 / (4.0 * 1.0)])
    np.testing.assert_allclose(inv.inverse().weights, pi.weights)


def test_override_last_matches_the_clamped_history():
    rng = np.random.default_rng(8)
    model = random_model(rng)
    inv = model.inverse()
    twin = random_model(np.random.default_rng(8))
    for _ in range(200):
        v = inv.step(float(rng.uniform(20e-6, 350e-6)))
        applied = float(np.clip(v, 10.0, 90.0))
        if applied != v:
            inv.override_last(applied)
        twin.step(applied)
    np.testing.assert_allclose(inv.forward_state(), twin.state(), atol=1e-9)


def test_dead_zone_map_inverse_and_refusal():
    shape = DeadZoneMap([1.0, 2.0], [1.0, 0.5, 2.0])
    h = np.linspace(-3, 5, 101)
    np.testing.assert_allclose(shape.inverse()(shape(h)), h, atol=1e-12)
    assert shape(3.0) == pytest.approx(1.0 + 0.5 + 2.0)
    with pytest.raises(ValueError, match='slope'):
        DeadZoneMap([1.0], [1.0, -0.1])


@pytest.mark.parametrize('weights', [[0.0, 1.0], [-1.0, 1.0], [1.0, -2.0]])
def test_pi_model_refuses_non_invertible_weights(weights):
    with pytest.raises(ValueError, match='invertible'):
        PIModel([0.0, 1.0], weights)


def test_identification_recovers_known_classical_weights():
    rng = np.random.default_rng(9)
    r = default_thresholds(V_MIN, V_MAX, 8)
    w = np.abs(rng.normal(size=8)) * 1e-6 + 0.1e-6
    true = ModifiedPI(PIModel(r, w, 3e-6), DeadZoneMap([], [1.0]), v0=V_MIN)
    t = np.arange(8000) * 1e-3
    v = 50.0 - 70.0 * np.exp(-0.2 * t) * np.cos(2 * np.pi * t)
    y = true.run(v)
    fit = identify(v, y, V_MIN, V_MAX, n_play=8, n_deadzone=0, v0=V_MIN)
    np.testing.assert_allclose(fit.model.pi.weights, w, rtol=1e-6, atol=1e-15)
    assert fit.model.pi.offset == pytest.approx(3e-6, abs=1e-12)
    assert fit.rms_pct < 1e-6


def test_identification_fits_a_known_modified_model_closely():
    rng = np.random.default_rng(10)
    true = random_model(rng, n_play=12)
    t = np.arange(10000) * 1e-3
    v = 50.0 - 70.0 * np.exp(-0.12 * t) * np.cos(2 * np.pi * t)
    y = true.run(v)
    fit = identify(v, y, V_MIN, V_MAX, n_play=12, n_deadzone=6, v0=V_MIN)
    assert fit.rms_pct < 0.3
    assert fit.rms_pct < fit.classical_rms_pct


@pytest.mark.parametrize('frequency_hz', [1.0, 0.7])
def test_identification_excitation_reaches_the_top_and_the_fit_starts_there(frequency_hz):
    from piezo_fp_control.plant import StageParams
    from piezo_fp_control.simulation import (
        identification_excitation,
        identification_sequence,
        IdentifyParams,
    )
    p = IdentifyParams(frequency_hz=frequency_hz)
    v, _ = identification_excitation(p)
    assert v.max() == p.v_max_v and v.min() == p.v_min_v
    seq, first = identification_sequence(StageParams(), p)
    assert seq[first] == p.v_max_v and np.all(seq[:first] < p.v_max_v)


def test_identification_recovers_a_pi_stage_from_the_identification_sequence():
    """A stage that is exactly a classical PI model, homed, driven by the identification
    sequence: the fit, started where the memory is known and with that memory, gives its
    weights back (with the operators started relaxed at v_min, as before, the fit was off
    by 2 % of span RMS, 11 % max)."""
    from piezo_fp_control.plant import StageParams
    from piezo_fp_control.simulation import (
        fit_identification,
        identification_sequence,
        IdentifyParams,
    )
    p = IdentifyParams(n_deadzone=0)
    rng = np.random.default_rng(9)
    r = default_thresholds(p.v_min_v, p.v_max_v, p.n_play)
    w = np.abs(rng.normal(size=p.n_play)) * 1e-6 + 0.1e-6
    stage = ModifiedPI(PIModel(r, w, 3e-6), DeadZoneMap([], [1.0]), v0=p.v_min_v)
    stage.reset(p.v_min_v)
    stage.step(p.v_max_v)                      # homing, as the real stage's power-up
    stage.step(StageParams().v_home_v)
    seq, first = identification_sequence(StageParams(), p)
    fit = fit_identification(seq, stage.run(seq), first, p)
    np.testing.assert_allclose(fit.model.pi.weights, w, rtol=1e-6)
    assert fit.rms_pct < 1e-6 and fit.max_pct < 1e-6


def test_identification_refuses_bad_data():
    from piezo_fp_control.errors import IdentificationError
    v = np.linspace(0, 1, 500)
    with pytest.raises(IdentificationError):
        identify(v, np.full(500, np.nan), V_MIN, V_MAX)
    with pytest.raises(IdentificationError):
        identify(v, np.zeros(500), V_MIN, V_MAX)


def test_stage_identification_figures(identified):
    """On the stage's own data: RMS <= 1 % of span (issue bar), and the asymmetric part
    must earn its keep over the classical PI."""
    result, _, _ = identified
    assert result.rms_pct <= 1.0
    assert result.rms_pct < 0.6 * result.classical_rms_pct
    assert np.all(result.model.pi.weights >= 0) and np.all(result.model.shape.s > 0)


def test_open_loop_compensation_on_an_unseen_trajectory(identified, default_config):
    """Feedforward only: <= 3 % of span compensated, >= 10 % uncompensated (issue bars)."""
    result, _, _ = identified
    figures = open_loop_check(result.model, default_config.stage)
    assert figures['compensated_max_pct'] <= 3.0
    assert figures['uncompensated_max_pct'] >= 10.0


def test_weights_round_trip_through_a_params_file(tmp_path, identified):
    model = identified[0].model
    path = tmp_path / 'w.yaml'
    save_weights(str(path), model)
    back = load_weights(str(path), v0=V_MIN)
    np.testing.assert_array_equal(back.pi.weights, model.pi.weights)
    np.testing.assert_array_equal(back.shape.s, model.shape.s)
    v = np.linspace(V_MIN, V_MAX, 100)
    model.reset(V_MIN)
    np.testing.assert_array_equal(back.run(v), model.run(v))


def test_weights_file_with_a_bad_value_is_refused(tmp_path, identified):
    path = tmp_path / 'w.yaml'
    save_weights(str(path), identified[0].model)
    doc = yaml.safe_load(path.read_text())
    doc['pi_compensator']['ros__parameters']['pi']['deadzone_slopes'][1] = -0.5
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError, match='slope'):
        load_weights(str(path))
