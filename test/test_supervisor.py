"""The bounded switching criterion: exactly one switch each way per contact cycle."""

from __future__ import annotations

import numpy as np
import pytest

from piezo_fp_control.supervisor import Mode, Phase, SwitchingSupervisor

LSB = 1.0 / 320.0


def measured(true_force, rng, noise=1.2e-3, bias_residual=0.0):
    raw = true_force + bias_residual + noise * rng.standard_normal(true_force.size)
    return np.round(raw / LSB) * LSB


def cycle_profile(dt=1e-3):
    """True force of a cycle: zero, a contact rise that overshoots and rings around the
    threshold, loading to 150 mN, hold, unloading through the band, zero."""
    t = np.arange(0, 10, dt)
    f = np.zeros_like(t)
    rise = (t > 1.0) & (t < 1.2)
    f[rise] = 0.1 * (t[rise] - 1.0)                 # 0 -> 20 mN at 0.1 N/s
    ring = (t >= 1.2) & (t < 2.0)
    f[ring] = 0.016 + 0.003 * np.sin(2 * np.pi * 30 * t[ring])   # rings across 15 and 17 mN
    load = (t >= 2.0) & (t < 3.0)
    f[load] = 0.016 + 0.134 * (t[load] - 2.0)
    f[(t >= 3.0) & (t < 8.0)] = 0.150
    unload = (t >= 8.0) & (t < 9.0)
    f[unload] = 0.150 * (9.0 - t[unload])
    phase = np.full(t.size, Phase.APPROACH)
    return t, f, phase


def run(sup, t, f_meas):
    """Drive the supervisor with the task's phase logic (phases follow the mode)."""
    phase = Phase.APPROACH
    switches = []
    for k, fk in enumerate(f_meas):
        if phase is Phase.LOADING and t[k] >= 2.0:
            phase = Phase.HOLD
        if phase is Phase.HOLD and t[k] >= 8.0:
            phase = Phase.UNLOADING
        if sup.update(phase, float(fk)):
            switches.append((t[k], sup.mode))
            phase = Phase.LOADING if sup.mode is Mode.FORCE else Phase.RETRACT
    return switches


@pytest.mark.parametrize('debounce', [1, 2, 3])
def test_exactly_one_switch_each_way_under_seeded_noise(debounce):
    t, f, _ = cycle_profile()
    for seed in range(200):
        rng = np.random.default_rng(seed)
        sup = SwitchingSupervisor(0.015, 0.017, debounce)
        switches = run(sup, t, measured(f, rng))
        assert [m for _, m in switches] == [Mode.FORCE, Mode.POSITION], seed
        t_p2f, t_f2p = switches[0][0], switches[1][0]
        assert 1.0 < t_p2f < 1.3                     # at contact, not before
        assert 8.8 < t_f2p < 9.0                     # during unloading, near 17 mN


def test_no_switch_without_contact():
    rng = np.random.default_rng(1)
    sup = SwitchingSupervisor(0.015, 0.017, 1)
    for fk in measured(np.zeros(100000), rng):
        assert not sup.update(Phase.APPROACH, float(fk))


def test_force_mode_left_at_once_outside_contact_phases():
    sup = SwitchingSupervisor(0.015, 0.017, 3)
    assert sup.update(Phase.APPROACH, 0.02) is False
    sup.update(Phase.APPROACH, 0.02)
    assert sup.update(Phase.APPROACH, 0.02) is True and sup.mode is Mode.FORCE
    assert sup.update(Phase.ABORT, 0.5) is True and sup.mode is Mode.POSITION
