"""Online estimate of the contact stiffness dF/dx from the measured position and force.

The force law is scheduled on it (:class:`.FPController`): the target impedance keeps the poles
it was designed with whatever the object, and the sequencer learns early when the desired
force lies beyond the travel that the controller allows (:attr:`FPController.unreachable_s`).

The estimate is the slope of an exponentially weighted least-squares line ``F = k x + b``
through the recent (position, force) samples (time constant ``window_s``), accepted only when
it is well determined: its standard error, from the weighted residual and the effective number
of samples, at most ``rel_error_max`` of the slope. Weighted statistics are kept about the
first sample of a window (centred sums), so the spread of a few nm on positions of 1e-4 m
loses nothing to rounding.

Where it is fed (:class:`.FPController`): in the approach, each sample whose force exceeds a
touch level (a third of F_P2F) until the switch (a sample below it, before an estimate was
accepted, starts the window again), and in the loading ramp while the force reference rises.
Not in the hold: there the force is held while a viscoelastic object creeps, so position
moves with no change of force and the slope would read creep as softness; the last accepted
estimate is kept.

The slope of a stiffening contact (Hertz: ``F ~ d^1.5``, ``dF/dd = 1.5 F / d``) is the local
tangent over the window, which is what the loop sees; a line through it extrapolated to more
indentation is a lower bound on the force there (a convex F(x) lies above its tangents), so a
target judged unreachable on it may still be reachable; :class:`.FPController` judges with the
upper end of the estimate's interval for that reason, and only in the loading.
"""

from __future__ import annotations

import math

__all__ = ['StiffnessEstimator']


class StiffnessEstimator:
    """Exponentially weighted least-squares slope of force against position.

    ``window_s``: time constant of the forgetting; ``rel_error_max``: the largest standard error
    of the slope, relative to it, at which a slope is accepted; ``min_samples``: the fewest
    effective samples (``W^2 / sum w^2``) of an accepted slope.
    """

    def __init__(self, window_s: float, rel_error_max: float = 0.2, min_samples: float = 5.0):
        self.window_s = window_s
        self.rel_error_max = rel_error_max
        self.min_samples = min_samples
        self._decay_for = (0.0, 0.0)           # (dt, window) that _decay is exp(-dt / window) of
        self._decay = 0.0
        self.reset()

    def reset(self) -> None:
        """Forget every sample (the accepted estimate too)."""
        self.clear()
        self.value: float | None = None        # the last accepted slope, N/m
        self.std_error = math.inf               # its standard error, N/m

    @property
    def empty(self) -> bool:
        """No sample in the present window."""
        return self._x0 is None

    def clear(self) -> None:
        """Start a new window (the accepted estimate is kept)."""
        self._x0: float | None = None         # the window's first sample (its origin)
        self._f0 = 0.0
        self.last: tuple[float, float] | None = None   # this sample's (slope, se), even refused
        self._w = self._w2 = self._sx = self._sf = self._sxx = self._sxf = self._sff = 0.0

    def update(self, x_m: float, f_n: float, dt_s: float) -> float | None:
        """Add one sample taken ``dt_s`` after the previous one; returns the slope when this
        sample makes an accepted one (it also becomes :attr:`value`), None otherwise.
        """
        if self._x0 is None:
            self._x0, self._f0 = x_m, f_n
        if self._decay_for != (dt_s, self.window_s):      # the period rarely changes
            self._decay_for = (dt_s, self.window_s)
            self._decay = math.exp(-dt_s / self.window_s)
        a = self._decay
        x, f = x_m - self._x0, f_n - self._f0
        self._w = a * self._w + 1.0
        self._w2 = a * a * self._w2 + 1.0
        self._sx = a * self._sx + x
        self._sf = a * self._sf + f
        self._sxx = a * self._sxx + x * x
        self._sxf = a * self._sxf + x * f
        self._sff = a * self._sff + f * f
        w = self._w
        n_eff = w * w / self._w2
        if n_eff < self.min_samples:
            return None
        var_x = self._sxx / w - (self._sx / w) ** 2
        if var_x <= 0.0:
            self.last = None
            return None
        cov = self._sxf / w - (self._sx / w) * (self._sf / w)
        var_f = self._sff / w - (self._sf / w) ** 2
        slope = cov / var_x
        if slope <= 0.0:
            self.last = None
            return None
        resid = max(var_f - slope * cov, 0.0)
        # n_eff - 2: two parameters fitted (slope and intercept)
        se = math.sqrt(resid / (var_x * max(n_eff - 2.0, 1.0)))
        self.last = (slope, se)
        if se > self.rel_error_max * slope:
            return None
        self.value, self.std_error = slope, se
        return slope
