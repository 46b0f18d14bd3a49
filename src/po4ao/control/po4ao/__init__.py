"""PO4AO: model-based policy optimisation for adaptive optics (Nousiainen et al. 2022).

* :mod:`.models`: the batched dynamics ensemble, the policy and its KL projection.
* :mod:`.buffer`: the episode data set (windows never cross episodes, per-member bootstrap).
* :mod:`.trainer`: dynamics fitting and the policy objective through the frozen model.
* :mod:`.agent`: the controller that runs at frame rate.
* :mod:`.checkpoint`: safe save and load.
* :mod:`.algorithm`: Algorithm 1 (run an episode, fit, improve, offer), with the safe hand-over (the warm-up's noisy
  integrator is :mod:`po4ao.control.warmup`, torch-free).
"""

from po4ao.control.po4ao.agent import HistoryRing, PO4AOAgent, PolicySnapshot, RealTimePipeline
from po4ao.control.po4ao.buffer import Batch, EpisodeBuffer
from po4ao.control.po4ao.files import CheckpointError, load_checkpoint, save_checkpoint
from po4ao.control.po4ao.models import DynamicsEnsemble, EnsembleConv, KLProjection, Policy
from po4ao.control.po4ao.trainer import HandoverCheck, ModelRolloutLoss, PO4AOLearner, RoundStats, shift_state
from po4ao.control.warmup import NoisyIntegrator, warmup_sigma

__all__ = [
    "Batch",
    "CheckpointError",
    "DynamicsEnsemble",
    "EnsembleConv",
    "EpisodeBuffer",
    "HandoverCheck",
    "HistoryRing",
    "KLProjection",
    "ModelRolloutLoss",
    "NoisyIntegrator",
    "PO4AOAgent",
    "PO4AOLearner",
    "Policy",
    "PolicySnapshot",
    "RealTimePipeline",
    "RoundStats",
    "load_checkpoint",
    "save_checkpoint",
    "shift_state",
    "warmup_sigma",
]
