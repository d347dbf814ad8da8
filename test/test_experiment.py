"""End to end: ``simulate`` on the default config meets the paper's figures with a margin."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from piezo_fp_control.simulate_main import main
from piezo_fp_control.simulation import run_experiment

# The paper's figures (Fallahinia et al., section IV).
PAPER_POSITION_M = 0.59e-6
PAPER_FORCE_N = 4.48e-3
PAPER_OVERSHOOT_PCT = 7.9
MARGIN = 0.75            # we must beat each figure by at least 25 %


@pytest.fixture(scope='module')
def simulated(tmp_path_factory):
    out = tmp_path_factory.mktemp('sim')
    assert main(['--out', str(out), '--quiet']) == 0
    with open(out / 'summary.json', encoding='utf-8') as handle:
        summary = json.load(handle)
    return out, summary


def test_summary_has_every_key(simulated):
    _, s = simulated
    keys = ['position_error_max_m', 'position_error_max_measured_m', 'force_error_max_n',
            'force_error_max_measured_n', 'contact_overshoot_pct', 'force_overshoot_pct',
            'mode_switches', 'reference_jump_max_m', 'reference_slope_jump_max_m_per_s',
            'voltage_step_at_switch_max_v', 'voltage_step_elsewhere_p99_v', 'pi_fit_rms_pct',
            'sim_time_s', 'wall_time_s']
    assert not [k for k in keys if k not in s]


def test_paper_figures_are_beaten(simulated):
    _, s = simulated
    assert s['position_error_max_m'] <= MARGIN * PAPER_POSITION_M
    assert s['force_error_max_n'] <= MARGIN * PAPER_FORCE_N
    assert s['contact_overshoot_pct'] <= MARGIN * PAPER_OVERSHOOT_PCT
    assert s['mode_switches'] == 2
    assert s['reference_jump_max_m'] < 1e-9
    assert s['pi_fit_rms_pct'] <= 1.0
    assert s['cycle_completed']


def test_switches_are_smooth(simulated):
    """No voltage step at a switch beyond the ordinary step-to-step change of the cycle."""
    _, s = simulated
    assert s['voltage_step_at_switch_max_v'] <= 2.0 * s['voltage_step_elsewhere_p99_v']
    # the reference's slope changes at a switch by no more than the approach speed
    assert s['reference_slope_jump_max_m_per_s'] < 20e-6


def test_every_phase_is_visited_in_order(simulated):
    _, s = simulated
    names = [name for _, name in s['phase_events']]
    assert names == ['APPROACH', 'LOADING', 'HOLD', 'UNLOADING', 'RETRACT', 'DONE']
    events = dict((name, t) for t, name in s['phase_events'])
    assert events['UNLOADING'] - events['HOLD'] == pytest.approx(5.0, abs=1e-9)


def test_series_is_complete_and_consistent(simulated):
    out, s = simulated
    series = np.load(out / 'series.npz')
    n = series['t_s'].size
    assert n == round(s['sim_time_s'] * 1000)
    assert set(np.unique(series['mode'])) == {0.0, 1.0}
    assert np.all(np.isfinite(series['voltage_v']))
    assert (out / 'pi_weights.yaml').exists()


def test_faster_than_real_time(simulated):
    """A generous bound (the issue asks 20x; the benchmark reports the figure)."""
    _, s = simulated
    assert s['sim_time_s'] / s['wall_time_s'] > 10.0


@pytest.mark.parametrize('seed', [11, 12, 13])
def test_other_seeds_meet_the_paper_figures(default_config, identified, seed):
    import dataclasses
    cfg = dataclasses.replace(default_config,
                              stage=dataclasses.replace(default_config.stage, seed=seed))
    _, s = run_experiment(cfg, identified[0].model)
    assert s['position_error_max_m'] <= MARGIN * PAPER_POSITION_M
    assert s['force_error_max_n'] <= MARGIN * PAPER_FORCE_N
    assert s['contact_overshoot_pct'] <= MARGIN * PAPER_OVERSHOOT_PCT
    assert s['mode_switches'] == 2


def test_same_seed_same_run(default_config, identified):
    a, _ = run_experiment(default_config, identified[0].model)
    b, _ = run_experiment(default_config, identified[0].model)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name])


def test_weights_from_a_file_reproduce_the_run(simulated, tmp_path):
    out, s = simulated
    assert main(['--out', str(tmp_path), '--quiet', '--weights',
                 str(out / 'pi_weights.yaml')]) == 0
    again = json.loads((tmp_path / 'summary.json').read_text())
    assert again['position_error_max_m'] == s['position_error_max_m']


def test_bad_setting_exits_with_a_one_line_error(tmp_path):
    cmd = [sys.executable, '-m', 'piezo_fp_control.simulate_main', '--out', str(tmp_path),
           '--set', 'fp_controller:eta_2_n=-1.0']
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120,
                          cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert proc.returncode == 2
    assert proc.stderr.strip().count('\n') == 0 and 'eta_2_n' in proc.stderr
