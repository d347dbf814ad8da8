"""stage_report on simulate's output: the same figures, every key a record can give, the
run's own parameters, the figures and a page that shows them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from piezo_fp_control.report import engagements, NOT_FROM_BAG
from piezo_fp_control.report import main as report_main
from piezo_fp_control.simulate_main import main as simulate_main


@pytest.fixture(scope='module')
def reported(tmp_path_factory):
    out = tmp_path_factory.mktemp('run')
    assert simulate_main(['--out', str(out), '--quiet']) == 0
    assert report_main(['--series', str(out / 'series.npz'), '--identification',
                        str(out / 'identification.npz'), '--out', str(out / 'report')]) == 0
    run = json.loads((out / 'summary.json').read_text())
    rep = json.loads((out / 'report' / 'summary.json').read_text())
    return out, run, rep


def test_the_report_has_every_key_a_record_can_give_and_the_same_values(reported):
    _, run, rep = reported
    missing = [k for k in run if k not in rep and k not in NOT_FROM_BAG]
    assert not missing
    differ = [k for k in run if k in rep and k != 'provenance' and rep[k] != run[k]]
    assert not differ
    assert rep['provenance']['params_sha256'] == run['provenance']['params_sha256']


def test_the_report_takes_the_runs_parameters_not_its_defaults(reported, tmp_path):
    out, _, _ = reported
    text = (out / 'params.yaml').read_text().replace('f_p2f_n: 0.015', 'f_p2f_n: 0.02')
    (tmp_path / 'series.npz').write_bytes((out / 'series.npz').read_bytes())
    (tmp_path / 'params.yaml').write_text(text)
    assert report_main(['--series', str(tmp_path / 'series.npz'), '--out',
                        str(tmp_path / 'report')]) == 0
    rep = json.loads((tmp_path / 'report' / 'summary.json').read_text())
    assert rep['report_settings']['f_p2f_n'] == 0.02


def test_figures_and_a_page_that_shows_them(reported):
    out, _, _ = reported
    page = (out / 'report' / 'index.html').read_text()
    for name in ('position', 'force', 'errors', 'hysteresis'):
        for ext in ('png', 'svg'):
            assert (out / 'report' / f'{name}.{ext}').stat().st_size > 1000
        assert f'src="{name}.png"' in page
    for words in ('force error max, force mode', 'noise floor', 'fp_controller',
                  'params_sha256'):
        assert words in page, words


def test_a_play_operator_engages_after_a_reversal_of_twice_its_threshold():
    v = np.concatenate([np.linspace(0, 100, 101), np.linspace(99, 0, 100)])
    k = engagements(v, [0.0, 10.0])
    assert list(v[k]) == [11.0, 79.0]    # from rest at 0 it moves past 10; down from 100, below 80
