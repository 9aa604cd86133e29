"""Benchmark of the GEM network: per-frame latency, query latency, parameter count, peak memory.

Per-frame latency = what a streaming node does for each new synchronised frame: encode the new frame's
N images, then refine + heads with the cached features of the other T - 1 history frames. Query latency =
slice the world at one t and splat it sparsely (``gem_core.splat.splat_sparse``). SMALL runs on the CPU;
PAPER also runs when CUDA is present.

Also: the node's per-keyframe splat (six horizons 0.5 ... 3 s, one sparse call each), and every row once per
encoder precision (float32, and bfloat16 where ``encoder_precision: auto`` picks it, i.e. CPUs with AMX) and
per network runtime (``eager`` PyTorch, and ``torchscript``: gem_core.runtime.TracedStreamer, as gem_node runs it).
``--checkpoint`` times a trained model (e.g. the shipped ``models/gem_small_synth.pt``, whose 2 m Gaussians
make the splat far dearer than a random initialisation's) instead of a random one.

Usage::

    .venv/bin/python bench/model.py [--preset SMALL] [--checkpoint models/gem_small_synth.pt] [--device cpu]
        [--repeats 10] [--encoder-precision float32 --encoder-precision bfloat16] [--runtime eager] [--json]

``--json`` prints one JSON object per line with keys name, preset, device, encoder_dtype, runtime, median_ms,
peak_mb, params.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gem_core.machine import machine_info  # noqa: E402
from gem_core.backbone import ENCODER_PRECISIONS, encoder_inference_dtype  # noqa: E402
from gem_core.config import FORECAST_HORIZONS, PRESETS, ModelConfig  # noqa: E402
from gem_core.model import GEM, GEMInput  # noqa: E402
from gem_core.ort_encoder import onnxruntime_available  # noqa: E402


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _peak_mb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: kB -> MiB (process peak RSS)


def _median_ms(fn, device: torch.device, repeats: int, warmup: int = 2) -> float:  # type: ignore[no-untyped-def]
    for _ in range(warmup):
        fn()
    _sync(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        _sync(device)
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def bench_preset(name: str, cfg: ModelConfig, device: torch.device, repeats: int,
                 encoder_dtype: torch.dtype = torch.float32, checkpoint: str | None = None,
                 runtime: str = "eager", encoder_runtime: str = "torch") -> list[dict]:
    """Rows {name, preset, device, encoder_dtype, runtime, encoder_runtime, median_ms, peak_mb, params} for one
    preset on one device; ``encoder_runtime`` "onnxruntime" encodes with gem_core.ort_encoder.OnnxEncoder (float32,
    CPU), as gem_node does with ``encoder_runtime: auto`` on CPUs without AMX."""
    torch.manual_seed(0)
    if checkpoint:
        from gem_core.checkpoint import load_model

        model, _ = load_model(checkpoint, expected_cfg=cfg, device=device)
    else:
        model = GEM(cfg).to(device)
    model.eval().encoder.set_inference_dtype(encoder_dtype)
    params = model.num_parameters()
    inp = GEMInput.example(cfg).to(device)
    rows = []
    dtype_name = str(encoder_dtype).removeprefix("torch.")
    onnx = None
    if encoder_runtime == "onnxruntime":
        from gem_core.ort_encoder import OnnxEncoder

        onnx = OnnxEncoder(model.encoder, cfg.num_cameras, cfg.image_size)
    if runtime == "torchscript":
        from gem_core.runtime import TracedStreamer

        traced = TracedStreamer(model, trace_encoder=onnx is None)
        encode, forward = traced.encode, lambda x, feats: traced.forward(x, feats)[0]
    else:
        encode, forward = model.encode, lambda x, feats: model(x, features=feats).world
    if onnx is not None:
        encode = onnx.encode
    with torch.inference_mode():
        cache = list(model(inp).frame_features)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)

        def per_frame() -> None:
            forward(inp, cache[1:] + [encode(inp.images[:, -1])])

        rows.append({"name": "per_frame", "preset": name, "device": str(device),
                     "median_ms": _median_ms(per_frame, device, repeats), "peak_mb": _peak_mb(device),
                     "params": params})
        rows.append({"name": "encode_frame", "preset": name, "device": str(device),
                     "median_ms": _median_ms(lambda: encode(inp.images[:, -1]), device, repeats),
                     "peak_mb": _peak_mb(device), "params": params})
        rows.append({"name": "refine", "preset": name, "device": str(device),
                     "median_ms": _median_ms(lambda: forward(inp, cache), device, repeats),
                     "peak_mb": _peak_mb(device), "params": params})
        world = forward(inp, cache)
        try:
            from gem_core.splat import splat_sparse
        except ImportError:  # the splat module has not landed in this checkout
            splat_sparse = None
        if splat_sparse is not None:
            rows.append({"name": "query_t1s", "preset": name, "device": str(device),
                         "median_ms": _median_ms(lambda: splat_sparse(world.slice_at(1.0), cfg.grid), device,
                                                 repeats),
                         "peak_mb": _peak_mb(device), "params": params})

            def six_horizons() -> None:
                for t in FORECAST_HORIZONS:
                    splat_sparse(world.slice_at(t), cfg.grid)

            rows.append({"name": "splat_6_horizons", "preset": name, "device": str(device),
                         "median_ms": _median_ms(six_horizons, device, repeats),
                         "peak_mb": _peak_mb(device), "params": params})
    for row in rows:
        row["encoder_dtype"] = dtype_name
        row["runtime"] = runtime
        row["encoder_runtime"] = encoder_runtime
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=sorted(PRESETS), action="append",
                        help="preset(s) to run (default: SMALL on CPU, plus PAPER when CUDA is present)")
    parser.add_argument("--device", default=None, help="torch device (default: cuda if present for PAPER)")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--checkpoint", default=None, help="a trained model of the (single) preset")
    parser.add_argument("--encoder-precision", choices=ENCODER_PRECISIONS, action="append",
                        help="encoder precision(s) (default: float32, plus what 'auto' picks if different)")
    parser.add_argument("--runtime", choices=("eager", "torchscript"), action="append",
                        help="network runtime(s) (default: both)")
    parser.add_argument("--encoder-runtime", choices=("torch", "onnxruntime"), action="append",
                        help="what runs the encoder (default: torch, plus onnxruntime for a float32 CPU encoder "
                             "when it is installed)")
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    runs: list[tuple[str, torch.device]] = []
    if args.preset:
        default = "cuda" if torch.cuda.is_available() else "cpu"
        runs = [(p, torch.device(args.device or default)) for p in args.preset]
    else:
        runs = [("SMALL", torch.device(args.device or "cpu"))]
        if torch.cuda.is_available():
            runs.append(("PAPER", torch.device("cuda")))
    if args.checkpoint and len(runs) != 1:
        parser.error("--checkpoint needs exactly one preset")
    for name, device in runs:
        dtypes: list[torch.dtype] = []
        for precision in args.encoder_precision or ["float32", "auto"]:
            dtype = encoder_inference_dtype(precision, device)
            if dtype not in dtypes:
                dtypes.append(dtype)
        combos = []
        for dtype in dtypes:
            fits_onnx = dtype == torch.float32 and device.type == "cpu"
            default_encoders = ["torch"] + (["onnxruntime"] if fits_onnx and onnxruntime_available() else [])
            for encoder_runtime in args.encoder_runtime or default_encoders:
                if encoder_runtime == "onnxruntime" and not fits_onnx:
                    continue  # ONNX Runtime runs the float32 encoder on the CPU only
                combos += [(dtype, r, encoder_runtime) for r in args.runtime or ["eager", "torchscript"]]
        for dtype, runtime, encoder_runtime in combos:
            for row in bench_preset(name, PRESETS[name], device, args.repeats, dtype, args.checkpoint, runtime,
                                    encoder_runtime):
                if args.json:
                    print(json.dumps({**row, **machine_info()}), flush=True)
                else:
                    print(f"{row['preset']:>16} {row['device']:>6} {row['encoder_dtype']:>8} {row['runtime']:>11} "
                          f"{row['encoder_runtime']:>11} "
                          f"{row['name']:>16}: "
                          f"{row['median_ms']:9.1f} ms  peak {row['peak_mb']:8.0f} MiB  params {row['params']:,}",
                          flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
