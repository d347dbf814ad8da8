"""Feedforward hysteresis compensation ``v = H^-1(u / K)`` (paper eq. 4), with drive limits."""

from __future__ import annotations

import dataclasses
import math

from .config import check_range
from .hysteresis import InverseModifiedPI, ModifiedPI

__all__ = ['CompensatorParams', 'Compensator']


@dataclasses.dataclass(frozen=True)
class CompensatorParams:
    """Drive limits and the stiffness that turns the control effort into a displacement."""

    nominal_stiffness_n_per_m: float = 1.75e5
    v_min_v: float = -20.0
    v_max_v: float = 120.0
    v_home_v: float = 10.0
    slew_rate_v_per_s: float = 0.0          # 0: no slew limit
    control_rate_hz: float = 1000.0

    def validate(self) -> None:
        """Raise :class:`ConfigError` naming the first field out of range."""
        check_range('nominal_stiffness_n_per_m', self.nominal_stiffness_n_per_m, 0.0,
                    low_open=True)
        check_range('v_max_v', self.v_max_v, self.v_min_v, low_open=True)
        check_range('v_home_v', self.v_home_v, self.v_min_v, self.v_max_v)
        check_range('slew_rate_v_per_s', self.slew_rate_v_per_s, 0.0)
        check_range('control_rate_hz', self.control_rate_hz, 0.0, low_open=True)


class Compensator:
    """Streaming inverse-PI compensator with clamping and an optional slew-rate limit.

    The inverse keeps its own memory. When the output is clamped, the memory is rebuilt as if
    the clamped voltage had been asked for, so the compensator's idea of the actuator state
    never drifts from what was really applied.
    """

    def __init__(self, model: ModifiedPI, params: CompensatorParams):
        params.validate()
        self.p = params
        self.model = model
        self.clamp_count = 0
        self.reset()

    def reset(self) -> float:
        """Match a stage homed by the ramp v_min -> v_max -> v_home (see ``BoucWen.reset``)."""
        self.model.reset(self.p.v_min_v)
        self.model.step(self.p.v_max_v)
        self.home_m = self.model.step(self.p.v_home_v)
        self.inverse: InverseModifiedPI = self.model.inverse()
        self.voltage = self.p.v_home_v
        return self.voltage

    @property
    def home_effort_n(self) -> float:
        """The effort for which the homed compensator answers the home voltage: ``K H(v_home)``
        of the model (a controller that starts with it starts bumplessly).
        """
        return self.p.nominal_stiffness_n_per_m * self.home_m

    def step(self, effort_n: float) -> float:
        """Voltage for control effort ``effort_n`` (N); NaN/inf is refused (ValueError)."""
        if not math.isfinite(effort_n):
            raise ValueError(f'control effort must be finite, got {effort_n!r}')
        p = self.p
        v = self.inverse.step(effort_n / p.nominal_stiffness_n_per_m)
        lo, hi = p.v_min_v, p.v_max_v
        if p.slew_rate_v_per_s > 0:
            dv = p.slew_rate_v_per_s / p.control_rate_hz
            lo, hi = max(lo, self.voltage - dv), min(hi, self.voltage + dv)
        if v < lo or v > hi:
            v = lo if v < lo else hi
            self.clamp_count += 1
            self.inverse.override_last(v)
        self.voltage = v
        return v

