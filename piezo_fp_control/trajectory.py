"""Reference trajectories: constant-velocity moves, smooth force profiles, the switch-back
cubic spline.

Every segment is plain data plus an ``evaluate(t)``; the task sequencer builds them and the
controller evaluates them at each sample, so over DDS only a segment crosses the wire when a
phase changes, not a reference per control step.
"""

from __future__ import annotations

import dataclasses
import math

__all__ = ['Move', 'HoldPosition', 'ForceProfile', 'ForceUnload', 'HermiteSpline', 'RetractPlan',
           'CONTACT_SPEED_FLOOR', 'CONTACT_TAPER_ALLOWANCE_S']


@dataclasses.dataclass(frozen=True)
class HoldPosition:
    """Stay at ``position_m``."""

    position_m: float

    def evaluate(self, t: float) -> tuple[float, float, float]:
        """(position m, velocity m/s, acceleration m/s^2) at time ``t``."""
        return self.position_m, 0.0, 0.0


#: The guarded approach's lowest speed, as a share of the contact speed: on an object stiffer
#: than the force law's design, the guard slows from the contact speed towards it as the force
#: nears the switch (:meth:`.FPController._guard_contact`).
CONTACT_SPEED_FLOOR = 0.25

#: What the taper may add to a guarded approach's time (s): it acts only from the touch to
#: F_P2F on an object judged stiffer than the force law's design stiffness, 2 um with the
#: defaults (10 mN on 5 kN/m), at no less than 5 um/s: 0.4 s at most. A taper that took
#: longer would end in a "no contact" abort and a retraction, never in pressing harder.
CONTACT_TAPER_ALLOWANCE_S = 1.0

@dataclasses.dataclass(frozen=True)
class Move:
    """Move from ``start_m`` to ``end_m`` at constant speed, trapezoidal velocity (C1).

    Starts at time ``t0_s``, at rest (``start_at_speed=False``: accelerates at
    ``accel_m_per_s2``) or already at speed; always decelerates to rest at ``end_m``.

    ``contact_speed_m_per_s`` > 0 makes it a guarded approach: from the touch on, the
    controller goes on at no more than that speed, reached at ``contact_decel_m_per_s2``, and
    on an object stiffer than its design at down to :data:`CONTACT_SPEED_FLOOR` of it near the
    switch (:meth:`.FPController._guard_contact`); :attr:`deadline_s` is then when the move
    ends at the latest.
    """

    t0_s: float
    start_m: float
    end_m: float
    speed_m_per_s: float
    accel_m_per_s2: float
    start_at_speed: bool = False
    contact_speed_m_per_s: float = 0.0
    contact_decel_m_per_s2: float = 0.0
    #: the profile's times and distances, computed once (not at every sample)
    _shape: tuple[float, float, float, float, float] = dataclasses.field(
        init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (self.speed_m_per_s > 0 and self.accel_m_per_s2 > 0):
            raise ValueError('speed and acceleration must be > 0')
        object.__setattr__(self, '_shape', self._profile())

    def _profile(self) -> tuple[float, float, float, float, float]:
        dist = abs(self.end_m - self.start_m)
        v, a = self.speed_m_per_s, self.accel_m_per_s2
        t_acc = 0.0 if self.start_at_speed else v / a
        d_acc = 0.0 if self.start_at_speed else 0.5 * v * t_acc
        t_dec = v / a
        d_dec = 0.5 * v * t_dec
        if d_acc + d_dec > dist:                 # too short for full speed: triangle
            if self.start_at_speed:
                v = min(v, math.sqrt(2 * a * dist))
                t_dec = v / a
                d_dec = 0.5 * v * t_dec
            else:
                v = math.sqrt(a * dist)
                t_acc = t_dec = v / a
                d_acc = d_dec = 0.5 * v * t_acc
        t_cru = (dist - d_acc - d_dec) / v if v > 0 else 0.0
        return v, t_acc, t_cru, t_dec, dist

    @property
    def duration_s(self) -> float:
        """Time from ``t0_s`` to arrival."""
        _, t_acc, t_cru, t_dec, _ = self._shape
        return t_acc + t_cru + t_dec

    @property
    def deadline_s(self) -> float:
        """When the move has arrived at the latest: at ``t0_s + duration_s``; guarded, as if
        all of it went at the contact speed (a bound: the guard may start anywhere), plus
        :data:`CONTACT_TAPER_ALLOWANCE_S` for the taper on a stiff object.
        """
        end = self.t0_s + self.duration_s
        v_c = self.contact_speed_m_per_s
        if v_c <= 0.0:
            return end
        if v_c < self.speed_m_per_s:
            end += abs(self.end_m - self.start_m) / v_c
        return end + CONTACT_TAPER_ALLOWANCE_S

    def evaluate(self, t: float) -> tuple[float, float, float]:
        """(position m, velocity m/s, acceleration m/s^2) at time ``t``."""
        v, t_acc, t_cru, t_dec, dist = self._shape
        a = self.accel_m_per_s2
        sgn = 1.0 if self.end_m >= self.start_m else -1.0
        tau = t - self.t0_s
        if tau <= 0:
            v0 = v if self.start_at_speed else 0.0
            return self.start_m + sgn * v0 * tau, sgn * v0, 0.0
        if tau < t_acc:
            return self.start_m + sgn * 0.5 * a * tau * tau, sgn * a * tau, sgn * a
        d_acc = 0.5 * v * t_acc
        tau -= t_acc
        if tau < t_cru:
            return self.start_m + sgn * (d_acc + v * tau), sgn * v, 0.0
        tau -= t_cru
        if tau < t_dec:
            s = d_acc + v * t_cru + v * tau - 0.5 * a * tau * tau
            return self.start_m + sgn * s, sgn * (v - a * tau), -sgn * a
        return self.end_m, 0.0, 0.0


@dataclasses.dataclass(frozen=True)
class RetractPlan:
    """A retraction to ``end_m`` at constant speed, anchored when the F2P switch happens.

    The controller anchors it at the switch time and position (:meth:`anchor`): the move
    starts there already at speed, and the switch-back spline blends into it.
    """

    end_m: float
    speed_m_per_s: float
    accel_m_per_s2: float

    def anchor(self, t0_s: float, start_m: float) -> Move:
        """The move that starts at (``t0_s``, ``start_m``)."""
        return Move(t0_s, start_m, self.end_m, self.speed_m_per_s, self.accel_m_per_s2,
                    start_at_speed=True)

    def evaluate(self, t: float) -> tuple[float, float, float]:
        """Not defined before :meth:`anchor`: raises ``RuntimeError``."""
        raise RuntimeError('a RetractPlan must be anchored before it is evaluated')


@dataclasses.dataclass(frozen=True)
class ForceProfile:
    """Force ``f0`` until ``t0_s + dwell_s``, then a cubic smoothstep to ``f1`` in ``ramp_s``.

    C1: the force rate is zero at both ends of the ramp, so neither the contact window nor
    the start of the hold sees a kink.
    """

    t0_s: float
    f0_n: float
    f1_n: float
    dwell_s: float = 0.0
    ramp_s: float = 0.0

    def evaluate(self, t: float) -> tuple[float, float]:
        """(force N, force rate N/s) at time ``t``."""
        tau = t - self.t0_s - self.dwell_s
        if tau <= 0 or self.ramp_s <= 0:
            return (self.f0_n if tau <= 0 else self.f1_n), 0.0
        if tau >= self.ramp_s:
            return self.f1_n, 0.0
        s = tau / self.ramp_s
        df = self.f1_n - self.f0_n
        return self.f0_n + df * s * s * (3 - 2 * s), df * 6 * s * (1 - s) / self.ramp_s

    @property
    def end_s(self) -> float:
        """Time at which the final force is reached."""
        return self.t0_s + self.dwell_s + self.ramp_s


@dataclasses.dataclass(frozen=True)
class ForceUnload:
    """An unloading that cuts a :class:`ForceProfile` short: the profile (``t0_s`` ..
    ``ramp_s``) until ``cut_s``, then a cubic smoothstep from ``from_n`` to ``to_n`` in
    ``unload_s``.

    Until ``cut_s`` it is the profile it replaces, so it may reach the controller any time
    before then and change nothing (the distributed run stays equal to the in-process one).
    """

    t0_s: float
    f0_n: float
    f1_n: float
    dwell_s: float
    ramp_s: float
    cut_s: float
    from_n: float
    to_n: float
    unload_s: float
    _before: ForceProfile = dataclasses.field(init=False, repr=False, compare=False)
    _after: ForceProfile = dataclasses.field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, '_before', ForceProfile(self.t0_s, self.f0_n, self.f1_n,
                                                         self.dwell_s, self.ramp_s))
        object.__setattr__(self, '_after', ForceProfile(self.cut_s, self.from_n, self.to_n,
                                                        0.0, self.unload_s))

    @classmethod
    def cutting(cls, profile: ForceProfile | ForceUnload, cut_s: float, from_n: float,
                to_n: float, unload_s: float) -> ForceUnload:
        """``profile`` until ``cut_s``, then down from ``from_n`` to ``to_n``."""
        return cls(profile.t0_s, profile.f0_n, profile.f1_n, profile.dwell_s, profile.ramp_s,
                   cut_s, from_n, to_n, unload_s)

    def evaluate(self, t: float) -> tuple[float, float]:
        """(force N, force rate N/s) at time ``t``."""
        return (self._before if t < self.cut_s else self._after).evaluate(t)

    @property
    def end_s(self) -> float:
        """Time at which the final force is reached."""
        return self.cut_s + self.unload_s


@dataclasses.dataclass(frozen=True)
class HermiteSpline:
    """Cubic from (t0, p0, v0) to (t0 + duration, p1, v1): position and velocity match at
    both ends, so a reference made of it and its neighbours is C1.

    This is the paper's switch-back filter (Fig. 6): it starts from the position and velocity
    at the F2P switch and joins the retraction trajectory ``duration_s`` later.
    """

    t0_s: float
    duration_s: float
    p0: float
    v0: float
    p1: float
    v1: float

    def evaluate(self, t: float) -> tuple[float, float, float]:
        """(position m, velocity m/s, acceleration m/s^2) at ``t`` (clamped to the span)."""
        h = self.duration_s
        s = min(max((t - self.t0_s) / h, 0.0), 1.0)
        s2, s3 = s * s, s * s * s
        h00, h10, h01, h11 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2
        p = h00 * self.p0 + h10 * h * self.v0 + h01 * self.p1 + h11 * h * self.v1
        d00, d10, d01, d11 = 6 * s2 - 6 * s, 3 * s2 - 4 * s + 1, -6 * s2 + 6 * s, 3 * s2 - 2 * s
        v = (d00 * self.p0 + d01 * self.p1) / h + d10 * self.v0 + d11 * self.v1
        a00, a10, a01, a11 = 12 * s - 6, 6 * s - 4, -12 * s + 6, 6 * s - 2
        a = (a00 * self.p0 + a01 * self.p1) / (h * h) + (a10 * self.v0 + a11 * self.v1) / h
        return p, v, a
