"""Reference segments: C1 continuity, arrival, the switch-back spline."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_fp_control.trajectory import (
    ForceProfile,
    ForceUnload,
    HermiteSpline,
    Move,
    RetractPlan,
)


def sample(seg, t):
    return np.array([seg.evaluate(tk) for tk in t])


def assert_c1(values, dt, scale_p, scale_v):
    """Position and velocity continuous; velocity is the derivative of position."""
    p, v = values[:, 0], values[:, 1]
    assert np.max(np.abs(np.diff(p))) < 1.01 * np.max(np.abs(v)) * dt + 1e-15
    np.testing.assert_allclose(np.gradient(p, dt)[2:-2], v[2:-2], atol=1e-3 * scale_v)
    assert np.max(np.abs(np.diff(v))) < 1e-2 * scale_v


@pytest.mark.parametrize('start_at_speed', [False, True])
@pytest.mark.parametrize('distance', [40e-6, -60e-6, 0.2e-6])
def test_move_is_c1_and_arrives(start_at_speed, distance):
    move = Move(1.0, 100e-6, 100e-6 + distance, 20e-6, 1e-3, start_at_speed)
    t = np.arange(1.0, 1.0 + move.duration_s + 0.1, 1e-5)
    values = sample(move, t)
    assert_c1(values[1:], 1e-5, abs(distance), 20e-6)
    assert values[-1, 0] == pytest.approx(100e-6 + distance, abs=1e-15)
    assert values[-1, 1] == 0.0
    assert np.max(np.abs(values[:, 1])) <= 20e-6 * (1 + 1e-12)


def test_hermite_spline_matches_both_ends():
    sp = HermiteSpline(2.0, 0.05, 1e-4, -27e-6, 0.9e-4, -50e-6)
    p0, v0, _ = sp.evaluate(2.0)
    p1, v1, _ = sp.evaluate(2.05)
    assert (p0, v0) == pytest.approx((1e-4, -27e-6), abs=1e-18)
    assert (p1, v1) == pytest.approx((0.9e-4, -50e-6), abs=1e-16)
    t = np.linspace(2.0, 2.05, 5001)
    values = sample(sp, t)
    np.testing.assert_allclose(np.gradient(values[:, 0], t)[2:-2], values[2:-2, 1],
                               atol=1e-9)
    np.testing.assert_allclose(np.gradient(values[:, 1], t)[2:-2], values[2:-2, 2],
                               rtol=1e-3, atol=1e-6)


def test_spline_joins_an_anchored_retraction_c1():
    plan = RetractPlan(end_m=80e-6, speed_m_per_s=50e-6, accel_m_per_s2=2.5e-3)
    move = plan.anchor(3.0, 110e-6)
    target = move.evaluate(3.05)
    sp = HermiteSpline(3.0, 0.05, 110e-6, -27e-6, target[0], target[1])
    end = sp.evaluate(3.05)
    assert end[0] == pytest.approx(target[0], abs=1e-18)
    assert end[1] == pytest.approx(target[1], abs=1e-16)


def test_force_profile_is_c1():
    prof = ForceProfile(1.0, 0.015, 0.150, dwell_s=0.1, ramp_s=1.5)
    t = np.arange(0.9, 3.0, 1e-4)
    values = sample(prof, t)
    assert values[0, 0] == 0.015 and values[-1, 0] == 0.150
    assert np.max(np.abs(np.diff(values[:, 0]))) < 1.01 * np.max(values[:, 1]) * 1e-4
    assert np.max(np.abs(np.diff(values[:, 1]))) < 1e-3
    assert prof.end_s == pytest.approx(2.6)


def test_force_unload_is_the_profile_until_the_cut_then_ramps_down():
    prof = ForceProfile(1.0, 0.015, 0.150, dwell_s=0.1, ramp_s=1.5)
    cut = ForceUnload.cutting(prof, 1.8, 0.1, 0.0, 1.5)
    before = np.arange(0.9, 1.8, 1e-3)
    assert [cut.evaluate(t) for t in before] == [prof.evaluate(t) for t in before]
    assert cut.evaluate(1.8) == (0.1, 0.0)
    after = sample(cut, np.arange(1.8, 3.5, 1e-3))
    assert np.all(np.diff(after[:, 0]) <= 1e-15) and after[-1, 0] == 0.0
    assert cut.end_s == pytest.approx(3.3)


def test_segments_cross_the_wire_unchanged():
    messages = pytest.importorskip('piezo_fp_control.ros.messages')
    prof = ForceProfile(1.0, 0.015, 0.150, dwell_s=0.1, ramp_s=1.5)
    for seg in (prof, ForceUnload.cutting(prof, 1.8, 0.1, 0.0, 1.5), Move(0.1, 0.0, 1e-5, 2e-5,
                                                                          1e-3),
                RetractPlan(0.0, 5e-5, 2.5e-3)):
        back = messages.msg_to_segment(messages.segment_to_msg(seg, messages.to_stamp(1.0)))
        assert back == seg and type(back) is type(seg)
