"""Modes, phases and the bounded force-position switching criterion (paper III.C)."""

from __future__ import annotations

import enum

__all__ = ['Mode', 'Phase', 'SwitchingSupervisor']


class Mode(enum.IntEnum):
    """Which control law drives the stage."""

    POSITION = 0
    FORCE = 1


class Phase(enum.IntEnum):
    """Phases of one cell-characterisation cycle (paper Fig. 10)."""

    IDLE = 0
    APPROACH = 1
    LOADING = 2
    HOLD = 3
    UNLOADING = 4
    RETRACT = 5
    DONE = 6
    ABORT = 7


class SwitchingSupervisor:
    """Position<->force switching that cannot chatter.

    * POSITION -> FORCE when the measured force exceeds ``f_p2f_n`` for ``debounce`` samples
      in a row, armed only while approaching;
    * FORCE -> POSITION when it falls below ``f_f2p_n`` for ``debounce`` samples, armed only
      while unloading (the paper's upper bound, chosen above the contact overshoot);
    * FORCE -> POSITION at once in any phase that is not a contact phase (retract, abort).

    Each direction is armed in one phase only and a cycle visits each phase once, so a
    contact cycle has exactly one switch each way whatever the sensor noise.
    """

    def __init__(self, f_p2f_n: float, f_f2p_n: float, debounce: int = 2):
        self.f_p2f_n = f_p2f_n
        self.f_f2p_n = f_f2p_n
        self.debounce = max(1, int(debounce))
        self.mode = Mode.POSITION
        self._count = 0
        self.switches = 0

    def reset(self) -> None:
        """Back to position mode with no history."""
        self.mode = Mode.POSITION
        self._count = 0

    def update(self, phase: Phase, force_n: float) -> bool:
        """Feed one force sample in the current phase; returns True if the mode changed."""
        if self.mode is Mode.POSITION:
            cond = phase is Phase.APPROACH and force_n > self.f_p2f_n
        elif phase in (Phase.LOADING, Phase.HOLD, Phase.UNLOADING, Phase.APPROACH):
            cond = phase is Phase.UNLOADING and force_n < self.f_f2p_n
        else:
            cond, self._count = True, self.debounce
        self._count = self._count + 1 if cond else 0
        if self._count >= self.debounce:
            self.mode = Mode.FORCE if self.mode is Mode.POSITION else Mode.POSITION
            self._count = 0
            self.switches += 1
            return True
        return False
