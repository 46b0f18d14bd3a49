"""TensorBoard scalars of a PO4AO training, one point per episode (the ``tensorboard`` extra).

``po4ao train --tensorboard DIR`` writes them; from Python, ``log = TensorBoardLog(DIR); log.attach(ctl)`` on any
:class:`~po4ao.PO4AOController`, then ``tensorboard --logdir DIR``. Tags, by what they are:

* ``loop/``: what the loop observed (the reward, the integrator level the supervisor measured, fallback and lost
  frames, trips, the policy version): there on every loop;
* ``learning/``: the round (dynamics, policy and held-out losses, the hand-over check's predicted ratio, seconds);
* ``truth/``: a simulator's diagnostics (true residual, Strehl, the integrator replayed on the same turbulence),
  written only where the loop reports them (never NaN points).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from po4ao.errors import UserError

if TYPE_CHECKING:
    from po4ao.control.po4ao.controller import PO4AOController

EXTRA = "pip install 'po4ao[tensorboard]'"
TAGS = {
    "loop/reward": "po4ao_reward", "loop/integrator_level": "integrator_level", "loop/fallback_frames": "fallback_frames",
    "loop/lost_frames": "lost_frames", "loop/trips": "trips", "loop/policy_version": "policy_version",
    "learning/dynamics_loss": "dynamics_loss", "learning/policy_loss": "policy_loss",
    "learning/validation_loss": "validation_loss", "learning/handover_ratio": "handover_ratio",
    "learning/round_seconds": "train_seconds",
    "truth/residual_rms_nm": "po4ao_rms_nm", "truth/strehl": "po4ao_strehl",
    "truth/integrator_reward": "integrator_reward", "truth/integrator_rms_nm": "integrator_rms_nm",
    "truth/integrator_strehl": "integrator_strehl",
}
"""TensorBoard tag -> field of the training record (:class:`~po4ao.control.po4ao.state.TrainingLog`)."""


class TensorBoardError(UserError, ValueError):
    """TensorBoard logging cannot start (the extra is missing, the folder cannot be written); names the folder."""


class TensorBoardLog:
    """An event file in ``logdir`` with a point per episode for each of :data:`TAGS` (the episode number is the
    step)."""

    def __init__(self, logdir: str | Path) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            raise TensorBoardError(f"--tensorboard {logdir}: needs the tensorboard package ({EXTRA})") from None
        try:
            self.writer = SummaryWriter(str(logdir))
        except OSError as exc:
            raise TensorBoardError(f"--tensorboard {logdir}: cannot be written ({exc.strerror or exc})") from None
        self.logdir = Path(logdir)

    def attach(self, ctl: PO4AOController) -> None:
        """Write ``ctl``'s record after each of its episodes (after the record is complete: attach it last)."""

        def write(episode: int, data: Any, stats: Any) -> None:
            self.write_episode(ctl, episode)

        ctl.on_episode(write)

    def write_episode(self, ctl: PO4AOController, episode: int) -> None:
        """The newest entry of each field of ``ctl``'s record, at step ``episode``."""
        log = ctl.log
        for tag, name in TAGS.items():
            values = getattr(log, name)
            if values and math.isfinite(float(values[-1])):
                self.writer.add_scalar(tag, float(values[-1]), episode)
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()
