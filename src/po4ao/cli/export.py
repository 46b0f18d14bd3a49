"""``po4ao export``: its arguments (:func:`add_parser`) and what it does (:func:`run`)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from po4ao.cli.common import (
    CLIError,
    claim_output,
    preflight,
)


def add_parser(sub: Any) -> None:
    p = sub.add_parser("export", help="write a checkpoint's deployed policy as one real-time step (ONNX, "
                                      "TorchScript or a numpy step file) and its JSON sidecar")
    p.add_argument("--checkpoint", required=True, metavar="DIR", help="run folder or its checkpoint/ folder")
    p.add_argument("--format", required=True, choices=("onnx", "torchscript", "npz"),
                   help="onnx (needs the onnx extra), torchscript, or npz (po4ao.rtc.runtime.NumpyStep: numpy only, the "
                        "fastest on a CPU)")
    p.add_argument("--out", required=True, metavar="PATH", help="the file to write; the sidecar is PATH.json")
    p.add_argument("--model", default=None, metavar="LOOPMODEL_FILE",
                   help="the loop model (FITS or npz) to run on (default: the checkpoint's simulated bench)")
    p.add_argument("--input", choices=("signals", "observation"), default="signals",
                   help="what the step takes: sensor signals (it reconstructs) or the observation o_t = R s_t")
    p.add_argument("--cache-dir", default=None)


def _export_target(text: str) -> Path:
    """``--out`` of an export: a file in an existing, writable folder (checked before any work)."""
    import tempfile

    out = Path(text)
    if not text.strip() or out.name in ("", ".", ".."):
        raise CLIError(f"--out {text!r}: name the file to write")
    if out.is_dir():
        raise CLIError(f"--out {out}: is a folder; name the file to write")
    folder = out.parent
    for p in (folder, *folder.parents):
        if p.exists() and not p.is_dir():
            raise CLIError(f"--out {out}: {p} is not a folder")
    if not folder.is_dir():
        raise CLIError(f"--out {out}: the folder {folder} does not exist")
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise CLIError(f"--out {out}: cannot be written ({exc.strerror or exc})") from None
    return out


def run(args: argparse.Namespace) -> int:
    from po4ao.control.po4ao.checkpoint import read_training
    from po4ao.loop import LoopModel, LoopModelError
    from po4ao.rtc.export import ExportError, check_format, export_checkpoint

    try:
        check_format(args.format)
        out = _export_target(args.out)
        model = None
        if args.model is not None:
            try:
                model = LoopModel.load(args.model)
            except LoopModelError as exc:
                raise CLIError(f"--model {exc}") from None
        saved = read_training(args.checkpoint)
        if model is None:
            preflight(saved.cfg, args.cache_dir)
        claim_output(out)  # the file and its sidecar are one pair: no second export may interleave its own
        result = export_checkpoint(saved, out, args.format, model, args.cache_dir, args.input)
    except ExportError as exc:
        raise CLIError(str(exc)) from None
    print(f"policy version {result.version} exported to {result.path} ({args.format}, input {args.input}, "
          f"{result.bytes} bytes, {result.seconds:.2f} s)")
    print(f"sidecar: {result.sidecar}")
    return 0
