"""Benchmark slice + splat on the full Occ3D grid: forward and forward+backward, CPU (and CUDA when present).

    .venv/bin/python bench/splat.py                 # table
    .venv/bin/python bench/splat.py --json          # one JSON object per line per measurement
    .venv/bin/python bench/splat.py --q 25600 --repeats 3 --six-slices
    .venv/bin/python bench/splat.py --cases sparse_inference --json   # only the node's inference path

Gaussians have realistic scales (0.1-1 m per axis) and are spread uniformly over the grid, z included.
Case "sparse_inference" times what the node does per keyframe / per query, under torch.inference_mode:
slice_at + splat_sparse (min_probability 0.5) for Q = 2,048 with scales 0.1-2 m (the SMALL model's) and
Q = 25,600 with 0.1-1 m, at 1 and at 6 horizon times; it also reports the process CPU time per call
(time.process_time: both threads' work, so wall < CPU when the two cores are free).
Peak memory: CUDA via torch.cuda.max_memory_allocated; CPU as the rise of the process's peak resident set
(VmHWM, reset before each measurement where Linux allows it).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from gem_core.machine import machine_info
from gem_core.config import FORECAST_HORIZONS, OCC3D_GRID
from gem_core.gaussians import GaussianWorld
from gem_core.splat import splat_sparse, splat_to_voxels

SPARSE_CASES = ((2048, 2.0), (25600, 1.0))  # (Q, largest scale in m)
SPARSE_TIMES = {"1.5": [1.5], "0.5:3.0x6": list(FORECAST_HORIZONS)}
PARAMS = ("means", "scales", "quats", "opacity", "logits", "vel_ego", "vel_dyn", "t_anchor", "sigma_t")


def random_world(q: int, device: str, seed: int = 0, max_scale: float = 1.0) -> GaussianWorld:
    g = torch.Generator().manual_seed(seed)
    grid = OCC3D_GRID
    lo = torch.tensor([grid.x_range[0], grid.y_range[0], grid.z_range[0]])
    hi = torch.tensor([grid.x_range[1], grid.y_range[1], grid.z_range[1]])
    planar = torch.tensor([1.0, 1.0, 0.0])
    world = GaussianWorld(
        means=lo + torch.rand(1, q, 3, generator=g) * (hi - lo),
        t_anchor=torch.rand(1, q, generator=g) * 0.5 - 0.5,
        vel_ego=torch.randn(1, q, 3, generator=g) * planar * 3,
        vel_dyn=torch.randn(1, q, 3, generator=g) * planar * 2,
        alpha=torch.rand(1, q, generator=g),
        scales=0.1 + (max_scale - 0.1) * torch.rand(1, q, 3, generator=g),
        quats=torch.randn(1, q, 4, generator=g),
        sigma_t=1.0 + 2.0 * torch.rand(1, q, generator=g),
        opacity=0.05 + 0.9 * torch.rand(1, q, generator=g),
        logits=torch.randn(1, q, 18, generator=g),
    )
    return world.to(device)


def _rss_kb(field: str) -> int:
    with open("/proc/self/status", encoding="utf-8") as f:
        for line in f:
            if line.startswith(field):
                return int(line.split()[1])
    return 0


def _reset_peak(device: str) -> int:
    if device == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        return torch.cuda.memory_allocated()
    try:
        with open("/proc/self/clear_refs", "w", encoding="utf-8") as f:
            f.write("5")  # resets VmHWM to the current RSS
    except OSError:
        pass
    return _rss_kb("VmRSS:") * 1024


def _peak_mb(device: str, base: int) -> float:
    if device == "cuda":
        return (torch.cuda.max_memory_allocated() - base) / 2**20
    return max(_rss_kb("VmHWM:") * 1024 - base, 0) / 2**20


def measure(world: GaussianWorld, times: torch.Tensor, backward: bool, repeats: int, device: str) -> tuple[float, float]:
    """Median wall time (ms) of slice + splat (+ backward) and peak memory (MB) over ``repeats`` runs."""
    def once() -> None:
        out = splat_to_voxels(world.slice_at(times), OCC3D_GRID)
        if backward:
            (out[..., :17].sum() * 1e-3 - out[..., 17].mean()).backward()
        if device == "cuda":
            torch.cuda.synchronize()

    once()  # warm-up (kernel load, allocator)
    base = _reset_peak(device)
    durations = []
    for _ in range(repeats):
        start = time.perf_counter()
        once()
        durations.append((time.perf_counter() - start) * 1000)
    return statistics.median(durations), _peak_mb(device, base)


def measure_sparse(world: GaussianWorld, times: torch.Tensor, repeats: int, device: str) -> tuple[float, float, int]:
    """Median wall and CPU time (ms) of inference slice_at + splat_sparse, and the number of occupied voxels."""
    def once() -> int:
        with torch.inference_mode():
            occ = splat_sparse(world.slice_at(times), OCC3D_GRID, min_probability=0.5)
        if device == "cuda":
            torch.cuda.synchronize()
        return len(occ.indices)

    once()  # warm-up
    walls, cpus = [], []
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        count = once()
        walls.append((time.perf_counter() - wall) * 1000)
        cpus.append((time.process_time() - cpu) * 1000)
    return statistics.median(walls), statistics.median(cpus), count


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--q", type=int, nargs="+", default=[6400, 12800, 25600], help="numbers of Gaussians")
    parser.add_argument("--times", type=float, nargs="+", default=[0.5, 1.37, 3.0], help="query times, s")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--device", nargs="+", default=None, help="default: cpu, plus cuda when present")
    parser.add_argument("--six-slices", action="store_true", help="also one query of 6 times (B*T = 6)")
    parser.add_argument("--json", action="store_true", help="one JSON object per line per measurement")
    parser.add_argument("--cases", nargs="+", choices=("dense", "sparse_inference"), default=["dense", "sparse_inference"],
                        help="dense: splat_to_voxels forward and forward+backward over --q and --times; "
                             "sparse_inference: the node's slice_at + splat_sparse (fixed Q and times, see above)")
    args = parser.parse_args(argv)
    devices = args.device or (["cpu"] + (["cuda"] if torch.cuda.is_available() else []))

    rows = []
    for device in devices:
        for q, max_scale in SPARSE_CASES if "sparse_inference" in args.cases else ():
            world = random_world(q, device, max_scale=max_scale)
            for label, values in SPARSE_TIMES.items():
                times = torch.tensor([values], device=device)
                median_ms, cpu_ms, count = measure_sparse(world, times, args.repeats, device)
                row = {"name": "sparse_inference", "q": q, "device": device, "t": label, "slices": len(values),
                       "max_scale_m": max_scale, "median_ms": round(median_ms, 2), "cpu_ms": round(cpu_ms, 2),
                       "occupied": count, "threads": torch.get_num_threads()}
                rows.append(row)
                if args.json:
                    print(json.dumps({**row, **machine_info()}), flush=True)
        for q in args.q if "dense" in args.cases else ():
            world = random_world(q, device)
            leaves = world.detach()
            for name in PARAMS:
                getattr(leaves, name).requires_grad_(True)
            queries = [(f"{t:g}", torch.full((1, 1), t, device=device)) for t in args.times]
            if args.six_slices:
                queries.append(("0.5:3.0x6", torch.linspace(0.5, 3.0, 6, device=device)[None]))
            for label, times in queries:
                for name, w, backward in (("forward", world, False), ("forward+backward", leaves, True)):
                    with torch.set_grad_enabled(backward):
                        median_ms, peak_mb = measure(w, times, backward, args.repeats, device)
                    row = {"name": f"splat_{name}", "q": q, "device": device, "t": label,
                           "slices": times.shape[1], "median_ms": round(median_ms, 2), "peak_mb": round(peak_mb, 1),
                           "threads": torch.get_num_threads()}
                    rows.append(row)
                    if args.json:
                        print(json.dumps({**row, **machine_info()}), flush=True)
    if not args.json:
        print(f"{'measurement':<26}{'device':<8}{'Q':>7}{'t (s)':>11}{'median ms':>11}{'peak MB':>9}{'CPU ms':>9}")
        for r in rows:
            peak = f"{r['peak_mb']:>9.1f}" if "peak_mb" in r else f"{'':>9}"
            cpu = f"{r['cpu_ms']:>9.1f}" if "cpu_ms" in r else ""
            print(f"{r['name']:<26}{r['device']:<8}{r['q']:>7}{r['t']:>11}{r['median_ms']:>11.1f}{peak}{cpu}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
