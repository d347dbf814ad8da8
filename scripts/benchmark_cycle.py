"""Benchmark of whole real-time cycles: what the loop's timing does to the figures.

For each configuration (``one``: the inner loop in one process, the documented real-time
configuration; ``separate``: every node its own process), each control rate and each load
(``quiet``; ``busy``: one core kept busy by a spinning process for the whole run), runs
``scripts/run_experiment.sh --realtime`` and prints one row: its exit status and outcome, the
stage's late fraction and command latency over the run, the accuracy figures and the peak
true force. The first run identifies the hysteresis; the others reuse it. Columns: pos um = true
position error over position mode, F mN = true force error over force mode, Fhold = the same
in the hold, ovs % = contact overshoot over the dwell, start = start-up excursion in nm, peak
= the true peak force; latency = sample out to its command in, over the whole run.

Usage::

    scripts/benchmark_realtime.sh --cycles-only     # or, directly:
    .venv/bin/python scripts/benchmark_cycle.py [--configs one,separate] [--rates 500,1000]
        [--loads quiet,busy] [--runs 1] [--out out/benchmark_cycle] [--json FILE]

Every process started here is stopped by its PID (the CPU hog included), whatever happens.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
F_D = 0.150


def run_cycle(out: str, config: str, rate: float, reuse: str | None, timeout_s: int) -> dict:
    """One ``run_experiment.sh --realtime``; returns its summary with the exit status."""
    cmd = ['bash', os.path.join(ROOT, 'scripts', 'run_experiment.sh'), '--realtime',
           '--out', out, '--rate', f'{rate:g}', '--timeout', str(timeout_s)]
    if config == 'separate':
        cmd.append('--separate-processes')
    if reuse:
        cmd += ['--reuse-identification', reuse]
    env = dict(os.environ, PIEZO_SKIP_SETUP='1')
    t0 = time.monotonic()
    proc = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          text=True, timeout=timeout_s + 120)
    path = os.path.join(out, 'summary.json')
    summary = {}
    if os.path.exists(path):
        with open(path, encoding='utf-8') as handle:
            summary = json.load(handle)
    summary['exit_status'] = proc.returncode
    summary['wall_s'] = time.monotonic() - t0
    if proc.returncode not in (0, 3):
        summary['log_tail'] = proc.stdout[-2000:]
    return summary


def row(config: str, rate: float, load: str, s: dict) -> dict:
    """The figures of one run, in SI units."""
    loop = s.get('stage_loop', {})
    samples = loop.get('samples') or 0
    late = loop.get('late_commands')
    return {
        'config': config, 'rate_hz': rate, 'load': load, 'exit': s.get('exit_status'),
        'outcome': s.get('outcome', 'no summary'),
        'late_fraction': (late / samples) if samples and late is not None else None,
        'latency_p50_s': loop.get('latency_p50_s'), 'latency_p99_s': loop.get('latency_p99_s'),
        'position_error_max_m': s.get('position_error_max_m'),
        'force_error_force_mode_max_n': s.get('force_error_force_mode_max_n'),
        'force_error_max_n': s.get('force_error_max_n'),
        'startup_position_excursion_m': s.get('startup_position_excursion_m'),
        'contact_overshoot_pct': s.get('contact_overshoot_pct'),
        'mode_switches': s.get('mode_switches'),
        'peak_force_n': s.get('peak_force_n'),
    }


def _f(value, scale=1.0, fmt='.3g') -> str:
    if value is None or isinstance(value, str):
        return '-'
    return format(value * scale, fmt)


def table(rows: list[dict]) -> str:
    """The rows as a fixed-width table."""
    head = (f'{"config":9s} {"rate":>5s} {"load":5s} {"exit":>4s} {"late %":>7s} '
            f'{"p50 ms":>7s} {"p99 ms":>7s} {"pos um":>7s} {"F mN":>6s} {"Fhold":>6s} '
            f'{"ovs %":>6s} {"start":>6s} '
            f'{"sw":>2s} {"peak mN":>7s}  outcome')
    lines = [head]
    for r in rows:
        lines.append(
            f'{r["config"]:9s} {r["rate_hz"]:5.0f} {r["load"]:5s} {r["exit"]!s:>4s} '
            f'{_f(r["late_fraction"], 100):>7s} {_f(r["latency_p50_s"], 1e3):>7s} '
            f'{_f(r["latency_p99_s"], 1e3):>7s} {_f(r["position_error_max_m"], 1e6):>7s} '
            f'{_f(r["force_error_force_mode_max_n"], 1e3):>6s} '
            f'{_f(r["force_error_max_n"], 1e3):>6s} {_f(r["contact_overshoot_pct"]):>6s} '
            f'{_f(r["startup_position_excursion_m"], 1e9):>6s} '
            f'{_f(r["mode_switches"], 1, "d") if r["mode_switches"] is not None else "-":>2s} '
            f'{_f(r["peak_force_n"], 1e3, ".1f"):>7s}  {r["outcome"][:70]}')
    return '\n'.join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns 0 when every run ended as the bars demand (see the README)."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--configs', default='one,separate')
    ap.add_argument('--rates', default='500,1000')
    ap.add_argument('--loads', default='quiet,busy')
    ap.add_argument('--runs', type=int, default=1, help='runs of each combination')
    ap.add_argument('--out', default=os.path.join(ROOT, 'out', 'benchmark_cycle'))
    ap.add_argument('--timeout', type=int, default=300, help='per run [s]')
    ap.add_argument('--json', metavar='FILE', help='also write the rows to FILE')
    opts = ap.parse_args(argv)
    rows, reuse = [], None
    for load in opts.loads.split(','):
        for config in opts.configs.split(','):
            for rate in (float(r) for r in opts.rates.split(',')):
                for i in range(opts.runs):
                    out = os.path.join(opts.out, f'{config}_{rate:g}_{load}_{i}')
                    hog = None
                    if load == 'busy':
                        hog = subprocess.Popen([sys.executable, '-c', 'while True: pass'])
                    try:
                        s = run_cycle(out, config, rate, reuse, opts.timeout)
                    finally:
                        if hog is not None:
                            hog.kill()
                            hog.wait()
                    if reuse is None and os.path.exists(os.path.join(out, 'pi_weights.yaml')):
                        reuse = out
                    rows.append(row(config, rate, load, s))
                    print(table(rows[-1:]).splitlines()[-1], flush=True)
    print()
    print(table(rows))
    bad = [r for r in rows if r['peak_force_n'] is not None and r['peak_force_n'] > 1.1 * F_D]
    wrong = [r for r in rows if r['exit'] == 0 and r['outcome'] != 'completed']
    print(f'\nruns: {len(rows)}, completed within the figures (exit 0): '
          f'{sum(r["exit"] == 0 for r in rows)}, aborted/refused (exit 3): '
          f'{sum(r["exit"] == 3 for r in rows)}, true force above 1.1 F_d: {len(bad)}')
    if opts.json:
        with open(opts.json, 'w', encoding='utf-8') as handle:
            json.dump(rows, handle, indent=2)
    return 1 if bad or wrong or any(r['exit'] not in (0, 3) for r in rows) else 0


if __name__ == '__main__':
    sys.exit(main())
