"""``simulate --sweep`` on a tiny grid: its rows are single ``simulate`` runs, its CSVs have
the table's columns.

The cycle and the identification are shortened (--set) so the test is quick; the sweep and
the single run get the same settings, so the comparison is exact.
"""

from __future__ import annotations

import csv
import json

import pytest

from piezo_fp_control import sweep
from piezo_fp_control.errors import ConfigError
from piezo_fp_control.simulate_main import main

#: A short cycle and a short identification, the same for the sweep and the single runs.
SHORT = ['--set', 'cell_task:hold_s=0.3', '--set', 'pi_identify:cycles=3']
PRESET, SEED = 'paper_spring', 5


def _read(path):
    with open(path, newline='', encoding='utf-8') as handle:
        reader = csv.reader(handle)
        head = next(reader)
        return head, [dict(zip(head, row)) for row in reader]


@pytest.fixture(scope='module')
def swept(tmp_path_factory):
    """1 preset x 1 seed x 2 speeds, on 2 worker processes."""
    out = tmp_path_factory.mktemp('sweep')
    status = main(['--sweep', '--presets', PRESET, '--seeds', str(SEED),
                   '--speeds-um-per-s', '20,100', '--jobs', '2', '--out', str(out),
                   '--quiet'] + SHORT)
    return out, status


def test_the_csvs_have_the_columns(swept):
    out, status = swept
    assert status in (0, 3)
    head, rows = _read(out / 'sweep_runs.csv')
    assert tuple(head) == sweep.RUN_COLUMNS and len(rows) == 2
    head, table = _read(out / 'sweep.csv')
    assert tuple(head) == sweep.TABLE_COLUMNS and len(table) == 2
    assert [float(r['approach_speed_um_per_s']) for r in table] == pytest.approx([20, 100])
    for entry in table:
        assert entry['seeds'] == '1'


@pytest.mark.parametrize('speed_um_per_s', [100])
def test_a_row_is_a_single_simulate_run(swept, tmp_path, speed_um_per_s):
    out, _ = swept
    _, rows = _read(out / 'sweep_runs.csv')
    row = next(r for r in rows if float(r['approach_speed_um_per_s']) == speed_um_per_s)
    main(['--object', PRESET, '--seed', str(SEED), '--set',
          f'cell_task:approach_speed_m_per_s={speed_um_per_s}e-6', '--out', str(tmp_path),
          '--quiet'] + SHORT)
    with open(tmp_path / 'summary.json', encoding='utf-8') as handle:
        s = json.load(handle)
    # the CSV holds each float's repr: the same double, so the comparison is exact
    assert float(row['position_error_um']) == s['position_error_max_m'] * 1e6
    assert float(row['force_error_hold_mN']) == s['force_error_max_n'] * 1e3
    assert float(row['force_error_force_mode_mN']) == s['force_error_force_mode_max_n'] * 1e3
    assert float(row['contact_overshoot_pct']) == s['contact_overshoot_pct']
    assert int(row['mode_switches']) == s['mode_switches']
    assert row['outcome'] == s['outcome']
    assert float(row['sim_time_s']) == s['sim_time_s']


def test_the_coverage_hook_counts_truths_inside_the_intervals():
    doc = {'parameters': {'a': {'value': 1.0, 'ci95': [0.9, 1.1], 'truth': 1.05},
                          'b': {'value': 2.0, 'ci95': [1.9, 2.1], 'truth': 2.5},
                          'c': {'value': 3.0, 'ci95': [2.9, 3.1]}}}
    assert sweep.coverage_of(doc) == (1, 2)


def test_the_table_takes_the_worst_seed_and_counts_outcomes():
    base = {'preset': 'p', 'approach_speed_um_per_s': 20.0, 'position_error_um': 0.1,
            'force_error_hold_mN': 1.0, 'force_error_force_mode_mN': 2.0,
            'contact_overshoot_pct': 3.0, 'mode_switches': 2, 'outcome': 'completed',
            'within_bars': True, 'ci_covered': 3, 'ci_fitted': 4}
    worse = dict(base, position_error_um=0.2, contact_overshoot_pct=9.0, within_bars=False,
                 outcome='aborted: x', mode_switches=1, ci_covered=4)
    (entry,) = sweep.aggregate([base, worse])
    assert entry['seeds'] == 2 and entry['position_error_um'] == 0.2
    assert entry['contact_overshoot_pct'] == 9.0 and entry['mode_switches'] == '1/2'
    assert entry['completed'] == 1 and entry['within_bars'] == 1
    assert entry['ci_coverage_pct'] == pytest.approx(100.0 * 7 / 8)
    other = dict(base, preset='q', ci_covered=1, ci_fitted=4)
    assert 'CI cover over every fit: 8 of 12 95 % intervals hold their truth (66.7 %' in \
        sweep.format_table(sweep.aggregate([base, worse, other]))
    assert '-' in sweep.format_table(sweep.aggregate([dict(base, ci_fitted=None)]))


@pytest.mark.parametrize('text, seeds', [('1-3', (1, 2, 3)), ('7,11,12', (7, 11, 12)),
                                         ('1-2,2,5', (1, 2, 5))])
def test_seed_lists(text, seeds):
    assert sweep.parse_seeds(text) == seeds


@pytest.mark.parametrize('args', [['--seeds', 'x'], ['--speeds-um-per-s', '0'],
                                  ['--object', PRESET], ['--presets', 'no_such_object'],
                                  ['--jobs', '0']])
def test_bad_sweep_input_exits_2(args, tmp_path, capsys):
    assert main(['--sweep', '--seeds', '1', '--out', str(tmp_path)] + args) == 2
    assert 'simulate: error:' in capsys.readouterr().err
    with pytest.raises(ConfigError):
        sweep.parse_seeds('')
