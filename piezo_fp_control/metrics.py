"""Figures of a run, computed from its time series (in-process or recorded), SI units.

Definitions (the keys of ``summary.json``):

* ``position_error_max_m``: max |x_ref - x_true| over samples in position mode during the
  free-motion phases (approach and retraction); ``..._measured_m`` uses the sensor.
* ``force_error_max_n``: max |F_ref - F_true| during the hold phase; ``..._measured_n`` uses
  the (tared) force sensor.
* ``contact_overshoot_pct``: 100 (peak true force in the 50 ms after the P2F switch - F_P2F)
  / F_P2F (negative: the force never exceeded the threshold there).
* ``force_overshoot_pct``: 100 (peak true force in loading+hold - F_d) / F_d.
* ``mode_switches``: number of mode changes.
* ``reference_jump_max_m``: at the switch samples, max |x_ref[k] - (x_ref[k-1] +
  v_ref[k-1] T)|, T the period elapsed between the two samples: how far the reference
  leaves its own first-order continuation;
  ``reference_slope_jump_max_m_per_s``: max |v_ref[k] - v_ref[k-1]| there.
* ``voltage_step_at_switch_max_v``: max |v[k] - v[k-1]| over the switch sample and the next;
  ``voltage_step_elsewhere_p99_v``: 99th percentile of |v[k] - v[k-1]| over the other samples
  of the cycle.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from .supervisor import Mode, Phase

__all__ = ['SERIES_FIELDS', 'STATE_NAMES', 'compute_summary', 'phase_series', 'assemble_series',
           'PAPER_BARS', 'PEAK_FORCE_RATIO', 'figure_failures']

#: The paper's figures (Fallahinia et al., IV): (summary key, bound, unit scale, unit).
PAPER_BARS = (('position_error_max_m', 0.59e-6, 1e6, 'um'),
              ('force_error_max_n', 4.48e-3, 1e3, 'mN'),
              ('contact_overshoot_pct', 7.9, 1.0, '%'))
#: A completed cycle never pressed harder than this multiple of F_d (true force).
PEAK_FORCE_RATIO = 1.1


def figure_failures(summary: Mapping, f_d_n: float) -> list[str]:
    """What keeps a run from counting as a completed cycle within the figures (empty: it
    does): the outcome, the paper's bars, two switches, and the true peak force at most
    ``PEAK_FORCE_RATIO`` F_d. A figure that is missing (NaN, None) fails.
    """
    out = []
    if summary.get('outcome') != 'completed':
        out.append(f'outcome: {summary.get("outcome")}')
    for key, bound, scale, unit in PAPER_BARS:
        value = summary.get(key)
        if value is None or not np.isfinite(value) or value > bound:
            shown = 'missing' if value is None or not np.isfinite(value) else \
                f'{value * scale:.4g} {unit}'
            out.append(f'{key} {shown} > {bound * scale:g} {unit}')
    if summary.get('mode_switches') != 2:
        out.append(f'mode_switches {summary.get("mode_switches")} != 2')
    lost = summary.get('samples_incomplete') or 0
    if lost:
        out.append(f'the record lost {lost} samples of the loop: figures over an incomplete '
                   'record')
    peak = summary.get('peak_force_n')
    if peak is None or not np.isfinite(peak) or peak > PEAK_FORCE_RATIO * f_d_n:
        out.append(f'peak true force {peak} N > {PEAK_FORCE_RATIO:g} F_d')
    return out

#: Channels of a run's time series, in ``series.npz`` and in the recorder.
SERIES_FIELDS = (
    't_s', 'phase', 'mode', 'x_true_m', 'v_true_m_per_s', 'f_true_n', 'x_meas_m', 'f_meas_n',
    'x_ref_m', 'v_ref_m_per_s', 'f_ref_n', 'x_hat_m', 'v_hat_m_per_s', 'effort_n',
    'voltage_v', 'hysteresis_m', 's_p', 's_f',
)


#: Values of the controller's per-sample state message, in order.
STATE_NAMES = ('x_ref', 'v_ref', 'f_ref', 's_p', 's_f', 'x_hat', 'v_hat', 'x_meas', 'mode',
               'switched')


def assemble_series(data: dict, events: list, t_done_ns: int | None) -> tuple[dict, int]:
    """The columns of :data:`SERIES_FIELDS` from samples keyed by stamp (ns).

    ``data`` maps 'truth' (x, v, F, H), 'pos', 'force', 'effort', 'volt' (floats) and
    'state' (the :data:`STATE_NAMES` values) to ``{stamp_ns: value}``. Samples after
    ``t_done_ns`` or missing from a stream are left out; returns (series, samples left out).
    """
    idx = {n: i for i, n in enumerate(STATE_NAMES)}
    end = max(data['state'] or [0]) if t_done_ns is None else t_done_ns
    candidates = [k for k in data['state'] if k <= end]
    keys = sorted(k for k in candidates if all(k in d for d in data.values()))
    rows = []
    for k in keys:
        x, v, f, h = data['truth'][k]
        s = data['state'][k]
        rows.append((k * 1e-9, 0.0, s[idx['mode']], x, v, f, data['pos'][k], data['force'][k],
                     s[idx['x_ref']], s[idx['v_ref']], s[idx['f_ref']], s[idx['x_hat']],
                     s[idx['v_hat']], data['effort'][k], data['volt'][k], h, s[idx['s_p']],
                     s[idx['s_f']]))
    table = np.array(rows, dtype=float).reshape(-1, len(SERIES_FIELDS))
    series = {name: table[:, i].copy() for i, name in enumerate(SERIES_FIELDS)}
    series['phase'] = phase_series(series['t_s'], events)
    return series, len(candidates) - len(keys)


def phase_series(t: np.ndarray, events: list) -> np.ndarray:
    """Phase of every sample from the phase events ``[(start time, name), ...]``.

    Labelling by the events' stamps, not by when a node heard of them, makes the label of a
    sample the same in the in-process and the distributed run.
    """
    t = np.asarray(t, dtype=float)
    out = np.full(t.size, float(Phase.IDLE))
    for start, name in sorted(events, key=lambda e: e[0]):
        out[t >= start - 1e-9] = float(Phase[name])
    return out


def compute_summary(s: Mapping[str, np.ndarray], f_p2f_n: float, f_d_n: float,
                    dt_s: float) -> dict:
    """The summary figures of a run from its series (see the module docstring)."""
    phase = np.asarray(s['phase'])
    mode = np.asarray(s['mode'])
    t = np.asarray(s['t_s'])
    in_cycle = (phase != Phase.IDLE)
    free = np.isin(phase, (Phase.APPROACH, Phase.RETRACT)) & (mode == Mode.POSITION)
    hold = phase == Phase.HOLD
    contact = np.isin(phase, (Phase.LOADING, Phase.HOLD))
    out: dict = {}

    def amax(x, mask):
        return float(np.max(np.abs(x[mask]))) if np.any(mask) else float('nan')

    out['position_error_max_m'] = amax(s['x_ref_m'] - s['x_true_m'], free)
    out['position_error_max_measured_m'] = amax(s['x_ref_m'] - s['x_meas_m'], free)
    out['force_error_max_n'] = amax(s['f_ref_n'] - s['f_true_n'], hold)
    out['force_error_max_measured_n'] = amax(s['f_ref_n'] - s['f_meas_n'], hold)

    sw = np.flatnonzero(np.diff(mode) != 0) + 1
    out['mode_switches'] = int(sw.size)
    p2f = [k for k in sw if mode[k] == Mode.FORCE]
    if p2f:
        k0 = p2f[0]
        window = (t >= t[k0]) & (t <= t[k0] + 0.050)
        peak = float(np.max(s['f_true_n'][window]))
        out['contact_overshoot_pct'] = 100.0 * (peak - f_p2f_n) / f_p2f_n
    else:
        out['contact_overshoot_pct'] = float('nan')
    out['force_overshoot_pct'] = (100.0 * (float(np.max(s['f_true_n'][contact])) - f_d_n)
                                  / f_d_n) if np.any(contact) else float('nan')

    x_ref, v_ref, volt = (np.asarray(s[k]) for k in ('x_ref_m', 'v_ref_m_per_s', 'voltage_v'))
    jumps, slopes = [], []
    for k in sw:
        if k < 1:
            continue
        # over the period actually elapsed (a real-time loop may skip samples)
        h = dt_s if abs(t[k] - t[k - 1] - dt_s) <= 1e-6 * dt_s else t[k] - t[k - 1]
        jumps.append(abs(x_ref[k] - (x_ref[k - 1] + v_ref[k - 1] * h)))
        slopes.append(abs(v_ref[k] - v_ref[k - 1]))
    out['reference_jump_max_m'] = float(max(jumps)) if jumps else 0.0
    out['reference_slope_jump_max_m_per_s'] = float(max(slopes)) if slopes else 0.0

    dv = np.abs(np.diff(volt, prepend=volt[0]))
    at_switch = np.zeros(dv.size, dtype=bool)
    for k in sw:
        at_switch[k:k + 2] = True
    elsewhere = in_cycle & ~at_switch
    elsewhere[:1] = False
    out['voltage_step_at_switch_max_v'] = float(np.max(dv[at_switch])) if sw.size else 0.0
    out['voltage_step_elsewhere_p99_v'] = float(np.percentile(dv[elsewhere], 99)) \
        if np.any(elsewhere) else float('nan')
    out['peak_force_n'] = float(np.max(s['f_true_n']))
    out['phases_seen'] = sorted({Phase(int(p)).name for p in np.unique(phase)})
    return out
