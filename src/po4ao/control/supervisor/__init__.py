"""The safety supervisor between a learned controller and the mirror (:class:`Supervisor`).

It runs the loop as one :class:`~po4ao.control.Controller` and decides, frame by frame, who drives: the learned
controller (the *primary*, e.g. PO4AO) or the integrator (the *fallback*). Because both output *differential*
commands (``v_t = leak v_{t-1} + a_t``), switching between them in the middle of a frame is bumpless: the mirror
keeps its shape and only the increment changes hands.

What it watches, using only what a real-time computer has (the observation ``o_t``, the actions and the command it
sent; never simulation truth):

* the proposed action: non-finite values, an RMS far beyond the integrator's, a command beyond the stroke or with an
  RMS far beyond the integrator's command (when the command is known);
* the observed residual power ``||o_t||^2``: one frame far above the integrator's level (a spike), or a running mean
  (time constant ``ema_frames``) above ``trip_ratio`` times that level (a slow divergence);
* the loop itself while the fallback drives (:mod:`.watch`): a loop that stays above the integrator's level, or
  with the mirror at its stroke, or (a non-modulated pyramid) with the command's modes beyond their usual range, is
  *lost*: the integrator cannot bring it back, so the supervisor flattens the mirror and closes the loop again (with
  the sensor's recapture mode where the loop has one), then measures the integrator's level anew. A loop the
  integrator holds steady above its level, the command of its usual size and no actuator at the stroke, is not lost:
  the conditions changed, and only the level is measured anew.

The integrator's level is the mean ``||o_t||^2`` over the last frames the *plain* integrator drove (no exploration
noise); it is ready once the loop has been closed for a while after a reset.

Hand-over: the primary drives only after it is *offered* a policy version that has passed a check (:meth:`offer`),
then on probation for ``probation_frames``: it is accepted if its mean residual power is at most ``probation_ratio``
times the integrator level. A trip hands the loop back in the same frame and is logged with its reason. When the
command is known, a trip also puts the mirror back on the last *good* command (:mod:`.memory`) if that is at most
``restore_frames`` old and the mirror has walked off from it. A stroke trip refuses a command that never reaches
the mirror: where a fresh good command vouches for the mirror's own (it has not walked off from it), the integrator
takes that over bumpless; where nothing vouches for it, the supervisor flattens the mirror and closes the loop again
(a mirror walked towards its stroke is a state the integrator is not known to hold). Before any
version has been accepted, only a new version can try again; after the hand-over has been earned once, the loaded
version is given back after a hold-off that doubles with every further trip of that version (or earlier, when a new
version is offered).

Its parts:

* :mod:`.core`: the supervisor's frame: the checks applied, the trip's restore, the loop judged and recovered.
* :mod:`.handover`: who drives (offer, probation, acceptance, trips, hold-off), and what a primary implements.
* :mod:`.checks`: the checks of a proposed action, and the command's usual size.
* :mod:`.memory`: the commands sent, the last good one, the integrator's usual motion (the restore on a trip).
* :mod:`.watch`: the loop judged while the fallback drives: lost, and recovered.
* :mod:`.build`: :func:`supervise`, a learned controller under watch on a loop (PO4AO's agent, or a numpy step).
"""

from po4ao.control.supervisor.build import SupervisedLaw, image_power, supervise
from po4ao.control.supervisor.core import Supervisor
from po4ao.control.supervisor.handover import ACCEPTED, FALLBACK, PROBATION, HandOver, Supervisable, Trip
from po4ao.control.supervisor.memory import CommandMemory
from po4ao.control.supervisor.watch import LOOK_EVERY, CommandLooks, PowerWatch, command_coefficients

__all__ = ["ACCEPTED", "FALLBACK", "LOOK_EVERY", "PROBATION", "CommandLooks", "CommandMemory", "HandOver",
           "PowerWatch", "Supervisable", "SupervisedLaw", "Supervisor", "Trip", "command_coefficients",
           "image_power", "supervise"]
