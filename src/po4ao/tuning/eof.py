"""The EOF predictor tuned on any loop from observations alone (:func:`tune_eof`): its delay checked, its filter
searched on a recorded integrator, its vibration filter where the record shows lines, its predictive gain tried on
the loop."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from tqdm import tqdm

from po4ao.config import EOFConfig, SupervisorConfig
from po4ao.control.base import Controller
from po4ao.control.controllers import DEFAULT_SUPERVISOR
from po4ao.control.eof import EOFLaw, LinearPredictor, held_out_integrator_power, held_out_vibration, search_predictor
from po4ao.control.eof_supervised import SupervisedEOF
from po4ao.control.integrator import Integrator
from po4ao.control.modal import ModalBasis
from po4ao.control.vibration import VibrationPredictor
from po4ao.loop import AOLoop, LoopModelError
from po4ao.run.frames import loop_of
from po4ao.tuning.delay import delay_check
from po4ao.tuning.trials import Trials, record_pol, steady


def tune_eof(loop: AOLoop, gain: float, settings: EOFConfig | None = None, *, seed: int | None = None,
             record_frames: int = 5000, trial_frames: int = 300, pol: np.ndarray | None = None,
             supervisor: SupervisorConfig | None = DEFAULT_SUPERVISOR, check_delay: bool = True,
             progress: bool = False) -> tuple[Controller, dict[str, Any]]:
    """The EOF predictor tuned on ``loop`` from observations alone: any :class:`~po4ao.loop.AOLoop`, ours or yours.

    An integrator of ``gain`` is recorded for ``record_frames`` frames (or ``pol``, such a record, is given:
    :func:`record_pol`); the history and the regulariser of ``settings`` (:class:`~po4ao.config.EOFConfig`) are
    chosen by the held-out prediction error on the record, and the filter is fitted on all of it, the rolling buffer
    starting with its last ``settings.buffer_frames`` frames. The predictive gain is then chosen by trials of
    ``settings.bootstrap_frames + trial_frames`` frames on the loop among ``settings.gain_candidates`` and the plain
    integrator (from ``seed``'s realisation on a replayable loop, one after the other on a live one). With
    ``settings.vibration_modes`` (default 2: tip and tilt), lines in those modes' record are identified and a
    vibration-aware Kalman filter predicts them (:mod:`po4ao.control.vibration`), if with it the EOF predicts the
    held-out frames better; then every predictive gain is tried with and without it on the loop (``chosen``:
    ``"1+vibration"``, for one), and the loop decides.

    Returns the law (for :class:`~po4ao.LoopController`) and what was tried: under ``supervisor`` (default on, the
    checks PO4AO runs under: :class:`~po4ao.control.eof_supervised.SupervisedEOF`, primed with the integrator trial's
    level), the bare :class:`~po4ao.control.eof.EOFLaw` with ``supervisor=None``, or the integrator itself if it
    scored best (the information says so).

    ``check_delay`` (default): first the loop's delay is measured (:func:`delay_check`); a loop whose delay is not
    the model's ``delay_frames`` is refused (:class:`~po4ao.loop.LoopModelError`), since a predictor fitted on the
    pseudo-open loop of a wrong delay diverges."""
    ec = settings if settings is not None else EOFConfig()
    loop = loop_of(loop)
    delay, leak = loop.model.delay_frames, loop.model.leak
    checked = delay_check(loop, gain, seed=seed) if check_delay else None
    if checked is not None and not checked.agrees:
        raise LoopModelError(
            f"loop_model.delay_frames: the model says {delay}, but the loop answers a command {checked.measured} "
            f"frames after the measurement it was computed from (a dithered integrator's response by lag: "
            + ", ".join(f"{k}: {v:.2f}" for k, v in checked.response.items())
            + "); the EOF's pseudo-open loop needs the loop's real delay: fix the model's delay_frames")
    if pol is None:
        pol = record_pol(loop, seed, gain, record_frames, progress)
    pol = steady(pol)
    bands = (ec.neighbours, *ec.neighbour_candidates)
    predictor, scores = search_predictor(pol, delay, ec.history_candidates, ec.regularization_candidates,
                                         ec.validation_fraction, bands)
    # each variant: (filter, its buffer, the vibration filter or None); "vibration" where the record shows lines and
    # the EOF with the filter predicted the held-out frames better: then both go on trial on the loop
    variants: dict[str, tuple[LinearPredictor, np.ndarray, VibrationPredictor | None]] = {"": (predictor, pol, None)}
    vibration_info = None
    if ec.vibration_modes > 0:
        choice, vibration_info = held_out_vibration(
            pol, min(scores.values()), delay, ec.history_candidates, ec.regularization_candidates,
            ec.validation_fraction, bands, ec.vibration_modes, loop.model.frame_rate_hz,
            ec.vibration_max_lines, ec.vibration_threshold)
        if choice is not None:
            variants["vibration"] = (choice.predictor, choice.line_free, choice.vibration)
    basis = ModalBasis.of(loop.model)
    frames = ec.bootstrap_frames + trial_frames
    skip = ec.bootstrap_frames + trial_frames // 3
    trials = Trials(loop, seed)
    observed: dict[str, float] = {"integrator": trials.run(Integrator(gain), frames, skip).score}
    level = observed["integrator"] if math.isfinite(observed["integrator"]) else None

    def make(key: str, refit: bool = True) -> EOFLaw | SupervisedEOF:
        g, _, variant = key.partition("+")
        filt, buffer, vib = variants[variant]
        law = EOFLaw(basis, filt, gain, delay, leak, ec.refit_every_frames if refit else 0, ec.buffer_frames,
                     filt.neighbours, predictive_gain=float(g), bootstrap_frames=ec.bootstrap_frames, vibration=vib)
        law.buffer.extend(buffer[-ec.buffer_frames:])
        if supervisor is None:
            return law
        law.check_refits = True
        return SupervisedEOF(law, loop.model, supervisor, level)

    keys = [f"{g:g}" + (f"+{variant}" if variant else "") for variant in variants for g in ec.gain_candidates]
    for key in tqdm(keys, desc="EOF gain on the loop", disable=not progress, leave=False):
        # scored with refits off: each candidate starts from the same filter and the same buffer
        observed[key] = trials.run(make(key, refit=False), frames, skip).score
    best = min(observed, key=lambda k: observed[k])
    if vibration_info is not None and vibration_info.get("used"):
        # the held-out frames preferred the filter; the loop has the last word
        vibration_info["used"] = best.endswith("+vibration")
        vibration_info["held_out_better"] = True
    # the integrator's residual over the same held-out frames under the same linear-sensor model
    integ = held_out_integrator_power(pol, gain, delay, leak, ec.validation_fraction)
    info: dict[str, Any] = {"held_out_error": scores, "held_out_integrator_power": integ,
                            "held_out_prediction_power": min(scores.values()), "observed_scores": observed,
                            "chosen": best, "supervised": supervisor is not None, "integrator_level": level,
                            "delay_check": checked.describe() if checked is not None else None,
                            "vibration_selection": vibration_info}
    if best == "integrator":
        return Integrator(gain), info
    ctrl = make(best)
    info.update(ctrl.describe())
    return ctrl, info
