"""Tuning on observations, on any loop: the integrator gain, the modal gains (:mod:`.trials`), the loop's delay
(:mod:`.delay`) and the EOF predictor (:mod:`.eof`). No true residual is read: a simulator's truth is for reports."""

from po4ao.tuning.delay import DelayCheck, delay_check
from po4ao.tuning.eof import tune_eof
from po4ao.tuning.trials import (
    ABORT_FRAMES,
    ABORT_RATIO,
    GAIN_MARGIN,
    GAIN_STEP,
    GAINS,
    GROWTH,
    MAX_GAIN,
    GainSearch,
    Trial,
    Trials,
    gain_search,
    observed_score,
    record_pol,
    steady,
    tune_modal_integrator,
    warmup_frames,
)

__all__ = ["ABORT_FRAMES", "ABORT_RATIO", "GAINS", "GAIN_MARGIN", "GAIN_STEP", "GROWTH", "MAX_GAIN", "DelayCheck",
           "GainSearch", "Trial", "Trials", "delay_check", "gain_search", "observed_score", "record_pol", "steady",
           "tune_eof", "tune_modal_integrator", "warmup_frames"]
