"""The safety supervisor between a learned controller and the mirror (:class:`Supervisor`).

* :mod:`.core`: who drives, the checks, the hand-over (offer, probation, acceptance, trips, hold-off).
* :mod:`.memory`: the commands sent, the last good one, the integrator's usual motion (the restore on a trip).
* :mod:`.watch`: the loop judged while the fallback drives: lost, and recovered.
"""

from .core import ACCEPTED, FALLBACK, PROBATION, Supervisable, Supervisor, Trip
from .memory import CommandMemory
from .watch import LOOK_EVERY, CommandLooks, PowerWatch, command_coefficients

__all__ = ["ACCEPTED", "FALLBACK", "LOOK_EVERY", "PROBATION", "CommandLooks", "CommandMemory", "PowerWatch",
           "Supervisable", "Supervisor", "Trip", "command_coefficients"]
