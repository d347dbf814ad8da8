"""Shared fixtures: the default configuration and one identified model per session."""

from __future__ import annotations

import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from piezo_fp_control.simulation import load_config, run_identification  # noqa: E402

CONFIG_DIR = os.path.join(ROOT, 'config')


@pytest.fixture(scope='session')
def config_files():
    """The package's default params files."""
    return sorted(os.path.join(CONFIG_DIR, f) for f in os.listdir(CONFIG_DIR)
                  if f.endswith('.yaml'))


@pytest.fixture(scope='session')
def default_config(config_files):
    """The default experiment configuration."""
    return load_config(config_files)


@pytest.fixture(scope='session')
def identified(default_config):
    """(IdentificationResult, voltages, positions) on the default stage."""
    return run_identification(default_config.stage, default_config.identify)
