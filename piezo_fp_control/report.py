"""``stage_report``: figures and summary of a run, from its bag or from ``simulate``'s output.

Figures (PNG and SVG, um and mN on the axes, phases and force mode shaded), after the
paper's Fig. 9 and 10:

* ``position``: position and its reference vs time;
* ``force``: contact force and its reference vs time;
* ``errors``: position tracking error (free motion) and force error (contact);
* ``hysteresis``: voltage -> displacement before compensation (identification data) and
  commanded -> actual displacement after it (the experiment).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

from .metrics import compute_summary
from .supervisor import Mode, Phase

__all__ = ['main', 'make_figures', 'load_run']

PHASE_COLOURS = {Phase.APPROACH: '#dbe9f6', Phase.LOADING: '#fde4cf', Phase.HOLD: '#f9d3d3',
                 Phase.UNLOADING: '#e6dbf3', Phase.RETRACT: '#d9f0d9'}


def load_run(bag: str | None, series_path: str | None):
    """(series, events) from a bag or a series.npz (+ summary.json beside it)."""
    if bag:
        from .bagtools import read_series
        return read_series(bag)
    data = np.load(series_path)
    series = {k: data[k] for k in data.files}
    events = []
    summary = os.path.join(os.path.dirname(os.path.abspath(series_path)), 'summary.json')
    if os.path.exists(summary):
        with open(summary, encoding='utf-8') as handle:
            events = [tuple(e) for e in json.load(handle).get('phase_events', [])]
    return series, events


def _shade(ax, series, events, label: bool):
    t = series['t_s']
    ends = [e[0] for e in events[1:]] + [t[-1]]
    for (start, name), end in zip(events, ends):
        phase = Phase[name]
        if phase in PHASE_COLOURS:
            ax.axvspan(start, end, color=PHASE_COLOURS[phase], lw=0, zorder=0)
            if label:
                ax.text(0.5 * (start + end), 1.01, name.lower(), ha='center', va='bottom',
                        transform=ax.get_xaxis_transform(), fontsize=8)
    force = series['mode'] == Mode.FORCE
    if np.any(force):
        edges = np.flatnonzero(np.diff(np.concatenate([[0], force.astype(int), [0]])))
        for a, b in zip(edges[::2], edges[1::2]):
            ax.axvspan(t[a], t[min(b, t.size - 1)], ymin=0.0, ymax=0.03, color='k', lw=0,
                       zorder=1)


def _save(fig, out: str, name: str) -> list[str]:
    paths = []
    for ext in ('png', 'svg'):
        path = os.path.join(out, f'{name}.{ext}')
        fig.savefig(path, dpi=130, bbox_inches='tight')
        paths.append(path)
    return paths


def make_figures(series, events, out: str, identification=None, stiffness=1.75e5) -> list[str]:
    """Write the four figures into ``out``; returns their paths."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    os.makedirs(out, exist_ok=True)
    t = series['t_s']
    paths = []
    note = 'shaded: phases; black bar: force control'

    fig, ax = plt.subplots(figsize=(9, 3.6))
    _shade(ax, series, events, True)
    ax.plot(t, series['x_true_m'] * 1e6, 'C0', lw=1.4, label='position (true)')
    ax.plot(t, series['x_ref_m'] * 1e6, 'C3--', lw=1.0, label='reference')
    ax.set(xlabel='time [s]', ylabel='position [µm]', xlim=(t[0], t[-1]))
    ax.legend(loc='lower center', fontsize=8, title=note, title_fontsize=7)
    ax.grid(alpha=0.3)
    paths += _save(fig, out, 'position')
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(9, 3.6))
    _shade(ax, series, events, True)
    ax.plot(t, series['f_meas_n'] * 1e3, color='0.6', lw=0.5, label='force (sensor)')
    ax.plot(t, series['f_true_n'] * 1e3, 'C0', lw=1.4, label='force (true)')
    contact = np.isin(series['phase'], (Phase.LOADING, Phase.HOLD, Phase.UNLOADING))
    ref = np.where(contact & (series['mode'] == Mode.FORCE), series['f_ref_n'] * 1e3, np.nan)
    ax.plot(t, ref, 'C3--', lw=1.0, label='reference')
    ax.set(xlabel='time [s]', ylabel='force [mN]', xlim=(t[0], t[-1]))
    ax.legend(loc='upper left', fontsize=8, title=note, title_fontsize=7)
    ax.grid(alpha=0.3)
    paths += _save(fig, out, 'force')
    plt.close(fig)

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 5.4), sharex=True)
    free = np.isin(series['phase'], (Phase.APPROACH, Phase.RETRACT)) & \
        (series['mode'] == Mode.POSITION)
    hold = np.isin(series['phase'], (Phase.LOADING, Phase.HOLD, Phase.UNLOADING)) & \
        (series['mode'] == Mode.FORCE)
    for ax in (a1, a2):
        _shade(ax, series, events, ax is a1)
        ax.grid(alpha=0.3)
    a1.plot(t, np.where(free, (series['x_ref_m'] - series['x_true_m']) * 1e6, np.nan), 'C0',
            lw=0.8)
    a1.set(ylabel='position error [µm]')
    a2.plot(t, np.where(hold, (series['f_ref_n'] - series['f_true_n']) * 1e3, np.nan), 'C1',
            lw=0.8)
    a2.set(xlabel='time [s]', ylabel='force error [mN]', xlim=(t[0], t[-1]))
    paths += _save(fig, out, 'errors')
    plt.close(fig)

    fig, (b1, b2) = plt.subplots(1, 2, figsize=(9, 4))
    if identification is not None:
        v, y = identification
        ok = np.isfinite(y)
        b1.plot(v[ok], y[ok] * 1e6, 'C0', lw=0.6)
    b1.set(title='before: voltage → displacement', xlabel='voltage [V]',
           ylabel='displacement [µm]')
    cmd = series['effort_n'] / stiffness * 1e6
    b2.plot(cmd[free], series['x_meas_m'][free] * 1e6, 'C2.', ms=1.5, label='free motion')
    lo, hi = np.nanmin(cmd[free]) if np.any(free) else 0, np.nanmax(cmd[free]) if \
        np.any(free) else 1
    b2.plot([lo, hi], [lo, hi], 'k:', lw=0.8, label='identity')
    b2.set(title='after: commanded u/K → displacement', xlabel='commanded [µm]',
           ylabel='displacement [µm]')
    b2.legend(fontsize=8)
    for ax in (b1, b2):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    paths += _save(fig, out, 'hysteresis')
    plt.close(fig)
    return paths


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``stage_report``."""
    ap = argparse.ArgumentParser(prog='stage_report', description=__doc__.split('\n\n')[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument('--bag', help='a bag recorded by stage_recorder')
    src.add_argument('--series', help='a series.npz written by simulate')
    ap.add_argument('--identification', help='identification data (.npz with voltage_v, '
                    'position_m) for the "before" loop')
    ap.add_argument('--out', default='out/report', help='output directory')
    ap.add_argument('--f-p2f', type=float, default=0.015, help='F_P2F [N]')
    ap.add_argument('--f-d', type=float, default=0.150, help='F_d [N]')
    ap.add_argument('--rate', type=float, default=1000.0, help='control rate [Hz]')
    ap.add_argument('--stiffness', type=float, default=1.75e5,
                    help="the controller's nominal stiffness [N/m]")
    args = ap.parse_args(argv)
    try:
        series, events = load_run(args.bag, args.series)
        if series['t_s'].size == 0:
            raise ValueError('the run holds no complete sample')
        ident = None
        if args.identification:
            data = np.load(args.identification)
            ident = (data['voltage_v'], data['position_m'])
        summary = compute_summary(series, args.f_p2f, args.f_d, 1.0 / args.rate)
        summary['sim_time_s'] = float(series['t_s'].size / args.rate)
        summary['phase_events'] = [[t, n] for t, n in events]
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, 'summary.json'), 'w', encoding='utf-8') as handle:
            json.dump({k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                       for k, v in summary.items()}, handle, indent=2)
        paths = make_figures(series, events, args.out, ident, args.stiffness)
    except (OSError, ValueError, KeyError) as exc:
        print(f'stage_report: error: {exc}', file=sys.stderr)
        return 2
    print(f'stage_report: wrote {args.out}/summary.json and {len(paths)} figure files')
    return 0


if __name__ == '__main__':
    sys.exit(main())
