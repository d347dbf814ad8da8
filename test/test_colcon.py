"""``colcon build`` produces a correct ament_python install (what ``ros2 run`` needs)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest
from rosutil import ROOT

EXES = ('nanocube_sim', 'pi_compensator', 'fp_controller', 'cell_task', 'pi_identify',
        'run_monitor', 'fp_stack', 'simulate', 'param_tool')


def test_colcon_build_layout(tmp_path):
    colcon = os.path.join(os.path.dirname(sys.executable), 'colcon')
    if not os.path.exists(colcon):
        colcon = shutil.which('colcon')
    if colcon is None:
        pytest.fail('colcon is not installed: scripts/run_tests.sh installs it')
    src = tmp_path / 'src'
    src.mkdir()
    os.symlink(ROOT, src / 'piezo_fp_control')
    proc = subprocess.run([colcon, 'build', '--base-paths', str(src), '--build-base',
                           str(tmp_path / 'build'), '--install-base', str(tmp_path / 'install')],
                          capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    inst = tmp_path / 'install' / 'piezo_fp_control'
    for exe in EXES:
        assert (inst / 'lib' / 'piezo_fp_control' / exe).is_file(), exe
    share = inst / 'share'
    assert (share / 'ament_index' / 'resource_index' / 'packages' / 'piezo_fp_control').is_file()
    assert (share / 'piezo_fp_control' / 'package.xml').is_file()
    for cfg in ('common.yaml', 'nanocube_sim.yaml', 'fp_controller.yaml', 'cell_task.yaml',
                'pi_compensator.yaml', 'pi_identify.yaml'):
        assert (share / 'piezo_fp_control' / 'config' / cfg).is_file(), cfg
