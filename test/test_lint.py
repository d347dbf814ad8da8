"""The ament linters' checks (flake8 + pep257 settings) through ruff; see ruff.toml."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_ruff_clean():
    exe = shutil.which('ruff') or os.path.join(os.path.dirname(sys.executable), 'ruff')
    if not os.path.exists(exe):
        pytest.fail('ruff is not installed: scripts/run_tests.sh installs it')
    proc = subprocess.run([exe, 'check', '--output-format', 'concise', ROOT],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
