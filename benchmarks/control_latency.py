"""Control-step latency at batch 1, against the FLOP bound measured in the same run.

    python benchmarks/control_latency.py [--steps 100000] [--presets lab vlt elt] [--threads 1 2]
                                         [--backends eager torchscript onnxruntime] [--device cpu|cuda]

One step is what the RTC runs each frame: reconstruction ``o = R s``, the policy network on the last k observations
and m actions, the KL projection, the histories updated. Three implementations of that step:

* ``eager``: :class:`~po4ao.control.po4ao.RealTimePipeline` (PyTorch, preallocated ring buffers, inference mode), what
  :class:`~po4ao.control.po4ao.PO4AOAgent` runs in the loop;
* ``torchscript``: ``po4ao export``'s :class:`~po4ao.rtc.export.ExportedStep`, traced, frozen and optimised for inference,
  its histories fed back as tensors;
* ``onnxruntime``: the same step exported to ONNX, run by onnxruntime (the ``onnx`` extra) on numpy arrays;
* ``numpy``: :class:`po4ao.rtc.runtime.NumpyStep` (``po4ao export --format npz``), each convolution one BLAS GEMM on
  the padded image, the histories rings, numpy's BLAS pool limited to the case's threads;
* ``numpy-split``: the same step with its frame split at the measurement: :meth:`~po4ao.rtc.runtime.NumpyStep.prepare`
  (the first layer on the older frames) runs untimed between frames, as an RTC runs it while the next frame is read
  out, and the time is that of :meth:`~po4ao.rtc.runtime.NumpyStep.finish`: signals in, command out (the latency).

Each case times ``--steps`` consecutive steps one by one (median, p99, p99.9, worst). The step's FLOP count (the
convolutions over the whole grid, the reconstructor and the projection as dense products) over the machine's float32
GEMM rate (a 2048^3 product, the faster of ``torch.mm`` and numpy's, best of 5, measured at the same thread count
just before the case) is its *FLOP bound*: what the step would take at the GEMM's rate. The reconstruction and the
projection are matrix-vector products, which read each matrix element once for two FLOPs: their floor is the memory
read, so the *roofline bound* counts them at the rate a matrix-vector product of the reconstructor's size reads
memory (best of 20, same threads) and the convolutions at the GEMM rate. ``numpy-split`` rows are against the
bounds of what :meth:`~po4ao.rtc.runtime.NumpyStep.finish` computes. Geometries are those of the presets (active actuators, sensor signals);
matrix values are random, which does not change the cost. Writes ``benchmarks/results/control_latency[_cuda].json``.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
from threadpoolctl import threadpool_limits
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, write_json

from po4ao.config import load_config
from po4ao.control.po4ao import KLProjection, PO4AOAgent, Policy, RealTimePipeline
from po4ao.loop import ActuatorGrid
from po4ao.sim.optics import active_actuators, make_pupil, valid_subapertures


def geometry(preset: str) -> dict:
    cfg = load_config(preset)
    pupil = make_pupil(cfg.telescope)
    active = active_actuators(cfg.dm, pupil).reshape(cfg.dm.actuators_across, -1)
    n_valid = int(valid_subapertures(pupil, cfg.wfs.subapertures).sum())  # the sensor's own rule
    n_signals = 2 * n_valid if cfg.wfs.signal == "slopes" else 4 * n_valid
    return {"preset": preset, "grid": int(cfg.dm.actuators_across), "n_actuators": int(active.sum()),
            "n_signals": n_signals, "n_controlled": round(cfg.loop.kl_fraction * (active.sum() - 1)),
            "k": cfg.po4ao.history_obs, "m": cfg.po4ao.history_act, "filters": cfg.po4ao.filters,
            "layers": cfg.po4ao.layers, "active": active}


def build(g: dict, device: torch.device) -> tuple[Policy, SimpleNamespace]:
    """A random policy of the preset's size and the loop model fields the step reads."""
    rng = np.random.default_rng(0)
    n_act, n_c = g["n_actuators"], g["n_controlled"]
    complement = (n_act - n_c) < n_c  # the cheaper of the two equal forms, as the projection factors pick it
    width = n_act - n_c if complement else n_c
    left = torch.as_tensor(rng.normal(size=(n_act, width)).astype(np.float32) / np.sqrt(n_act))
    right = torch.as_tensor(rng.normal(size=(width, n_act)).astype(np.float32) / np.sqrt(width))
    grid = ActuatorGrid(g["active"])
    proj = KLProjection(left, right, torch.as_tensor(grid.index.copy()), grid.shape, complement)
    torch.manual_seed(0)
    policy = Policy(g["k"], g["m"], g["filters"], g["layers"], 0.01, proj, base_gain=0.5)
    with torch.no_grad():  # a trained-looking correction (the untrained last layer is zero)
        for p in policy.net.parameters():
            p.add_(0.01 * torch.randn_like(p))
    rec = (rng.normal(size=(n_act, g["n_signals"])) / np.sqrt(g["n_signals"])).astype(np.float32)
    model = SimpleNamespace(grid=grid, reconstructor=rec, n_actuators=n_act, n_signals=g["n_signals"])
    g["projection_width"] = width
    return policy.to(device).eval(), model


def flops(g: dict) -> dict:
    """Multiply-adds x 2 of one step: convolutions over the whole grid, the reconstructor, the two projection
    factors (the policy's integrator term, masks and copies are not counted)."""
    n, cells = g["grid"], g["grid"] ** 2
    widths = [g["k"] + g["m"]] + [g["filters"]] * (g["layers"] - 1) + [1]
    conv = sum(2 * a * b * 9 * cells for a, b in itertools.pairwise(widths))
    rec = 2 * g["n_actuators"] * g["n_signals"]
    proj = 2 * 2 * g["n_actuators"] * g["projection_width"]
    first_old = 2 * (widths[0] - 1) * widths[1] * 9 * cells  # the first layer on all but the newest observation
    return {"conv": conv, "reconstruction": rec, "projection": proj, "total": conv + rec + proj, "grid": n,
            "prepare": first_old, "finish": conv - first_old + rec + proj}


def bounds(g: dict, f: dict, gemm: float, gemv_bytes_s: float, split: bool) -> dict:
    """The FLOP bound and the roofline bound (ms) of a step, or of its latency part (``split``)."""
    conv = f["conv"] - (f["prepare"] if split else 0)
    matrix_bytes = 4 * (g["n_actuators"] * g["n_signals"] + 2 * g["n_actuators"] * g["projection_width"])
    flop = (conv + f["reconstruction"] + f["projection"]) / gemm
    roof = conv / gemm + max(matrix_bytes / gemv_bytes_s, (f["reconstruction"] + f["projection"]) / gemm)
    return {"bound_ms": flop * 1e3, "roofline_ms": roof * 1e3}


def _best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def gemm_rate(device: torch.device, size: int = 2048) -> float:
    """Float32 GEMM rate (FLOP/s) of this machine at the current thread count: best of 5, the faster of torch's
    and (on the CPU) numpy's BLAS."""
    a = torch.randn(size, size, device=device)
    b = torch.randn(size, size, device=device)

    def torch_mm():
        torch.mm(a, b)
        if device.type == "cuda":
            torch.cuda.synchronize()
    best = _best(torch_mm, 5)
    if device.type == "cpu":
        an, bn = a.numpy(), b.numpy()
        best = min(best, _best(lambda: an @ bn, 5))
    return 2 * size**3 / best


def gemv_rate(rows: int, cols: int) -> float:
    """Bytes/s a float32 matrix-vector product of this shape reads (numpy's BLAS, best of 20; a fresh matrix)."""
    a = np.random.default_rng(2).normal(size=(rows, cols)).astype(np.float32)
    x = np.ones(cols, np.float32)
    out = np.empty(rows, np.float32)
    return a.nbytes / _best(lambda: np.matmul(a, x, out=out), 20)


def _stats(t_ns: np.ndarray) -> dict:
    ms = t_ns / 1e6
    return {"median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
            "p999_ms": float(np.percentile(ms, 99.9)), "max_ms": float(ms.max()), "mean_ms": float(ms.mean()),
            "steps": int(ms.size)}


def time_steps(step, steps: int, warmup: int, desc: str, max_seconds: float, between=None) -> dict:
    """``steps`` consecutive steps timed one by one, stopping early after ``max_seconds`` (the count is reported);
    ``between`` (if any) runs before each step, timed apart (``prepare_*`` fields)."""
    for _ in range(warmup):
        if between is not None:
            between()
        step()
    t = np.empty(steps, dtype=np.int64)
    tb = np.zeros(steps, dtype=np.int64)
    clock = time.perf_counter_ns
    stop = clock() + int(max_seconds * 1e9)
    done = steps
    for i in tqdm(range(steps), desc=desc, mininterval=2.0, leave=False):
        if between is not None:
            tb0 = clock()
            between()
            tb[i] = clock() - tb0
        t0 = clock()
        step()
        t1 = clock()
        t[i] = t1 - t0
        if t1 > stop:
            done = i + 1
            break
    out = _stats(t[:done])
    if between is not None:
        out.update({f"prepare_{k}": v for k, v in _stats(tb[:done]).items() if k != "steps"})
    out["stopped_early"] = done < steps
    return out


def stepper(backend: str, policy: Policy, model: SimpleNamespace, device: torch.device, threads: int, tmp: Path):
    """(a no-argument function that runs one step with fresh-looking signals, state carried between calls; the part
    that runs between frames, or None)."""
    rng = np.random.default_rng(1)
    signals = rng.normal(size=(64, model.n_signals)).astype(np.float32)  # cycled through
    counter = itertools.count()
    if backend == "eager":
        agent = PO4AOAgent(policy, 1.0, model.grid.shape, device)
        pipe = RealTimePipeline(agent, model.reconstructor, model.grid)
        s = torch.as_tensor(signals, device=device)

        def step():
            out = pipe(s[next(counter) % 64])
            if device.type == "cuda":
                torch.cuda.synchronize()
            return out
        return step, None
    from po4ao.rtc.export import ExportedStep, _write_npz, _write_onnx

    exported = ExportedStep(policy.cpu(), 1.0, model, "signals")
    if backend in ("numpy", "numpy-split"):
        from po4ao.rtc.runtime import NumpyStep

        path = tmp / f"step_{model.n_actuators}.npz"
        _write_npz(exported, str(path))  # as `po4ao export --format npz` writes it
        runner = NumpyStep.load(path)
        inc = np.empty(model.n_actuators, np.float32)
        if backend == "numpy":
            return (lambda: runner.step(signals[next(counter) % 64], inc)), None
        return (lambda: runner.finish(signals[next(counter) % 64], inc)), runner.prepare
    hist = [torch.zeros(policy.k, *model.grid.shape), torch.zeros(policy.m, *model.grid.shape)]
    if backend == "torchscript":
        with torch.no_grad():
            traced = torch.jit.trace(exported, (torch.as_tensor(signals[0]), *hist))
            traced = torch.jit.optimize_for_inference(torch.jit.freeze(traced.eval()))
        s = torch.as_tensor(signals)
        state = list(hist)

        def step():
            with torch.inference_mode():
                inc, state[0], state[1] = traced(s[next(counter) % 64], state[0], state[1])
            return inc
        return step, None
    if backend == "onnxruntime":
        import onnxruntime as ort

        path = tmp / f"step_{model.n_actuators}.onnx"
        _write_onnx(exported, str(path))  # as `po4ao export` writes it
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        state_np = [h.numpy() for h in hist]

        def step():
            inc, state_np[0], state_np[1] = sess.run(None, {"signals": signals[next(counter) % 64],
                                                            "obs_history": state_np[0], "act_history": state_np[1]})
            return inc
        return step, None
    raise ValueError(f"backend: {backend}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--steps", type=int, default=100_000, help="timed steps per case (lab and vlt)")
    ap.add_argument("--elt-steps", type=int, default=2_000, help="timed steps per case at elt size")
    ap.add_argument("--presets", nargs="+", default=["lab", "vlt", "elt"])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--backends", nargs="+", default=["eager", "torchscript", "onnxruntime", "numpy", "numpy-split"])
    ap.add_argument("--max-seconds", type=float, default=300.0, help="time limit of one case (steps done are reported)")
    ap.add_argument("--out", default=None, help="result file name (default control_latency[_cuda].json)")
    args = ap.parse_args()
    device = torch.device(args.device)
    backends = args.backends if device.type == "cpu" else ["eager"]
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for preset in args.presets:
            g = geometry(preset)
            policy, model = build(g, device)
            f = flops(g)
            steps = args.elt_steps if preset == "elt" else args.steps
            for threads in (args.threads if device.type == "cpu" else [torch.get_num_threads()]):
                torch.set_num_threads(threads)
                with threadpool_limits(threads):  # numpy's BLAS: the numpy backends' products and the rates
                    rate = gemm_rate(device)
                    gemv = gemv_rate(g["n_actuators"], g["n_signals"])
                    for backend in backends:
                        fn, between = stepper(backend, policy.to(device), model, device, threads, Path(tmp))
                        r = time_steps(fn, steps, min(500, steps // 10 + 1), f"{preset} {backend} {threads}t",
                                       args.max_seconds, between)
                        split = between is not None
                        b = bounds(g, f, rate, gemv, split)
                        work = f["finish"] if split else f["total"]
                        row = {"preset": preset, "backend": backend, "threads": threads, "device": str(device),
                               **{k: v for k, v in g.items() if k != "active"}, "flops": f,
                               "gemm_gflops": rate / 1e9, "gemv_gb_s": gemv / 1e9, **b,
                               "p99_over_bound": r["p99_ms"] / b["bound_ms"],
                               "p99_over_roofline": r["p99_ms"] / b["roofline_ms"],
                               "achieved_gflops_median": work / (r["median_ms"] * 1e-3) / 1e9, **r}
                        results.append(row)
                        print(f"{preset:4s} {backend:12s} {threads}t: median {r['median_ms']:.3f} ms, "
                              f"p99 {r['p99_ms']:.3f}, p99.9 {r['p999_ms']:.3f}, max {r['max_ms']:.3f} ms over "
                              f"{r['steps']} steps; {work / 1e6:.1f} MFLOP, GEMM {rate / 1e9:.1f} GFLOP/s, "
                              f"matrix reads {gemv / 1e9:.1f} GB/s -> FLOP bound {b['bound_ms']:.3f} ms "
                              f"(p99 {row['p99_over_bound']:.2f}x), roofline {b['roofline_ms']:.3f} ms "
                              f"(p99 {row['p99_over_roofline']:.2f}x)"
                              + (f"; prepare median {r['prepare_median_ms']:.3f} ms" if split else ""), flush=True)
    # two threads against one, per preset and backend (p99)
    speedups = []
    for (preset, backend), rows in itertools.groupby(sorted(results, key=lambda r: (r["preset"], r["backend"])),
                                                     key=lambda r: (r["preset"], r["backend"])):
        by = {r["threads"]: r for r in rows}
        if 1 in by and 2 in by:
            speedups.append({"preset": preset, "backend": backend,
                             "p99_speedup_2_threads": by[1]["p99_ms"] / by[2]["p99_ms"],
                             "median_speedup_2_threads": by[1]["median_ms"] / by[2]["median_ms"]})
    name = args.out or ("control_latency.json" if device.type == "cpu" else f"control_latency_{device.type}.json")
    write_json(name, {"machine": machine(), "results": results, "thread_speedups": speedups})


if __name__ == "__main__":
    main()
