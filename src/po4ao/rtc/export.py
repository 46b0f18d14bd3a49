"""``po4ao export``: the real-time step of a trained PO4AO policy as one TorchScript or ONNX file, state explicit.

A real-time computer (RTC) runs, once a frame, ``(increment, obs', act') = step(s_t, obs, act)``:

* ``s_t``: the sensor's signals (``input="signals"``; the step reconstructs ``o_t = R s_t`` with the loop model's
  reconstructor) or the observation ``o_t`` itself (``input="observation"``, for an RTC that reconstructs);
* ``obs``, ``act``: the last ``k`` observations and ``m`` actions as images on the actuator grid, in the loop's
  command unit, oldest first, zeros at the start of a run. The step returns them updated; the RTC keeps them and
  feeds them back next frame (the step itself holds no state);
* ``increment``: the action ``a_t`` as the RTC's actuator vector, in the command unit: exactly what
  :meth:`PO4AOAgent.act <po4ao.control.po4ao.PO4AOAgent.act>` returns, mapped with ``grid.to_vector``. The RTC
  applies ``v_t = clip(leak v_{t-1} + a_t, -stroke, stroke)`` itself (the sidecar states leak and stroke).

Each export writes the model file and a JSON sidecar ``<path>.json`` (shapes, names, units, the grid, the loop's
timing, the policy version, the file's sha256, and the supervisor the step must run under: its settings, the
integrator's gain and level, whether the hand-over was earned), each to a temporary file beside it that is renamed into place only
once the exported file has been loaded back and checked against the network it came from.
"""

from __future__ import annotations

import copy
import hashlib
import inspect
import json
import math
import os
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from po4ao.config import SupervisorConfig
from po4ao.control.po4ao import PO4AOAgent, Policy, PolicySnapshot
from po4ao.control.po4ao.checkpoint import SavedTraining, read_training, resume_state
from po4ao.control.po4ao.state import TrainingState
from po4ao.errors import UserError
from po4ao.infra.io import remove_stale, temp_prefix
from po4ao.loop import LoopModel
from po4ao.rtc.supervised import SIDECAR_SUPERVISOR, supervisor_meta

FORMATS = ("onnx", "torchscript", "npz")
INPUTS = ("signals", "observation")
OPSET = 17
"""ONNX opset of the exported graph (onnxruntime 1.14 and later run it)."""
EXTRA = "pip install 'po4ao[onnx]'"
OUTPUT_NAMES = ("increment", "new_obs_history", "new_act_history")


class ExportError(UserError, ValueError):
    """An export that cannot be made (a bad argument, a policy that does not fit the loop, a missing package); the
    message names the field or file. Nothing is written."""


class ExportedStep(torch.nn.Module):
    """One frame of a PO4AO policy with its history passed in and out (see the module's docstring).

    ``forward(x, obs_history, act_history) -> (increment, new_obs_history, new_act_history)``, with ``x`` the
    ``(n_signals,)`` signals or the ``(n_actuators,)`` observation (``input``), the histories ``(k, ny, nx)`` and
    ``(m, ny, nx)`` and the increment ``(n_actuators,)``; all float32, in the loop's command unit.
    """

    scale: torch.Tensor
    index: torch.Tensor
    reconstructor: torch.Tensor

    def __init__(self, policy: Policy, scale: float, model: LoopModel, input: str = "signals") -> None:
        """``policy``: the network (copied, on the CPU in eval mode); ``scale``: its unit, in command units."""
        super().__init__()
        if input not in INPUTS:
            raise ExportError(f"input: must be one of {', '.join(INPUTS)}, got {str(input)[:40]!r}")
        if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
            raise ExportError(f"scale: must be a finite number > 0 (a trained policy's), got {str(scale)[:40]!r}")
        grid = model.grid
        proj = policy.projection
        if tuple(proj.grid) != grid.shape:
            raise ExportError(f"grid: the policy was built on a {proj.grid[0]}x{proj.grid[1]} grid, the loop model's "
                              f"is {grid.shape[0]}x{grid.shape[1]}")
        if not np.array_equal(proj.active_index.cpu().numpy(), grid.index):
            raise ExportError("grid.index: the policy's actuators are not the loop model's (order or cells differ)")
        self.input = input
        self.k, self.m = int(policy.k), int(policy.m)
        self.shape = grid.shape
        self.cells = int(grid.mask.size)
        self.n_actuators, self.n_signals = model.n_actuators, model.n_signals
        self.policy = copy.deepcopy(policy).to("cpu", torch.float32).eval()
        for p in self.policy.parameters():
            p.requires_grad_(False)
        self.register_buffer("index", torch.tensor(np.array(grid.index), dtype=torch.long))
        self.mask = torch.tensor(np.array(grid.mask), dtype=torch.float32)
        """The active actuators' cells (1) on the grid: what a history the step writes can be non-zero on."""
        self.register_buffer("scale", torch.tensor(float(scale), dtype=torch.float32))
        if input == "signals":
            self.register_buffer("reconstructor", torch.tensor(np.array(model.reconstructor), dtype=torch.float32))

    def forward(self, x: torch.Tensor, obs_history: torch.Tensor,
                act_history: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        o = torch.mv(self.reconstructor, x) if self.input == "signals" else x
        flat = torch.zeros(self.cells, dtype=o.dtype, device=o.device).index_copy(0, self.index, o)
        obs = torch.cat([obs_history[1:], flat.reshape(self.shape).unsqueeze(0)], dim=0)
        state = torch.cat([obs, act_history], dim=0).unsqueeze(0) / self.scale
        action = self.policy(state)[0] * self.scale
        increment = action.reshape(-1).index_select(0, self.index)
        return increment, obs, torch.cat([act_history[1:], action.unsqueeze(0)], dim=0)

    def example_inputs(self, generator: torch.Generator | None = None,
                       magnitude: float = 0.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Inputs of the right shapes: zeros, or normal draws of standard deviation ``magnitude``."""
        shapes = [(self.n_signals if self.input == "signals" else self.n_actuators,), (self.k, *self.shape),
                  (self.m, *self.shape)]
        return tuple(torch.randn(s, generator=generator) * magnitude for s in shapes)  # type: ignore[return-value]

    def specs(self) -> dict[str, list[dict[str, Any]]]:
        """The names, shapes and dtypes of the inputs and outputs (the sidecar's)."""
        x = (self.n_signals,) if self.input == "signals" else (self.n_actuators,)
        ins = [(self.input, x), ("obs_history", (self.k, *self.shape)), ("act_history", (self.m, *self.shape))]
        outs = [(OUTPUT_NAMES[0], (self.n_actuators,)), (OUTPUT_NAMES[1], ins[1][1]), (OUTPUT_NAMES[2], ins[2][1])]
        return {side: [{"name": n, "shape": [int(d) for d in s], "dtype": "float32"} for n, s in spec]
                for side, spec in (("inputs", ins), ("outputs", outs))}


@dataclass(frozen=True)
class ExportResult:
    """What an export wrote."""

    path: Path
    sidecar: Path
    bytes: int
    version: int
    seconds: float
    max_check_error: float
    """Largest difference between the written file and the network on the check frames (command units)."""


def _need(module: str) -> Any:
    try:
        return __import__(module)
    except ImportError:
        raise ExportError(f"format onnx: needs the {module} package ({EXTRA})") from None


def check_format(format: str) -> None:
    """Refuse an unknown format, or ONNX without its packages (onnx to write, onnxruntime to check), before any
    work."""
    if format not in FORMATS:
        raise ExportError(f"format: must be one of {', '.join(FORMATS)}, got {str(format)[:40]!r}")
    if format == "onnx":
        for module in ("onnx", "onnxruntime"):
            _need(module)


def _write_onnx(step: ExportedStep, path: str) -> None:
    names = [spec["name"] for spec in step.specs()["inputs"]]
    # the TorchScript-based exporter: deprecated since torch 2.9 (no longer the default) but needs no onnxscript;
    # torch before 2.5 has no ``dynamo`` argument and uses it anyway
    legacy: dict[str, Any] = {"dynamo": False} if "dynamo" in inspect.signature(torch.onnx.export).parameters else {}
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(step, step.example_inputs(), path, input_names=names, output_names=list(OUTPUT_NAMES),
                          opset_version=OPSET, **legacy)
    import onnx

    onnx.checker.check_model(path)


def numpy_arrays(step: ExportedStep) -> dict[str, np.ndarray]:
    """The fields of a :class:`~po4ao.rtc.runtime.NumpyStep` running ``step``: the network's own weights, its scale,
    base gain and projection, the grid and (input ``signals``) the reconstructor."""
    from po4ao.rtc.runtime import FORMAT

    policy = step.policy
    proj = policy.projection
    out: dict[str, np.ndarray] = {
        "format": np.array(FORMAT), "k": np.array(step.k), "m": np.array(step.m),
        "scale": np.array(float(step.scale)), "base_gain": np.array(float(policy.base_gain)),
        "leaky_slope": np.array(float(policy.net.act.negative_slope)), "complement": np.array(bool(proj.complement)),
        "grid_shape": np.array(step.shape, dtype=np.int64), "index": step.index.numpy().astype(np.int64),
        "proj_left": proj.left.detach().cpu().numpy(), "proj_right": proj.right.detach().cpu().numpy()}
    for i, conv in enumerate(policy.net.convs):
        assert isinstance(conv, torch.nn.Conv2d) and conv.bias is not None
        out[f"conv{i}_weight"] = conv.weight.detach().cpu().numpy()
        out[f"conv{i}_bias"] = conv.bias.detach().cpu().numpy()
    if step.input == "signals":
        out["reconstructor"] = step.reconstructor.numpy()
    return {name: np.array(v, order="C") for name, v in out.items()}  # (ascontiguousarray makes 0-d arrays 1-d)


def numpy_step(source: PO4AOAgent | PolicySnapshot, model: LoopModel, input: str = "signals",
               policy: Policy | None = None) -> Any:
    """A :class:`~po4ao.rtc.runtime.NumpyStep` of ``source`` on ``model``'s loop, in memory (as :func:`export_policy`
    takes its arguments)."""
    from po4ao.rtc.runtime import NumpyStep

    net, scale, _ = _source(source, policy)
    return NumpyStep(numpy_arrays(ExportedStep(net, scale, model, input)), "policy")


def _write_npz(step: ExportedStep, path: str) -> None:
    from po4ao.rtc.runtime import NumpyStep

    NumpyStep(numpy_arrays(step), "policy").save(path)


def _write_torchscript(step: ExportedStep, path: str) -> None:
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # torch.jit is deprecated in recent torch; traced files still load
        traced = torch.jit.trace(step, step.example_inputs(), check_trace=False)
        torch.jit.save(traced, path)


def load_step(path: str | Path, format: str) -> Any:
    """A written step as a callable on numpy arrays (``x, obs_history, act_history``) -> three float32 arrays:
    through onnxruntime for ONNX, ``torch.jit.load`` for TorchScript, :class:`~po4ao.rtc.runtime.NumpyStep` for npz
    (histories set, one step, histories read back)."""
    if format == "npz":
        from po4ao.rtc.runtime import NumpyStep

        runner = NumpyStep.load(path)

        def run_npz(x: np.ndarray, obs: np.ndarray, act: np.ndarray) -> list[np.ndarray]:
            runner.set_histories(obs, act)
            inc = runner.step(x)
            return [inc, *runner.histories()]

        return run_npz
    if format == "onnx":
        ort = _need("onnxruntime")
        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        names = [i.name for i in session.get_inputs()]

        def run_onnx(*arrays: np.ndarray) -> list[np.ndarray]:
            return list(session.run(None, {n: np.asarray(a, dtype=np.float32) for n, a in zip(names, arrays)}))

        return run_onnx
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        module = torch.jit.load(str(path))

    def run_ts(*arrays: np.ndarray) -> list[np.ndarray]:
        with torch.no_grad():
            out = module(*(torch.as_tensor(np.asarray(a, dtype=np.float32)) for a in arrays))
        return [t.numpy() for t in out]

    return run_ts


def _check(step: ExportedStep, path: str, format: str) -> float:
    """Run the written file and the network on two frames (zeros, then random in the policy's scale); raise
    :class:`ExportError` if they differ beyond float32 rounding. Returns the largest difference."""
    run = load_step(path, format)
    gen = torch.Generator().manual_seed(0)
    worst = 0.0
    for magnitude in (0.0, float(step.scale)):
        x, obs, act = step.example_inputs(gen, magnitude)
        inputs = (x, obs * step.mask, act * step.mask)  # histories as the step writes them
        with torch.no_grad():
            want = [t.numpy() for t in step(*inputs)]
        got = run(*(t.numpy() for t in inputs))
        for name, w, g in zip(OUTPUT_NAMES, want, got):
            err = float(np.max(np.abs(w - g))) if w.size else 0.0
            if not (err <= 1e-4 * float(np.max(np.abs(w), initial=0.0)) + 1e-6 * float(step.scale)):
                raise ExportError(f"{format}: the written file's {name} differs from the policy's by {err:.3g}")
            worst = max(worst, err)
    return worst


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _source(source: PO4AOAgent | PolicySnapshot, policy: Policy | None) -> tuple[Policy, float, int]:
    """(network, scale, version) of an agent, or of a snapshot loaded into a copy of ``policy``."""
    if isinstance(source, PO4AOAgent):
        return source.policy, float(source.scale), int(source.version)
    if isinstance(source, PolicySnapshot):
        if policy is None:
            raise ExportError("policy: a snapshot needs the network its weights belong to")
        net = copy.deepcopy(policy).cpu()
        try:
            net.load_state_dict(source.weights)
        except (RuntimeError, KeyError, TypeError) as exc:
            raise ExportError(f"policy: the snapshot's weights do not fit ({str(exc).splitlines()[0][:160]})") \
                from None
        return net, float(source.scale), int(source.version)
    raise ExportError(f"source: must be a PO4AOAgent or a PolicySnapshot, got {type(source).__name__}")


def export_training(state: TrainingState, model: LoopModel, path: str | Path, format: str = "onnx",
                    input: str = "signals") -> ExportResult:
    """Export the deployed policy of a training (:meth:`TrainingState.deployed`) with the supervisor it ran under:
    its settings, the tuned integrator's gain and measured level, and whether the hand-over was earned."""
    if not state.learner.scale > 0:
        raise ExportError("export: no episode was trained yet, there is no policy to export")
    return export_policy(state.deployed(), model, path, format, gain=state.gain, input=input,
                         policy=state.learner.policy, supervisor=state.supervisor_cfg,
                         level=state.integrator_level, handed_over=state.handed_over)


def export_policy(source: PO4AOAgent | PolicySnapshot, model: LoopModel, path: str | Path, format: str = "onnx",
                  gain: float | None = None, input: str = "signals", policy: Policy | None = None,
                  supervisor: SupervisorConfig | None = None, level: float | None = None,
                  handed_over: bool = False) -> ExportResult:
    """Write the real-time step of ``source`` on ``model``'s loop to ``path`` (and its sidecar ``<path>.json``).

    ``source``: an agent (its network, scale and version) or a snapshot, whose weights are loaded into a copy of
    ``policy`` (the network they belong to, e.g. ``TrainingState.learner.policy``). ``gain``: the integrator gain
    the policy is built on (default: the policy's own base gain). The sidecar's ``supervisor`` says what the step
    runs under (:func:`po4ao.rtc.supervised.load_supervised` builds it): ``supervisor`` (default settings if None),
    the integrator ``gain`` and ``level``, and ``handed_over`` (the hand-over was earned: the step is offered at
    once). Both files appear whole or not at all."""
    from po4ao.version import __version__

    check_format(format)
    net, scale, version = _source(source, policy)
    step = ExportedStep(net, float(scale), model, input)
    base_gain = float(net.base_gain)
    gain = base_gain if gain is None else float(gain)
    guard = supervisor_meta(supervisor or SupervisorConfig(), gain, level, handed_over)
    target = Path(path)
    sidecar = target.with_name(target.name + ".json")
    if target.is_dir() or not target.parent.is_dir():
        raise ExportError(f"path {target}: " + ("is a folder" if target.is_dir() else
                                                f"its folder {target.parent} does not exist"))
    start = time.perf_counter()
    temps: list[str] = []
    try:
        for t in (target, sidecar):
            remove_stale(t)
            fd, name = tempfile.mkstemp(dir=target.parent, prefix=temp_prefix(t))
            os.close(fd)
            temps.append(name)
        {"onnx": _write_onnx, "torchscript": _write_torchscript, "npz": _write_npz}[format](step, temps[0])
        error = _check(step, temps[0], format)
        size = os.path.getsize(temps[0])
        stroke = model.stroke if math.isfinite(model.stroke) else None
        meta = {"format": format, "opset": OPSET if format == "onnx" else None, "input": input,
                "k": step.k, "m": step.m, "n_signals": model.n_signals, "n_actuators": model.n_actuators,
                "grid_shape": list(model.grid.shape), "grid_index": [int(i) for i in model.grid.index],
                "delay_frames": model.delay_frames, "leak": model.leak, "stroke": stroke,
                "gain": gain, "base_gain": base_gain, "unit": model.unit, "scale": float(scale),
                "policy_version": int(version), "frame_rate_hz": model.frame_rate_hz, **step.specs(),
                "histories": "images in the command unit, oldest first, zeros at the start; feed back the new ones",
                "command": "v_t = clip(leak * v_{t-1} + increment, -stroke, stroke) (stroke null: no clip)",
                "file": target.name, "bytes": size, "sha256": _sha256(temps[0]),
                SIDECAR_SUPERVISOR: guard, "po4ao_version": __version__, "torch_version": torch.__version__}
        Path(temps[1]).write_text(json.dumps(meta, indent=2) + "\n")
        mask = os.umask(0)
        os.umask(mask)
        for name in temps:
            os.chmod(name, 0o666 & ~mask)
        os.replace(temps[0], target)
        os.replace(temps[1], sidecar)
    except OSError as exc:
        raise ExportError(f"path {target}: cannot be written ({exc.strerror or exc})") from None
    finally:
        for name in temps:
            if os.path.exists(name):
                os.unlink(name)
    return ExportResult(target, sidecar, size, int(version), time.perf_counter() - start, error)


def export_checkpoint(checkpoint_dir: str | Path | SavedTraining, out: str | Path, format: str = "onnx",
                      model: LoopModel | str | Path | None = None, cache_dir: str | Path | None = None,
                      input: str = "signals") -> ExportResult:
    """Export the deployed policy (:meth:`TrainingState.deployed`) of the training saved in ``checkpoint_dir`` (a
    run folder or its ``checkpoint/``, or the checkpoint already read with :func:`~po4ao.control.po4ao.checkpoint.read_training`).

    ``model``: the loop it runs on (a :class:`LoopModel` or its file, :meth:`LoopModel.load`), which must be the
    one it was trained on; None rebuilds our simulated bench's from the checkpoint's config (calibration cache in
    ``cache_dir``)."""
    check_format(format)
    saved = checkpoint_dir if isinstance(checkpoint_dir, SavedTraining) else read_training(checkpoint_dir)
    if not saved.meta["scale_nm"] > 0:
        raise ExportError(f"{saved.where}: scale_nm is 0: no episode was trained yet, there is no policy to export")
    if model is None:
        from po4ao.sim import make_loop

        loop_model = make_loop(saved.cfg, cache_dir).model
    else:
        loop_model = model if isinstance(model, LoopModel) else LoopModel.load(model)
    return export_training(resume_state(saved, loop_model), loop_model, out, format, input)
