"""The fault matrix (scripts/fault_matrix.py): the figures of a row from recorded arrays, the
bars, the in-process rows' merge, two DDS rows end to end (structure and finite figures), and
the lockstep rows of a dead, restarted or frozen node held to the issue's bars (``CI_ROWS``).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import types

import numpy as np
import pytest
from rosutil import ROOT, ros_env

sys.path.insert(0, os.path.join(ROOT, 'scripts'))
import fault_matrix as fm  # noqa: E402

DT = 1e-3


# -- pure helpers ---------------------------------------------------------------------------

def test_a_restarted_stage_starts_a_new_run():
    stamps = np.r_[np.arange(5) * DT, np.arange(3) * DT, np.arange(2) * DT]
    np.testing.assert_array_equal(fm.stage_runs(stamps), [0] * 5 + [1] * 3 + [2] * 2)
    assert fm.stage_runs([]).size == 0


def test_voltage_steps_stay_within_a_run_and_count_the_periods_between():
    # run 0: 10, 10.5 (one period), 12.5 two periods later; run 1 restarts at 10 V
    stamps = np.array([0.0, DT, 3 * DT, 0.0, DT])
    volts = np.array([10.0, 10.5, 12.5, 10.0, 10.25])
    steps, periods = fm.voltage_steps(stamps, volts, DT)
    np.testing.assert_allclose(steps, [0.5, 2.0, 0.25])      # not |12.5 - 10| across runs
    np.testing.assert_array_equal(periods, [1, 2, 1])
    assert fm.voltage_steps([0.0], [1.0], DT)[0].size == 0


def test_peak_counts_what_held_at_the_fault_and_came_after():
    t = np.arange(10) * 0.1
    f = np.full(10, 0.15)
    f[2] = 9.0                                   # well before the fault: not counted
    f[7] = 0.2
    assert fm.peak_after(t, f, 0.45) == pytest.approx(0.2)
    f[4] = 0.3                                   # the last sample before the fault held then
    assert fm.peak_after(t, f, 0.45) == pytest.approx(0.3)
    assert fm.peak_after(t, f, 5.0) is None      # nothing came after it


def test_safe_state_is_the_start_of_the_final_contact_free_stretch():
    t = np.arange(8) * 0.1
    f = np.array([0.1, 0.1, 0.0, 0.0, 0.05, 0.0, 0.0, 0.0])   # touches again at 0.4 s
    assert fm.safe_since(t, f) == pytest.approx(t[5])
    assert fm.safe_since(t, np.r_[f[:-1], 0.01]) is None      # in contact at the end
    assert fm.safe_since(t, np.zeros(8)) == pytest.approx(t[0])
    assert fm.safe_since([], []) is None
    # no force, but the tip only leaves the surface (x <= limit) from 0.6 s on: hovering at
    # the object is not retracted
    x = np.array([5.0, 5.0, 4.9, 4.95, 5.0, 4.99, 3.0, 2.0]) * 1e-6
    assert fm.safe_since(t, f, x, 4.0e-6) == pytest.approx(t[6])
    assert fm.safe_since(t, f, x, None) == pytest.approx(t[5])       # no limit: force only


def test_compute_row_from_a_synthetic_record():
    t = np.arange(3000) * DT                     # arrival times, 3 s
    fault_at, safe_at = 1.0, 1.6
    force = np.where(t < fault_at, 0.15, np.clip(0.15 + 0.3 * (t - fault_at), 0.0, None))
    force[t >= 1.3] = np.clip(0.24 - 2.0 * (t[t >= 1.3] - 1.3), 0.0, None)
    force[t >= safe_at] = 0.0
    volts = 40.0 + 0.01 * np.arange(t.size)
    volts[2000] += 3.0                           # one step of 3 V (+ the ramp's 0.01)
    rec = {'truth_t': t, 'truth_f': force, 'applied_stamp': t, 'applied_v': volts}
    row = fm.compute_row(rec, fault_at, fault_at, DT)
    assert row['peak_force_n'] == pytest.approx(force[t >= fault_at].max())
    assert row['max_voltage_step_v'] == pytest.approx(3.0 + 0.01)
    assert row['max_voltage_step_per_period_v'] == pytest.approx(3.0 + 0.01)
    assert row['max_sample_gap_periods'] == 1
    first_zero = t[np.flatnonzero(force > 0)[-1] + 1]
    assert row['reaction_s'] == pytest.approx(first_zero - fault_at)
    assert fm.compute_row(rec, fault_at, None, DT)['reaction_s'] is None   # never came back


def test_reaction_limit_is_twice_detection_plus_retraction():
    detection, f_d, k, speed = 0.1, 0.2, 400.0, 1e-3
    assert fm.reaction_limit_s(detection, f_d, k, speed) == pytest.approx(
        2 * (detection + f_d / k / speed))


def _good_row(**kw):
    row = {'peak_force_n': 0.150, 'slew_limit_v_per_sample': 0.5,
           'max_voltage_step_per_period_v': 0.2, 'reaction_s': 0.4,
           'outcome': 'aborted: command source lost'}
    row.update(kw)
    return row


@pytest.mark.parametrize('change, words', [
    ({}, None),
    ({'peak_force_n': 0.2}, 'peak true force'),
    ({'peak_force_n': None}, 'no ground truth'),
    ({'slew_limit_v_per_sample': None}, 'no slew limit'),
    ({'max_voltage_step_per_period_v': 0.6}, 'voltage step'),
    ({'reaction_s': None}, 'not out of contact'),
    ({'reaction_s': 1.5}, 'out of contact after'),
    ({'outcome': None}, 'no outcome'),
    ({'outcome': 'completed'}, 'completed'),
    ({'reaction_s': None, 'stage_back': False}, 'did not run again'),
])
def test_each_bar_missed_gives_its_reason(change, words):
    why = fm.judge(_good_row(**change), 'abort', True, 0.165, 1.0)
    if words is None:
        assert why == []
    else:
        assert len(why) == 1 and words in why[0], why


def test_outcome_rules():
    assert fm.judge(_good_row(outcome='completed'), 'complete', False, 0.165, 1.0) == []
    assert fm.judge(_good_row(outcome='aborted: x'), 'complete', False, 0.165, 1.0)
    assert fm.judge(_good_row(outcome='completed'), 'any', False, 0.165, 1.0) == []
    assert fm.judge(_good_row(reaction_s=5.0), 'any', False, 0.165, 1.0) == []  # no bound
    seen = 'completed; faults seen: a second command publisher'
    assert fm.judge(_good_row(outcome=seen), 'named', False, 0.165, 1.0) == []
    assert fm.judge(_good_row(outcome=seen), 'abort', True, 0.165, 1.0)   # a lost member
    assert fm.judge(_good_row(outcome='completed'), 'named', False, 0.165, 1.0)
    assert fm.judge({'outcome': 'exit 2'}, 'exit2', False, 0.165, 1.0) == []
    assert fm.judge({'outcome': 'running: the file was accepted'}, 'exit2', False, 0.165, 1.0)


def test_the_matrix_has_the_issue_rows_and_each_one_is_consistent():
    ids = [s.fault for s in fm.FAULTS]
    assert len(ids) == len(set(ids))
    for fault in ('kill_controller_in_hold', 'kill_compensator_in_hold_and_restart',
                  'kill_stage_in_hold_and_restart', 'freeze_controller_2s',
                  'freeze_compensator_2s', 'freeze_stage_2s', 'rogue_voltage_second_publisher',
                  'rogue_voltage_out_of_range', 'cpu_hog_realtime', 'params_file_typo'):
        assert fault in ids, fault
    for spec in fm.FAULTS:
        assert spec.outcome_rule in ('abort', 'named', 'complete', 'any', 'exit2'), spec
        if spec.action in ('kill', 'kill_restart', 'freeze') and spec.target in fm.LOOP:
            assert spec.layout == f'apart:{spec.target}', spec   # alone in its process
            assert spec.outcome_rule == 'abort' and spec.retract, spec


# -- in-process rows ----------------------------------------------------------------------

def test_inprocess_rows_are_merged_and_judged(monkeypatch):
    def run(fault_id, cfg, model):
        if fault_id == 'broken':
            raise RuntimeError('boom')
        row = {'peak_force_n': 0.151, 'max_voltage_step_v': 0.1,
               'slew_limit_v_per_sample': 0.5, 'reaction_s': 0.3, 'outcome': 'aborted: x'}
        if fault_id == 'own_bars':
            row.update(bars_ok=False, why=['its own reason'])
        return row
    fake = types.ModuleType('piezo_fp_control.faults')
    fake.INPROCESS_FAULTS = ('plain', 'own_bars', 'broken')
    fake.run_inprocess_fault = run
    import piezo_fp_control
    monkeypatch.setitem(sys.modules, 'piezo_fp_control.faults', fake)
    monkeypatch.setattr(piezo_fp_control, 'faults', fake, raising=False)
    assert fm.inprocess_module()[0] is fake
    ctx = types.SimpleNamespace(f_d_n=0.150, force_limit_n=1.0)
    rows = {r['fault']: r for r in fm.run_inprocess_rows(list(fake.INPROCESS_FAULTS), None,
                                                           None, ctx)}
    assert rows['plain']['bars_ok'] and rows['plain']['clock'] == 'in-process'
    assert rows['own_bars']['why'] == ['its own reason'] and not rows['own_bars']['bars_ok']
    assert not rows['broken']['bars_ok'] and 'boom' in rows['broken']['why'][0]


def test_without_the_module_the_rows_are_skipped_with_a_reason(monkeypatch):
    import piezo_fp_control
    monkeypatch.setitem(sys.modules, 'piezo_fp_control.faults', None)   # import fails
    monkeypatch.delattr(piezo_fp_control, 'faults', raising=False)
    module, why = fm.inprocess_module()
    assert module is None and 'absent' in why


# -- the command line, and two DDS rows end to end ----------------------------------------

def _script(*args, timeout=300):
    env = ros_env()
    env['PIEZO_SKIP_SETUP'] = '1'                 # run_tests.sh installed the package
    return subprocess.run(['bash', os.path.join(ROOT, 'scripts', 'fault_matrix.sh'), *args],
                          env=env, capture_output=True, text=True, timeout=timeout)


def test_list_and_bad_input():
    proc = _script('--list')
    assert proc.returncode == 0, proc.stderr
    for spec in fm.FAULTS:
        assert spec.fault in proc.stdout
    assert _script('--out', '/nonexistent/x', '--only', 'no_such_fault').returncode == 2
    assert _script('--only', 'params_file_typo').returncode == 2           # no --out


@pytest.fixture(scope='module')
def two_rows(tmp_path_factory):
    out = tmp_path_factory.mktemp('faults')
    domain = int(ros_env()['ROS_DOMAIN_ID'])
    domains = os.environ.get('FAULT_MATRIX_TEST_DOMAINS', f'{domain}-{domain}')
    proc = _script('--out', str(out), '--only', 'params_file_typo,rogue_voltage_out_of_range',
                   '--domains', domains, '--attempts', '1')
    assert proc.returncode in (0, 3), proc.stdout[-3000:] + proc.stderr[-3000:]
    every = json.loads((out / 'faults.json').read_text())
    # an id may name an in-process row too (piezo_fp_control.faults): the DDS rows here
    rows = {r['fault']: r for r in every if r.get('clock') != 'in-process'}
    return out, proc, rows, every


def test_rows_have_the_figures_and_the_verdict(two_rows):
    out, proc, rows, every = two_rows
    assert set(rows) == {'params_file_typo', 'rogue_voltage_out_of_range'}
    for r in every:
        for key in ('fault', 'peak_force_n', 'max_voltage_step_v', 'slew_limit_v_per_sample',
                    'reaction_s', 'outcome', 'bars_ok', 'why', 'clock'):
            assert key in r, (r['fault'], key)
        assert r['bars_ok'] is (not r['why'])
        assert r['fault'] in proc.stdout                          # the table
    assert proc.returncode == (0 if all(r['bars_ok'] for r in every) else 3)


def test_params_row_says_how_the_node_took_the_file(two_rows):
    _, _, rows, _ = two_rows
    r = rows['params_file_typo']
    assert r['outcome'] == 'running: the file was accepted' or r['outcome'].startswith('exit ')
    assert r['bars_ok'] is (r['outcome'] == 'exit 2')


def test_rogue_row_figures_are_finite(two_rows):
    out, _, rows, _ = two_rows
    r = rows['rogue_voltage_out_of_range']
    assert r['clock'] in ('realtime', 'lockstep'), r.get('note')
    for key in ('peak_force_n', 'max_voltage_step_v', 'max_voltage_step_per_period_v'):
        assert math.isfinite(r[key]), key
    assert r['peak_force_n'] >= 0.0 and r['max_voltage_step_v'] >= 0.0
    assert r['slew_limit_v_per_sample'] is None or math.isfinite(r['slew_limit_v_per_sample'])
    if r['outcome'] is not None:                 # the cycle ended: the tip is out of contact
        assert math.isfinite(r['reaction_s']) and r['reaction_s'] >= 0.0
    assert r['rogue_sent'] > 0                   # the fault was injected
    assert (out / r['logs'] / 'record.npz').exists()


def test_a_step_the_stage_reports_beyond_the_slew_limit_misses_the_bar():
    row = {'peak_force_n': 0.1, 'slew_limit_v_per_sample': 0.15,
           'max_voltage_step_per_period_v': 0.1, 'reaction_s': 0.5, 'outcome': 'aborted: x'}
    assert fm.judge(dict(row, stage_max_step_v=0.15), 'abort', True, 0.165, 1.0) == []
    why = fm.judge(dict(row, stage_max_step_v=0.3), 'abort', True, 0.165, 1.0)
    assert len(why) == 1 and 'the stage applied a step of 0.3 V' in why[0]


#: DDS rows that CI runs whole and holds to the issue's bars: the processes that die, restart
#: and freeze, in lockstep (deterministic on any host: the stage waits for each command for
#: its command timeout of wall time, then trips; the real-time rows need a quiet host, see
#: LINKED_RATE_HZ, and run in scripts/fault_matrix.sh)
CI_ROWS = ('kill_compensator_in_hold_and_restart', 'kill_stage_in_hold_and_restart',
           'freeze_controller_2s')


@pytest.fixture(scope='module')
def lockstep_rows(tmp_path_factory):
    out = tmp_path_factory.mktemp('faults_lockstep')
    domain = int(ros_env()['ROS_DOMAIN_ID'])
    domains = os.environ.get('FAULT_MATRIX_TEST_DOMAINS', f'{domain}-{domain}')
    proc = _script('--out', str(out), '--only', ','.join(CI_ROWS), '--domains', domains,
                   '--clock', 'lockstep', timeout=600)
    assert proc.returncode in (0, 3), proc.stdout[-3000:] + proc.stderr[-3000:]
    every = json.loads((out / 'faults.json').read_text())
    return {r['fault']: r for r in every if r.get('clock') != 'in-process'}, proc


@pytest.mark.parametrize('fault', CI_ROWS)
def test_a_dead_frozen_or_restarted_node_meets_the_bars(lockstep_rows, fault):
    rows, proc = lockstep_rows
    row = rows[fault]
    assert row['clock'] == 'lockstep', row.get('note')
    assert row['bars_ok'], (row['why'], row.get('note'), proc.stdout[-2000:])
    assert row['outcome'].startswith('aborted: ')
    assert row['stage_max_step_v'] is None or \
        row['stage_max_step_v'] <= row['slew_limit_v_per_sample'] * (1 + 1e-9)
