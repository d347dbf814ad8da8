"""Helpers for tests that start nodes as processes: own ROS_DOMAIN_ID, local discovery,
every process stopped by its PID."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIG = os.path.join(ROOT, 'config')
BIN = os.path.dirname(sys.executable)
_next = [0]


def ros_env(domain: int | None = None) -> dict:
    """Environment for a test run with its own domain."""
    env = dict(os.environ)
    if domain is None:
        _next[0] += 1
        domain = 120 + (os.getpid() * 7 + _next[0]) % 100
    env['ROS_DOMAIN_ID'] = str(domain)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['PYTHONUNBUFFERED'] = '1'
    # Killed processes leave shared-memory ports behind that can swallow a later
    # participant's samples; the tests use loopback UDP only.
    env['FASTDDS_BUILTIN_TRANSPORTS'] = 'UDPv4'
    return env


def exe(name: str) -> str:
    """The console script of the venv."""
    return os.path.join(BIN, name)


def params(*names: str) -> list[str]:
    """``--params-file`` arguments for config files (common.yaml first)."""
    out = ['--params-file', os.path.join(CONFIG, 'common.yaml')]
    for n in names:
        out += ['--params-file', n if os.path.isabs(n) else os.path.join(CONFIG, n)]
    return out


class Procs:
    """Processes started by a test; all stopped (SIGINT, then SIGKILL) by PID at the end."""

    def __init__(self, env: dict):
        self.env = env
        self.procs: list[subprocess.Popen] = []

    def start(self, name: str, *args: str, log=None) -> subprocess.Popen:
        p = subprocess.Popen([exe(name), *args], env=self.env, stdout=log or subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True)
        self.procs.append(p)
        return p

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        deadline = time.monotonic() + 5
        for p in self.procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()
