"""The simulated stage: a P-615 NanoCube-like axis, the object in front of its tip, two sensors.

Equation of motion (paper eq. 3)::

    M x'' + C x' + K x = K H_true(v) - F_e

``H_true`` is an asymmetric Bouc-Wen model (not the PI model that the compensator uses, so
the compensator only knows what it identified). ``F_e`` is a Kelvin-Voigt contact with an
object at a position the controller does not know. The voltage is held constant between
control samples (zero-order hold), so ``K H_true(v)`` is constant over a control period and,
in each contact regime (free or in contact), the motion is a linear ODE with constant input.
It is therefore integrated *exactly* (matrix exponential) over the control period; only when
the regime changes inside a period is the period re-integrated at the fixed physics step
``dt_physics`` (each sub-step exact in its regime) to place the contact event. Deterministic.

Numbers: 420 um travel over -20..120 V as the P-615 datasheet; the mass, stiffness and damping
give a 250 Hz first resonance with 10 % damping, plausible for a flexure NanoCube axis with a
small load (datasheet order: a few hundred Hz); the Nano17 figures are those of the ATI
SI-12-0.12 calibration (1/320 N resolution, +/-17 N range). See ``config/nanocube_sim.yaml``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.linalg import expm

from .config import check_range
from .errors import ConfigError

__all__ = ['StageParams', 'BoucWen', 'Stage', 'StageOutput', 'NoiseStream']


@dataclasses.dataclass(frozen=True)
class StageParams:
    """True parameters of the simulated stage, object and sensors (SI units)."""

    mass_kg: float = 0.081
    stiffness_n_per_m: float = 2.0e5
    damping_n_s_per_m: float = 25.5
    v_min_v: float = -20.0
    v_max_v: float = 120.0
    v_home_v: float = 10.0
    # Asymmetric Bouc-Wen: y = d1 (v - v_min) + d2 (v - v_min)^2 - h,
    # dh = alpha d1 dv - beta |dv| h - gamma dv |h|
    bw_d1_m_per_v: float = 2.7e-6
    bw_d2_m_per_v2: float = 4.0e-9
    bw_alpha: float = 0.45
    bw_beta_per_v: float = 0.035
    bw_gamma_per_v: float = 0.012
    # Object (Kelvin-Voigt): F_e = k (x - x_c) + c x' while positive.
    object_enabled: bool = True
    object_position_m: float = 160e-6
    object_stiffness_n_per_m: float = 5000.0
    object_damping_n_s_per_m: float = 2.0
    # Sensors.
    position_noise_m: float = 2.0e-9
    position_resolution_m: float = 1.0e-9
    force_noise_n: float = 1.2e-3
    force_resolution_n: float = 1.0 / 320.0
    force_bias_n: float = 0.021
    force_range_n: float = 17.0
    # Integration.
    control_rate_hz: float = 1000.0
    physics_rate_hz: float = 20000.0
    seed: int = 7

    def validate(self) -> None:
        """Raise :class:`ConfigError` naming the first field out of range."""
        for name in ('mass_kg', 'stiffness_n_per_m', 'bw_d1_m_per_v', 'control_rate_hz',
                     'physics_rate_hz', 'force_range_n'):
            check_range(name, getattr(self, name), 0.0, low_open=True)
        for name in ('damping_n_s_per_m', 'bw_alpha', 'bw_beta_per_v', 'bw_gamma_per_v',
                     'object_stiffness_n_per_m', 'object_damping_n_s_per_m',
                     'position_noise_m', 'position_resolution_m', 'force_noise_n',
                     'force_resolution_n', 'bw_d2_m_per_v2'):
            check_range(name, getattr(self, name), 0.0)
        check_range('force_bias_n', self.force_bias_n, -self.force_range_n, self.force_range_n)
        check_range('object_position_m', self.object_position_m)
        check_range('v_max_v', self.v_max_v, self.v_min_v, low_open=True)
        check_range('v_home_v', self.v_home_v, self.v_min_v, self.v_max_v)
        if self.bw_gamma_per_v > self.bw_beta_per_v:
            raise ConfigError('bw_gamma_per_v', 'must be <= bw_beta_per_v for a bounded loop')
        ratio = self.physics_rate_hz / self.control_rate_hz
        if ratio < 2 or abs(ratio - round(ratio)) > 1e-9:
            raise ConfigError('physics_rate_hz', 'must be an integer multiple (>= 2) of '
                              f'control_rate_hz, got ratio {ratio:g}')
        if self.seed < 0:
            raise ConfigError('seed', f'must be >= 0, got {self.seed}')


class BoucWen:
    """Rate-independent asymmetric Bouc-Wen hysteresis, voltage (V) to displacement (m).

    ``dh/dv = alpha d1 - beta sgn(dv) h - gamma |h|`` is linear in ``h`` while the signs of
    ``dv`` and ``h`` are fixed, so an input step is integrated exactly (exponential solution,
    split where ``h`` crosses zero).
    """

    def __init__(self, p: StageParams):
        self.ad = p.bw_alpha * p.bw_d1_m_per_v
        self.beta = p.bw_beta_per_v
        self.gamma = p.bw_gamma_per_v
        self.d1 = p.bw_d1_m_per_v
        self.d2 = p.bw_d2_m_per_v2
        self.v_min = p.v_min_v
        self.v = p.v_min_v
        self.h = 0.0

    def reset(self, v_home: float, v_max: float) -> float:
        """Power-up homing: virgin at ``v_min``, a ramp to ``v_max``, back down to ``v_home``.

        Touching the top of the range wipes the memory out, so the stage starts on a known
        descending branch whatever its history.
        """
        self.v = self.v_min
        self.h = 0.0
        self.step(v_max)
        return self.step(v_home)

    def output(self) -> float:
        """Current displacement (m)."""
        u = self.v - self.v_min
        return self.d1 * u + self.d2 * u * u - self.h

    def step(self, v: float) -> float:
        """Move the input to ``v``; returns the displacement (m)."""
        dv = v - self.v
        h = self.h
        while dv != 0.0:
            s = 1.0 if dv > 0 else -1.0
            sigma = (1.0 if h > 0 else -1.0) if h != 0.0 else s
            a = self.beta * s + self.gamma * sigma
            if a == 0.0:
                h += self.ad * dv
                break
            h_inf = self.ad / a
            decay = math.exp(-a * dv)
            h_new = h_inf + (h - h_inf) * decay
            if h != 0.0 and (h_new > 0) != (h > 0) and h_new != 0.0:
                # h crosses zero inside the step: go exactly to the crossing, then continue.
                du = -math.log(h_inf / (h_inf - h)) / a
                h = 0.0
                dv -= du
                continue
            h = h_new
            break
        self.h = h
        self.v = v
        return self.output()

    def run(self, v: np.ndarray) -> np.ndarray:
        """Displacements for a voltage sequence."""
        return np.array([self.step(float(x)) for x in v])


class NoiseStream:
    """Standard normal numbers from a seeded generator, drawn in blocks (fast, reproducible)."""

    def __init__(self, seed_seq: np.random.SeedSequence, block: int = 4096):
        self._rng = np.random.Generator(np.random.PCG64(seed_seq))
        self._block = block
        self._buf: list[float] = []
        self._i = 0

    def next(self) -> float:
        """The next N(0, 1) sample."""
        if self._i >= len(self._buf):
            self._buf = self._rng.standard_normal(self._block).tolist()
            self._i = 0
        x = self._buf[self._i]
        self._i += 1
        return x


@dataclasses.dataclass(slots=True)
class StageOutput:
    """One control sample of the stage: measurements and ground truth (SI units)."""

    position_m: float
    force_n: float
    true_position_m: float
    true_velocity_m_per_s: float
    true_force_n: float
    hysteresis_m: float


def _discretize(m: float, c: float, k: float, dt: float) -> tuple:
    """Exact ZOH discretization of ``m x'' + c x' + k x = f``: (Phi, Gamma) as tuples."""
    a = np.array([[0.0, 1.0, 0.0], [-k / m, -c / m, 1.0 / m], [0.0, 0.0, 0.0]])
    e = expm(a * dt)
    return (e[0, 0], e[0, 1], e[1, 0], e[1, 1]), (e[0, 2], e[1, 2])


class Stage:
    """Stage model stepped once per control period with a held voltage.

    Call :meth:`reset` before use; :meth:`step` applies a voltage for one control period and
    returns the sensor readings at the end of it.
    """

    def __init__(self, params: StageParams):
        params.validate()
        self.p = params
        self.dt = 1.0 / params.control_rate_hz
        self.n_sub = int(round(params.physics_rate_hz / params.control_rate_hz))
        self.dt_phys = self.dt / self.n_sub
        m, c, k = params.mass_kg, params.damping_n_s_per_m, params.stiffness_n_per_m
        ke, ce = params.object_stiffness_n_per_m, params.object_damping_n_s_per_m
        self._free = _discretize(m, c, k, self.dt)
        self._free_sub = _discretize(m, c, k, self.dt_phys)
        self._cont = _discretize(m, c + ce, k + ke, self.dt)
        self._cont_sub = _discretize(m, c + ce, k + ke, self.dt_phys)
        self.hyst = BoucWen(params)
        seeds = np.random.SeedSequence(params.seed).spawn(3)
        self._pos_noise = NoiseStream(seeds[0])
        self._force_noise = NoiseStream(seeds[1])
        self._tare_seed = seeds[2]
        self.force_offset_n = 0.0
        self.reset()

    # -- state ------------------------------------------------------------------------------
    def reset(self) -> StageOutput:
        """Home the stage (v_min -> v_max -> v_home) and put it at rest there."""
        y = self.hyst.reset(self.p.v_home_v, self.p.v_max_v)
        self.x = y
        self.xd = 0.0
        self.t = 0.0
        self.k = 0
        self.voltage = self.p.v_home_v
        return self.measure()

    def begin(self, tare: bool = True) -> StageOutput:
        """Start a run: tare the force sensor (if asked) and read the first sample.

        Every run, in-process or on DDS, starts with this call, so both see the same noise.
        """
        if tare:
            self.tare_force()
        return self.measure()

    def contact_force(self, x: float, xd: float) -> float:
        """Force of the object on the tip (N, >= 0: it only pushes)."""
        p = self.p
        if not p.object_enabled:
            return 0.0
        delta = x - p.object_position_m
        if delta <= 0.0:
            return 0.0
        f = p.object_stiffness_n_per_m * delta + p.object_damping_n_s_per_m * xd
        return f if f > 0.0 else 0.0

    def _in_contact(self, x: float, xd: float) -> bool:
        return self.contact_force(x, xd) > 0.0

    @staticmethod
    def _advance(x, xd, disc, f):
        (p00, p01, p10, p11), (g0, g1) = disc
        return p00 * x + p01 * xd + g0 * f, p10 * x + p11 * xd + g1 * f

    def _period(self, drive: float) -> None:
        """Integrate one control period with the drive force ``K H(v)`` held."""
        p = self.p
        x, xd = self.x, self.xd
        if not p.object_enabled:
            self.x, self.xd = self._advance(x, xd, self._free, drive)
            return
        xc = p.object_position_m
        preload = p.object_stiffness_n_per_m * xc
        contact = self._in_contact(x, xd)
        if contact:
            nx, nxd = self._advance(x, xd, self._cont, drive + preload)
            same = self._in_contact(nx, nxd)
        else:
            nx, nxd = self._advance(x, xd, self._free, drive)
            same = nx < xc
        if not same:
            # The regime changes inside the period: fixed physics sub-steps, each exact.
            for _ in range(self.n_sub):
                if self._in_contact(x, xd):
                    x, xd = self._advance(x, xd, self._cont_sub, drive + preload)
                else:
                    x, xd = self._advance(x, xd, self._free_sub, drive)
            nx, nxd = x, xd
        self.x, self.xd = nx, nxd

    def step(self, voltage: float, held_substeps: int = 0) -> StageOutput:
        """Apply ``voltage`` (clamped to the drive range) for one control period.

        With ``held_substeps`` = m > 0 the voltage that was applied before is held for the
        first m physics sub-steps of the period and ``voltage`` for the rest: a command that
        reaches a real-time stage inside a period takes effect when it arrives (to the
        physics step), not at the next tick.
        """
        p = self.p
        if not math.isfinite(voltage):
            raise ValueError(f'voltage must be finite, got {voltage!r}')
        v = min(max(voltage, p.v_min_v), p.v_max_v)
        m = min(max(int(held_substeps), 0), self.n_sub)
        if m == 0 or m == self.n_sub:
            if m == 0:
                self.voltage = v
            y = self.hyst.step(self.voltage)
            self._period(p.stiffness_n_per_m * y)
        else:
            drive = p.stiffness_n_per_m * self.hyst.step(self.voltage)
            self._substeps(drive, m)
            self.voltage = v
            self._substeps(p.stiffness_n_per_m * self.hyst.step(v), self.n_sub - m)
        if m == self.n_sub:
            self.voltage = v
        self.k += 1
        self.t = self.k * self.dt
        return self.measure()

    def _substeps(self, drive: float, n: int) -> None:
        """``n`` physics sub-steps with the drive force held (contact located per sub-step)."""
        p = self.p
        x, xd = self.x, self.xd
        preload = p.object_stiffness_n_per_m * p.object_position_m
        for _ in range(n):
            if self._in_contact(x, xd):
                x, xd = self._advance(x, xd, self._cont_sub, drive + preload)
            else:
                x, xd = self._advance(x, xd, self._free_sub, drive)
        self.x, self.xd = x, xd

    def measure(self) -> StageOutput:
        """Sensor readings of the current state (consumes one noise sample per sensor)."""
        p = self.p
        pos = self.x + p.position_noise_m * self._pos_noise.next()
        if p.position_resolution_m > 0:
            pos = round(pos / p.position_resolution_m) * p.position_resolution_m
        f_true = self.contact_force(self.x, self.xd)
        force = self._raw_force(f_true) - self.force_offset_n
        return StageOutput(pos, force, self.x, self.xd, f_true, self.hyst.output())

    def _raw_force(self, f_true: float) -> float:
        p = self.p
        raw = f_true + p.force_bias_n + p.force_noise_n * self._force_noise.next()
        if p.force_resolution_n > 0:
            raw = round(raw / p.force_resolution_n) * p.force_resolution_n
        return min(max(raw, -p.force_range_n), p.force_range_n)

    def tare_force(self, n_samples: int = 500) -> float:
        """Zero the force sensor as an F/T driver does: average ``n_samples`` readings at rest.

        Refused (``ValueError``) while the tip touches the object. Returns the new offset (N).
        The averaged readings draw their noise from a stream of their own, restarted at each
        tare, so a tare's result does not depend on when it happens nor disturbs the noise of
        the measurements (runs stay reproducible whenever the sequencer asks for it).
        """
        if self.contact_force(self.x, self.xd) > 0.0:
            raise ValueError('cannot tare the force sensor while in contact')
        main_stream = self._force_noise
        self._force_noise = NoiseStream(self._tare_seed)
        total = 0.0
        try:
            for _ in range(n_samples):
                total += self._raw_force(0.0)
        finally:
            self._force_noise = main_stream
        self.force_offset_n = total / n_samples
        return self.force_offset_n

    def run_open_loop(self, voltages: np.ndarray) -> np.ndarray:
        """Measured positions for a voltage sequence (one sample per control period)."""
        out = np.empty(len(voltages))
        for i, v in enumerate(np.asarray(voltages, dtype=float).tolist()):
            out[i] = self.step(v).position_m
        return out

    def energy(self) -> float:
        """Mechanical energy of the stage around the current hysteresis equilibrium (J)."""
        y = self.hyst.output()
        return 0.5 * self.p.mass_kg * self.xd ** 2 + 0.5 * self.p.stiffness_n_per_m * (
            self.x - y) ** 2
