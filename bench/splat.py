"""Benchmark slice + splat on the full Occ3D grid: forward and forward+backward, CPU (and CUDA when present).

    .venv/bin/python bench/splat.py                 # table
    .venv/bin/python bench/splat.py --json          # one JSON object per line per measurement
    .venv/bin/python bench/splat.py --q 25600 --repeats 3 --six-slices

Gaussians have realistic scales (0.1-1 m per axis) and are spread uniformly over the grid, z included.
Peak memory: CUDA via torch.cuda.max_memory_allocated; CPU as the rise of the process's peak resident set
(VmHWM, reset before each measurement where Linux allows it).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from gem_core.config import OCC3D_GRID
from gem_core.gaussians import GaussianWorld
from gem_core.splat import splat_to_voxels

PARAMS = ("means", "scales", "quats", "opacity", "logits", "vel_ego", "vel_dyn", "t_anchor", "sigma_t")


def random_world(q: int, device: str, seed: int = 0) -> GaussianWorld:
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
        scales=0.1 + 0.9 * torch.rand(1, q, 3, generator=g),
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--q", type=int, nargs="+", default=[6400, 12800, 25600], help="numbers of Gaussians")
    parser.add_argument("--times", type=float, nargs="+", default=[0.5, 1.37, 3.0], help="query times, s")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--device", nargs="+", default=None, help="default: cpu, plus cuda when present")
    parser.add_argument("--six-slices", action="store_true", help="also one query of 6 times (B*T = 6)")
    parser.add_argument("--json", action="store_true", help="one JSON object per line per measurement")
    args = parser.parse_args(argv)
    devices = args.device or (["cpu"] + (["cuda"] if torch.cuda.is_available() else []))

    rows = []
    for device in devices:
        for q in args.q:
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
                        print(json.dumps(row), flush=True)
    if not args.json:
        print(f"{'measurement':<26}{'device':<8}{'Q':>7}{'t (s)':>11}{'median ms':>11}{'peak MB':>9}")
        for r in rows:
            print(f"{r['name']:<26}{r['device']:<8}{r['q']:>7}{r['t']:>11}{r['median_ms']:>11.1f}{r['peak_mb']:>9.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
