"""The dependencies are pinned: every requirement has the tested version in constraints.txt,
and the environment that runs the tests has exactly those versions."""

from __future__ import annotations

import importlib.metadata
import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _lines(name: str) -> list[str]:
    with open(os.path.join(ROOT, 'scripts', name), encoding='utf-8') as handle:
        return [ln.split('#')[0].strip() for ln in handle if ln.split('#')[0].strip()]


def _norm(name: str) -> str:
    return re.sub(r'[-_.]+', '-', name).lower()


def pins() -> dict[str, str]:
    out = {}
    for line in _lines('constraints.txt'):
        name, sep, version = line.partition('==')
        assert sep, f'constraints.txt: {line!r} is not pinned with =='
        out[_norm(name)] = version
    return out


def test_every_requirement_is_pinned():
    pinned = pins()
    for line in _lines('requirements.txt'):
        name = _norm(re.split(r'[\[<>=!~ ]', line)[0])
        assert name in pinned, f'{name} has no version in scripts/constraints.txt'


def test_the_environment_has_the_pinned_versions():
    wrong = {}
    for name, version in pins().items():
        try:
            got = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            wrong[name] = (version, None)
            continue
        if got != version:
            wrong[name] = (version, got)
    assert not wrong, f'installed versions differ from scripts/constraints.txt: {wrong}'


def test_setup_installs_under_the_pins():
    with open(os.path.join(ROOT, 'scripts', 'setup_venv.sh'), encoding='utf-8') as handle:
        text = handle.read()
    assert 'constraints.txt' in text and '-c "$pins"' in text
