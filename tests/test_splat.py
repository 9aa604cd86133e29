"""Splatting: the fast paths (C++ kernel, torch local aggregation) against the dense reference."""

from __future__ import annotations

import fcntl
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch.testing import assert_close

from gem_core.classes import FREE
from gem_core.config import GridConfig
from gem_core.gaussians import GaussianWorld, SlicedGaussians
from gem_core.kernels import cpu_splat_extension, library_path
from gem_core.kernels.cpu_splat import _build_lock
from gem_core.splat import splat_reference, splat_sparse, splat_to_voxels, voxel_centres

F64 = torch.float64
REPO_ROOT = Path(__file__).resolve().parents[1]
SMALL_GRID = GridConfig(x_range=(-2.0, 2.0), y_range=(-1.6, 1.6), z_range=(-0.8, 1.2), voxel_size=0.4)  # 10x8x5
TINY_GRID = GridConfig(x_range=(-0.6, 0.6), y_range=(-0.4, 0.4), z_range=(-0.4, 0.4), voxel_size=0.4)   # 3x2x2

FAST = ["torch", pytest.param("cpp", marks=pytest.mark.skipif(cpu_splat_extension() is None,
                                                              reason="C++ splat kernel could not be built"))]
PARAMS = ("means", "scales", "quats", "opacity", "logits", "vel_ego", "vel_dyn", "alpha", "t_anchor", "sigma_t")


def make_world(b: int, q: int, grid: GridConfig, seed: int = 0, dtype: torch.dtype = F64,
               scale_range: tuple[float, float] = (0.2, 0.8), margin: float = 0.5) -> GaussianWorld:
    """Random Gaussians spread over (and a little beyond) ``grid``."""
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([grid.x_range[0], grid.y_range[0], grid.z_range[0]], dtype=dtype) - margin
    hi = torch.tensor([grid.x_range[1], grid.y_range[1], grid.z_range[1]], dtype=dtype) + margin
    planar = torch.tensor([1.0, 1.0, 0.0], dtype=dtype)
    smin, smax = scale_range
    return GaussianWorld(
        means=lo + torch.rand(b, q, 3, generator=g, dtype=dtype) * (hi - lo),
        t_anchor=torch.rand(b, q, generator=g, dtype=dtype) - 0.5,
        vel_ego=torch.randn(b, q, 3, generator=g, dtype=dtype) * planar * 0.5,
        vel_dyn=torch.randn(b, q, 3, generator=g, dtype=dtype) * planar * 0.5,
        alpha=torch.rand(b, q, generator=g, dtype=dtype),
        scales=smin + (smax - smin) * torch.rand(b, q, 3, generator=g, dtype=dtype),
        quats=torch.randn(b, q, 4, generator=g, dtype=dtype),
        sigma_t=0.5 + torch.rand(b, q, generator=g, dtype=dtype),
        opacity=0.05 + 0.9 * torch.rand(b, q, generator=g, dtype=dtype),
        logits=torch.randn(b, q, 18, generator=g, dtype=dtype),
    )


def times_for(b: int, t: int) -> torch.Tensor:
    return torch.linspace(0.0, 2.0, b * t, dtype=F64).reshape(b, t)


@pytest.mark.parametrize("backend", FAST)
@pytest.mark.parametrize("b,t,q,seed", [(1, 1, 1, 0), (1, 2, 9, 1), (2, 3, 16, 2), (2, 1, 40, 3)])
def test_fast_forward_matches_reference(backend, b, t, q, seed):
    world = make_world(b, q, SMALL_GRID, seed=seed)
    sliced = world.slice_at(times_for(b, t))
    ref = splat_reference(sliced, SMALL_GRID)
    out = splat_to_voxels(sliced, SMALL_GRID, cutoff=12.0, backend=backend)
    assert out.shape == (b, t, 10, 8, 5, 18)
    assert (out - ref).abs().max() <= 1e-6
    assert_close(out.sum(-1), torch.ones(out.shape[:-1], dtype=F64))
    assert out.min() >= 0 and out.max() <= 1


@pytest.mark.parametrize("backend", FAST)
def test_fast_gradients_match_reference(backend):
    world = make_world(2, 12, SMALL_GRID, seed=7)
    for name in PARAMS:
        getattr(world, name).requires_grad_(True)
    sliced = world.slice_at(times_for(2, 2))
    weights = torch.randn(2, 2, 10, 8, 5, 18, generator=torch.Generator().manual_seed(0), dtype=F64)
    leaves = [getattr(world, n) for n in PARAMS]
    ref = torch.autograd.grad((splat_reference(sliced, SMALL_GRID) * weights).sum(), leaves, retain_graph=True)
    fast = torch.autograd.grad((splat_to_voxels(sliced, SMALL_GRID, cutoff=12.0, backend=backend) * weights).sum(),
                               leaves)
    for name, r, f in zip(PARAMS, ref, fast):
        assert r.abs().sum() > 0, name
        assert_close(f, r, rtol=1e-6, atol=1e-8, msg=lambda m, name=name: f"{name}: {m}")


@pytest.mark.parametrize("backend", FAST)
def test_gradcheck_tiny(backend):
    base = make_world(1, 2, TINY_GRID, seed=11, scale_range=(0.3, 0.6), margin=0.0)
    names = ("means", "scales", "quats", "opacity", "logits", "vel_dyn", "t_anchor", "sigma_t")
    inputs = tuple(getattr(base, n).clone().requires_grad_(True) for n in names)

    def fn(*args):
        fields = {n: getattr(base, n) for n in base.__dataclass_fields__}
        fields.update(dict(zip(names, args)))
        sliced = GaussianWorld(**fields).slice_at(torch.tensor([[0.3, 1.1]], dtype=F64))
        return splat_to_voxels(sliced, TINY_GRID, cutoff=math.inf, backend=backend)

    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


@pytest.mark.parametrize("backend", FAST)
def test_cutoff_truncates_consistently(backend):
    """With the default 3σ cut-off the two fast paths agree, and differ from the untruncated reference."""
    world = make_world(1, 30, SMALL_GRID, seed=4)
    sliced = world.slice_at(0.5)
    if cpu_splat_extension() is None:
        pytest.skip("the C++ kernel is absent: no second fast path to compare with")
    out = splat_to_voxels(sliced, SMALL_GRID, cutoff=3.0, backend=backend)
    other = splat_to_voxels(sliced, SMALL_GRID, cutoff=3.0, backend="cpp" if backend == "torch" else "torch")
    assert_close(out, other, rtol=0, atol=1e-10)
    ref = splat_reference(sliced, SMALL_GRID)
    assert 1e-4 < (out - ref).abs().max() < 0.2
    assert_close(out.sum(-1), torch.ones(out.shape[:-1], dtype=F64))


@pytest.mark.parametrize("backend", FAST)
def test_float32_matches_float64(backend):
    world = make_world(1, 25, SMALL_GRID, seed=5)
    sliced64 = world.slice_at(1.0)
    sliced32 = world.to(dtype=torch.float32).slice_at(1.0)
    out32 = splat_to_voxels(sliced32, SMALL_GRID, backend=backend)
    out64 = splat_to_voxels(sliced64, SMALL_GRID, backend=backend)
    assert out32.dtype == torch.float32
    assert (out32.double() - out64).abs().max() < 1e-4


@pytest.mark.parametrize("backend", FAST + ["reference"])
def test_empty_world_is_all_free(backend):
    world = make_world(2, 0, SMALL_GRID)
    world.means.requires_grad_(True)
    out = splat_to_voxels(world.slice_at(torch.tensor([[0.5, 1.0], [2.0, 3.0]], dtype=F64)), SMALL_GRID,
                          backend=backend)
    assert out.shape == (2, 2, 10, 8, 5, 18)
    assert (out[..., FREE] == 1).all() and (out[..., :FREE] == 0).all()
    out.sum().backward()
    assert world.means.grad is not None and world.means.grad.shape == (2, 0, 3)


@pytest.mark.parametrize("backend", FAST)
def test_gaussian_far_outside_grid_leaves_it_free(backend):
    world = make_world(1, 3, SMALL_GRID)
    far = world.means.detach().clone()
    far[..., 0] += 100.0
    fields = {n: getattr(world, n) for n in world.__dataclass_fields__}
    fields["means"] = far
    out = splat_to_voxels(GaussianWorld(**fields).slice_at(0.0), SMALL_GRID, backend=backend)
    assert (out[..., FREE] == 1).all()


def test_bad_inputs_raise():
    world = make_world(1, 4, SMALL_GRID)
    sliced = world.slice_at(0.5)
    bad_means = sliced.means.clone()
    bad_means[0, 0, 1, 0] = float("nan")
    with pytest.raises(ValueError, match="means"):
        splat_to_voxels(SlicedGaussians(bad_means, sliced.covariances, sliced.opacity, sliced.class_probs,
                                        sliced.times), SMALL_GRID)
    flat = sliced.covariances.clone()
    flat[0, 2] = torch.diag(torch.tensor([1.0, 0.0, 1.0], dtype=F64))    # a zero scale
    with pytest.raises(ValueError, match="positive definite"):
        splat_to_voxels(SlicedGaussians(sliced.means, flat, sliced.opacity, sliced.class_probs, sliced.times),
                        SMALL_GRID)
    with pytest.raises(ValueError, match="shape"):
        SlicedGaussians(sliced.means, sliced.covariances, sliced.opacity[:, :, :2], sliced.class_probs, sliced.times)
    with pytest.raises(ValueError, match="cutoff"):
        splat_to_voxels(sliced, SMALL_GRID, cutoff=0.0)
    with pytest.raises(ValueError, match="backend"):
        splat_to_voxels(sliced, SMALL_GRID, backend="gpu")  # type: ignore[arg-type]


def test_auto_backend_on_cpu_matches_explicit():
    world = make_world(1, 10, SMALL_GRID, seed=9)
    sliced = world.slice_at(0.5)
    expected = "cpp" if cpu_splat_extension() is not None else "torch"
    assert_close(splat_to_voxels(sliced, SMALL_GRID), splat_to_voxels(sliced, SMALL_GRID, backend=expected),
                 rtol=0, atol=0)


def test_splat_sparse_matches_dense():
    world = make_world(2, 30, SMALL_GRID, seed=6)
    sliced = world.slice_at(torch.tensor([[0.5, 1.0], [1.5, 2.0]], dtype=F64))
    dense = splat_to_voxels(sliced, SMALL_GRID)
    sparse = splat_sparse(sliced, SMALL_GRID, min_probability=0.3)
    occupancy = 1 - dense[..., FREE]
    assert len(sparse.indices) == int((occupancy >= 0.3).sum()) > 0
    b, t, i, j, k = sparse.indices.unbind(-1)
    assert_close(sparse.probability, occupancy[b, t, i, j, k])
    assert_close(sparse.labels, dense[b, t, i, j, k, :FREE].argmax(-1))
    assert_close(sparse.centres, voxel_centres(SMALL_GRID, dtype=F64)[i, j, k])
    only = splat_sparse(sliced, SMALL_GRID, min_probability=0.3, classes=[int(sparse.labels[0])])
    assert 0 < len(only.indices) <= len(sparse.indices)
    assert (only.labels == sparse.labels[0]).all()


# --------------------------------------------------------------------------------------------------------
# Inference-only sparse path (C++ two-pass kernel) against the dense paths and the reference
# --------------------------------------------------------------------------------------------------------
needs_cpp = pytest.mark.skipif(cpu_splat_extension() is None, reason="C++ splat kernel could not be built")


def sparse_from_dense(probs: torch.Tensor, grid: GridConfig, min_probability: float, classes=None):
    """The obvious dense-then-sparse: (indices [N, 5], labels [N], occupancy [N], centres [N, 3])."""
    occupancy = 1 - probs[..., FREE]
    labels = probs[..., :FREE].argmax(-1)
    keep = (occupancy >= min_probability) & (occupancy > 0)
    if classes is not None:
        keep &= torch.isin(labels, torch.tensor(classes))
    indices = keep.nonzero()
    centres = voxel_centres(grid, dtype=probs.dtype)[indices[:, 2], indices[:, 3], indices[:, 4]]
    return indices, labels[keep], occupancy[keep], centres


def assert_same_sparse(got, expected, atol: float) -> None:
    indices, labels, occupancy, centres = expected
    assert torch.equal(got.indices, indices)
    assert torch.equal(got.labels, labels)
    assert_close(got.probability, occupancy, rtol=0, atol=atol)
    assert_close(got.centres, centres, rtol=0, atol=0)


@needs_cpp
@pytest.mark.parametrize("dtype", [F64, torch.float32])
@pytest.mark.parametrize("b,t,q,seed", [(1, 1, 1, 0), (1, 6, 20, 1), (2, 3, 40, 2), (3, 2, 64, 3)])
@pytest.mark.parametrize("min_probability", [0.0, 0.05, 0.5])
def test_sparse_inference_matches_dense_cpp(dtype, b, t, q, seed, min_probability):
    """No grad: the two-pass sparse kernel returns the dense C++ forward's voxels, labels and (bitwise) occupancy."""
    world = make_world(b, q, SMALL_GRID, seed=seed, dtype=dtype, scale_range=(0.2, 1.5))
    sliced = world.slice_at(times_for(b, t).to(dtype))
    with torch.no_grad():
        dense = splat_to_voxels(sliced, SMALL_GRID, backend="cpp")
        sparse = splat_sparse(sliced, SMALL_GRID, min_probability=min_probability, backend="cpp")
    expected = sparse_from_dense(dense, SMALL_GRID, min_probability)
    assert_same_sparse(sparse, expected, atol=0)
    assert len(sparse.indices) > 0 or q == 1
    # ... and the differentiable C++ path (which keeps every Gaussian and the backward state) agrees exactly.
    with torch.enable_grad():
        graded = splat_to_voxels(sliced, SMALL_GRID, backend="cpp")
    assert_close(graded, dense, rtol=0, atol=0)


@needs_cpp
@pytest.mark.parametrize("b,t,q,seed", [(1, 2, 9, 4), (2, 3, 30, 5)])
def test_sparse_inference_matches_reference_and_torch(b, t, q, seed):
    world = make_world(b, q, SMALL_GRID, seed=seed, scale_range=(0.2, 1.0))
    sliced = world.slice_at(times_for(b, t))
    with torch.inference_mode():
        sparse = splat_sparse(sliced, SMALL_GRID, min_probability=0.2, cutoff=12.0, backend="auto")
        via_torch = splat_sparse(sliced, SMALL_GRID, min_probability=0.2, cutoff=12.0, backend="torch")
        reference = sparse_from_dense(splat_reference(sliced, SMALL_GRID), SMALL_GRID, 0.2)
    assert len(reference[0]) > 0
    assert_same_sparse(sparse, reference, atol=1e-9)
    assert_same_sparse(sparse, (via_torch.indices, via_torch.labels, via_torch.probability, via_torch.centres),
                       atol=1e-12)


@needs_cpp
def test_sparse_inference_classes_filter():
    world = make_world(2, 40, SMALL_GRID, seed=8, scale_range=(0.3, 1.2))
    sliced = world.slice_at(torch.tensor([[0.5, 1.0, 2.0], [0.0, 1.5, 3.0]], dtype=F64))
    with torch.no_grad():
        dense = splat_to_voxels(sliced, SMALL_GRID, backend="cpp")
        everything = splat_sparse(sliced, SMALL_GRID, min_probability=0.1, backend="cpp")
        common = torch.bincount(everything.labels).argsort(descending=True)[:2].tolist()
        only = splat_sparse(sliced, SMALL_GRID, min_probability=0.1, classes=common, backend="cpp")
    assert 0 < len(only.indices) < len(everything.indices)
    assert_same_sparse(only, sparse_from_dense(dense, SMALL_GRID, 0.1, classes=common), atol=0)
    with pytest.raises(ValueError, match="classes"):
        splat_sparse(sliced, SMALL_GRID, classes=[17], backend="cpp")


@needs_cpp
def test_sparse_inference_edge_cases():
    world = make_world(2, 0, SMALL_GRID)
    with torch.no_grad():
        empty = splat_sparse(world.slice_at(torch.tensor([[0.5, 1.0], [2.0, 3.0]], dtype=F64)), SMALL_GRID,
                             min_probability=0.0, backend="cpp")
    assert empty.indices.shape == (0, 5) and empty.centres.shape == (0, 3) and len(empty.labels) == 0
    sliced = make_world(1, 12, SMALL_GRID, seed=3).slice_at(0.5)
    with torch.no_grad():
        nothing = splat_sparse(sliced, SMALL_GRID, min_probability=1.0, backend="cpp")
        dense = splat_to_voxels(sliced, SMALL_GRID, backend="cpp")
    assert len(nothing.indices) == int((dense[..., FREE] == 0).sum())


@needs_cpp
@pytest.mark.parametrize("min_alpha", [1 / 255, 0.05])
def test_min_alpha_kernel_matches_torch_and_bounds_the_change(min_alpha):
    """min_alpha: the kernel's per-Gaussian cut-off equals the torch path's rule (lane values below it dropped),
    and no voxel's occupancy moves by more than the sum of what is dropped (≤ Q·min_alpha)."""
    b, t, q = 2, 3, 30
    world = make_world(b, q, SMALL_GRID, seed=11, scale_range=(0.2, 1.2))
    world.opacity[..., :5] = min_alpha * 0.9        # fainter than min_alpha: such Gaussians add nothing
    sliced = world.slice_at(times_for(b, t))
    with torch.no_grad():
        cpp = splat_sparse(sliced, SMALL_GRID, min_probability=0.0, backend="cpp", min_alpha=min_alpha)
        via_torch = splat_sparse(sliced, SMALL_GRID, min_probability=0.0, backend="torch", min_alpha=min_alpha)
        exact = splat_to_voxels(sliced, SMALL_GRID, backend="cpp")
    assert_same_sparse(cpp, (via_torch.indices, via_torch.labels, via_torch.probability, via_torch.centres),
                       atol=1e-12)
    exact_occ = 1 - exact[..., FREE]
    b_, t_, i, j, k = cpp.indices.unbind(-1)
    change = (exact_occ[b_, t_, i, j, k] - cpp.probability).abs()
    assert 0 < float(change.max()) <= q * min_alpha
    dropped = (exact_occ > 0).sum() - len(cpp.indices)       # voxels only faint contributions reached
    assert dropped > 0
    assert float(exact_occ[exact_occ > 0].sort().values[:dropped].max()) <= q * min_alpha


@needs_cpp
def test_min_alpha_single_gaussian_keeps_exactly_the_bright_voxels():
    """One Gaussian: with min_alpha the kept voxels are exactly those where o·g(x) ≥ min_alpha."""
    world = make_world(1, 1, SMALL_GRID, seed=5, scale_range=(0.6, 1.0))
    world.means[:] = torch.tensor([0.1, -0.2, 0.3], dtype=F64)
    world.opacity[:] = 0.8
    sliced = world.slice_at(world.t_anchor[0, 0].item())
    centres = voxel_centres(SMALL_GRID, dtype=F64)
    d = centres - sliced.means[0, 0, 0]
    d2 = torch.einsum("...i,ij,...j->...", d, torch.linalg.inv(sliced.covariances[0, 0]), d)
    a = sliced.opacity[0, 0, 0] * torch.exp(-0.5 * d2)
    for min_alpha in (0.01, 0.2):
        with torch.no_grad():
            occ = splat_sparse(sliced, SMALL_GRID, min_probability=0.0, backend="cpp", min_alpha=min_alpha)
        want = ((a >= min_alpha) & (d2 <= 9.0)).nonzero()
        assert 0 < len(want) < int((d2 <= 9.0).sum())
        assert torch.equal(occ.indices[:, 2:], want)
        assert_close(occ.probability, a[a >= min_alpha], rtol=1e-6, atol=1e-9)


@needs_cpp
def test_kernel_releases_the_gil():
    """A splat lets other Python threads run meanwhile (gem_node's executor and query service must not stall).

    No timing: with a 10 s switch interval no thread is made to give the GIL up; the main thread offers it
    every 100 counts (``time.sleep(0)``), the splatting thread only where C++ releases it (the kernel, and
    the short torch ops before it, each worth at most a few hundred counts). A kernel that releases the GIL
    lets the counter run on by tens of thousands during each splat; one that holds it, by almost nothing.
    """
    import sys
    import threading
    import time

    grid = GridConfig()  # the full 200 x 200 x 16 Occ3D grid: a splat of tens of ms at least
    world = make_world(1, 600, grid, seed=3, dtype=torch.float32, scale_range=(1.0, 2.0))
    sliced = world.slice_at(torch.linspace(0.0, 3.0, 6)[None])
    counter = [0]
    deltas: list[int] = []
    done = threading.Event()

    def splat() -> None:
        with torch.no_grad():
            for _ in range(3):
                before = counter[0]
                splat_sparse(sliced, grid, backend="cpp")
                deltas.append(counter[0] - before)
        done.set()

    old = sys.getswitchinterval()
    sys.setswitchinterval(10.0)
    try:
        worker = threading.Thread(target=splat)
        worker.start()
        while not done.is_set():          # pure Python: runs only while this thread holds the GIL
            counter[0] += 1
            if counter[0] % 100 == 0:
                time.sleep(0)
        worker.join()
    finally:
        sys.setswitchinterval(old)
    print(f"main-thread counts during each splat: {deltas}")
    assert len(deltas) == 3
    assert max(deltas) > 20_000, f"the main thread hardly ran during a splat (counter deltas {deltas})"


def test_min_alpha_is_inference_only_and_checked():
    world = make_world(1, 6, SMALL_GRID, seed=1)
    with pytest.raises(ValueError, match="min_alpha"):
        splat_sparse(world.slice_at(0.5), SMALL_GRID, min_alpha=1.0)
    world.opacity.requires_grad_(True)
    with pytest.raises(ValueError, match="inference-only"):
        splat_sparse(world.slice_at(0.5), SMALL_GRID, min_alpha=0.01, backend="torch")


@needs_cpp
def test_sparse_keeps_gradients_when_needed():
    """With inputs requiring grad (and grad mode on) splat_sparse stays differentiable (the dense path)."""
    world = make_world(1, 10, SMALL_GRID, seed=2)
    world.opacity.requires_grad_(True)
    occ = splat_sparse(world.slice_at(0.5), SMALL_GRID, min_probability=0.1, backend="cpp")
    assert occ.probability.requires_grad and len(occ.probability) > 0
    occ.probability.sum().backward()
    assert world.opacity.grad is not None and world.opacity.grad.abs().sum() > 0
    with torch.no_grad():
        fast = splat_sparse(world.slice_at(0.5), SMALL_GRID, min_probability=0.1, backend="cpp")
    assert_same_sparse(fast, (occ.indices, occ.labels, occ.probability.detach(), occ.centres), atol=0)


@needs_cpp
def test_inference_skips_only_negligible_gaussians():
    """Gaussians with o·w(t) <= INFERENCE_MIN_OPACITY are skipped without grad; they change nothing visible."""
    from gem_core.splat import INFERENCE_MIN_OPACITY

    world = make_world(1, 20, SMALL_GRID, seed=12)
    sliced = world.slice_at(0.5)
    opacity = sliced.opacity.clone()
    opacity[..., ::2] = INFERENCE_MIN_OPACITY / 10
    faint = SlicedGaussians(sliced.means, sliced.covariances, opacity, sliced.class_probs, sliced.times)
    with torch.no_grad():
        skipped = splat_to_voxels(faint, SMALL_GRID, backend="cpp")
    kept = splat_to_voxels(faint, SMALL_GRID, backend="torch")
    assert (skipped - kept).abs().max() < 1e-6


# --------------------------------------------------------------------------------------------------------
# Kernel loading for processes that must not compile, and stale build locks
# --------------------------------------------------------------------------------------------------------
def _run_python(code: str, **env: str) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter (the kernel module is cached per process)."""
    full_env = {k: v for k, v in os.environ.items() if k != "GEM_SPLAT_NO_COMPILE"} | env
    return subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, env=full_env, capture_output=True, text=True,
                          timeout=120)


def test_load_without_build_falls_back_with_one_warning(tmp_path):
    """No prebuilt library and no compiling allowed: None, one warning naming `make setup`, torch splat works."""
    code = f"""
import warnings, torch
from pathlib import Path
from gem_core.kernels import cpu_splat
cpu_splat._REPO_ROOT = Path({str(tmp_path)!r})            # an empty tree: nothing built there
from gem_core.splat import splat_sparse, splat_to_voxels
from gem_core.config import GridConfig
from gem_core.gaussians import GaussianWorld
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    assert cpu_splat.load(build_if_missing=False) is None
    assert cpu_splat.cpu_splat_extension() is None        # not retried, no second warning
    grid = GridConfig(x_range=(-2.0, 2.0), y_range=(-1.6, 1.6), z_range=(-0.8, 1.2), voxel_size=0.4)
    one = lambda *s: torch.ones(1, 1, *s)
    world = GaussianWorld(means=one(3) * 0.2, t_anchor=one(), vel_ego=one(3) * 0, vel_dyn=one(3) * 0,
                          alpha=one() * 0.5, scales=one(3), quats=torch.tensor([[[1.0, 0, 0, 0]]]),
                          sigma_t=one(), opacity=one() * 0.9, logits=one(18))
    with torch.inference_mode():
        occ = splat_sparse(world.slice_at(0.0), grid, min_probability=0.1)   # auto -> torch
    assert len(occ.indices) > 0
messages = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
assert len(messages) == 1, messages
assert "make setup" in messages[0] and "gem_core.kernels.build" in messages[0], messages[0]
assert not any(Path({str(tmp_path)!r}).rglob("*.so")), "compiled although told not to"
print("ok")
"""
    result = _run_python(code)
    assert result.returncode == 0 and "ok" in result.stdout, result.stderr


def test_no_compile_env_uses_prebuilt_library():
    if not library_path().exists():
        pytest.skip("the kernel is not prebuilt here")
    code = """
import warnings
warnings.simplefilter("error")
from gem_core.kernels import cpu_splat_extension, NO_COMPILE_ENV
import os
assert os.environ[NO_COMPILE_ENV] == "1"
module = cpu_splat_extension()
assert module is not None and hasattr(module, "sparse_forward")
print("ok")
"""
    result = _run_python(code, GEM_SPLAT_NO_COMPILE="1")
    assert result.returncode == 0 and "ok" in result.stdout, result.stderr


def test_stale_torch_build_lock_is_removed(tmp_path):
    """A FileBaton ``lock`` left by a killed compile does not block: it is removed under our flock."""
    (tmp_path / "lock").write_text("")
    with pytest.warns(RuntimeWarning, match="stale build lock"):
        with _build_lock(tmp_path):
            assert not (tmp_path / "lock").exists()
    with _build_lock(tmp_path):  # no lock left behind, and no warning
        pass


def test_live_build_lock_waits_then_fails_clearly(tmp_path):
    """A compile in progress (its holder alive) is waited for, up to a limit, with an error naming the lock."""
    with open(tmp_path / "build.flock", "a+") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        with pytest.raises(RuntimeError, match="build.flock"):
            with _build_lock(tmp_path, wait_s=0.3):
                pass
    # The holder is gone (lock released): the next build proceeds at once.
    with _build_lock(tmp_path, wait_s=0.3):
        pass


@needs_cpp
def test_sparse_inference_bad_inputs_raise():
    sliced = make_world(1, 4, SMALL_GRID).slice_at(torch.tensor([[0.5, 1.0]], dtype=F64))
    bad_means = sliced.means.clone()
    bad_means[0, 1, 2, 0] = float("inf")
    flat = sliced.covariances.clone()
    flat[0, 1] = torch.diag(torch.tensor([1.0, 1.0, 0.0], dtype=F64))
    bad_probs = sliced.class_probs.clone()
    bad_probs[0, 3, 5] = float("nan")
    with torch.no_grad():
        with pytest.raises(ValueError, match="means"):
            splat_sparse(SlicedGaussians(bad_means, sliced.covariances, sliced.opacity, sliced.class_probs,
                                         sliced.times), SMALL_GRID, backend="cpp")
        with pytest.raises(ValueError, match="positive definite"):
            splat_sparse(SlicedGaussians(sliced.means, flat, sliced.opacity, sliced.class_probs, sliced.times),
                         SMALL_GRID, backend="cpp")
        with pytest.raises(ValueError, match="class_probs"):
            splat_sparse(SlicedGaussians(sliced.means, sliced.covariances, sliced.opacity, bad_probs, sliced.times),
                         SMALL_GRID, backend="cpp")
        with pytest.raises(ValueError, match="cutoff"):
            splat_sparse(sliced, SMALL_GRID, cutoff=-1.0, backend="cpp")
        with pytest.raises(ValueError, match="min_probability"):
            splat_sparse(sliced, SMALL_GRID, min_probability=1.5, backend="cpp")


# --- the class mixture (GaussianFormer-2: opacity times normalised density) -------------------------------
def _two_gaussians(dtype=F64) -> SlicedGaussians:
    """A big Gaussian (σ 1.5 m, class 1) and a small one (σ 0.3 m, class 4) centred on the same voxel."""
    centre = voxel_centres(SMALL_GRID, dtype=dtype)[5, 4, 2]
    means = torch.stack([centre, centre + torch.tensor([0.05, 0.0, 0.0], dtype=dtype)])[None, None]
    cov = torch.stack([torch.eye(3, dtype=dtype) * 1.5 ** 2, torch.eye(3, dtype=dtype) * 0.3 ** 2])[None]
    probs = torch.full((1, 2, 18), 1e-4, dtype=dtype)
    probs[0, 0, 1] = probs[0, 1, 4] = 1.0
    return SlicedGaussians(means=means, covariances=cov, opacity=torch.tensor([[[0.9, 0.6]]], dtype=dtype),
                           class_probs=probs / probs.sum(-1, keepdim=True), times=torch.zeros(1, 1, dtype=dtype))


def test_density_mixture_matches_its_formula_and_lets_small_gaussians_win():
    """p(c | x) = Σ o_i N(x; μ_i, Σ_i) c_ic / Σ o_i N(x; μ_i, Σ_i), with the 1/√((2π)³|Σ|) factor, by hand; the
    small Gaussian's class wins at its centre with the density mixture and loses with the opacity one."""
    sliced = _two_gaussians()
    probs = splat_reference(sliced, SMALL_GRID)  # the default mixture
    x = voxel_centres(SMALL_GRID, dtype=F64)[5, 4, 2]
    dens = []
    for i in range(2):
        d = x - sliced.means[0, 0, i]
        cov = sliced.covariances[0, i]
        n = math.exp(-0.5 * float(d @ torch.linalg.solve(cov, d))) / math.sqrt((2 * math.pi) ** 3 * float(torch.det(cov)))
        dens.append(float(sliced.opacity[0, 0, i]) * n)
    c = sliced.class_probs[0, :, :17] / sliced.class_probs[0, :, :17].sum(-1, keepdim=True)
    expected = (dens[0] * c[0] + dens[1] * c[1]) / (dens[0] + dens[1])
    occ = 1 - probs[0, 0, 5, 4, 2, FREE]
    assert_close(probs[0, 0, 5, 4, 2, :17] / occ, expected, rtol=1e-9, atol=1e-12)
    assert int(probs[0, 0, 5, 4, 2, :17].argmax()) == 4
    old = splat_reference(sliced, SMALL_GRID, mixture="opacity")
    assert int(old[0, 0, 5, 4, 2, :17].argmax()) == 1
    # the occupancy is the same for both mixtures
    assert_close(old[..., FREE], probs[..., FREE])
    with pytest.raises(ValueError, match="mixture"):
        splat_to_voxels(sliced, SMALL_GRID, mixture="volume")


@pytest.mark.parametrize("mixture", ["density", "opacity"])
@pytest.mark.parametrize("backend", FAST)
def test_every_backend_implements_both_mixtures(backend, mixture):
    """Values of the fast paths against the dense reference for each mixture (no cut-off), dense and sparse."""
    world = make_world(2, 24, SMALL_GRID, seed=11, scale_range=(0.1, 1.5))
    sliced = world.slice_at(torch.tensor([[0.2, 1.4], [0.6, 2.0]], dtype=F64))
    ref = splat_reference(sliced, SMALL_GRID, mixture=mixture)
    out = splat_to_voxels(sliced, SMALL_GRID, cutoff=math.inf, backend=backend, mixture=mixture)
    assert_close(out, ref, rtol=1e-7, atol=1e-9)
    other = "opacity" if mixture == "density" else "density"
    assert (splat_reference(sliced, SMALL_GRID, mixture=other) - ref).abs().max() > 1e-3
    sparse = splat_sparse(sliced, SMALL_GRID, min_probability=0.2, cutoff=50.0, backend=backend, mixture=mixture)
    b, t, i, j, k = sparse.indices.unbind(-1)
    assert_close(sparse.labels, ref[b, t, i, j, k, :17].argmax(-1), rtol=0, atol=0)


@pytest.mark.parametrize("backend", FAST)
def test_density_mixture_gradients_match_reference(backend):
    """Gradients of a loss on the mixture (through n_i = |Σ|^-1/2 into the scales and rotations too)."""
    base = make_world(1, 6, TINY_GRID, seed=12)
    names = ("means", "scales", "quats", "opacity", "logits")
    weights = torch.rand(1, 2, 3, 2, 2, 18, generator=torch.Generator().manual_seed(3), dtype=F64)

    def loss(be: str):
        params = {n: getattr(base, n).clone().requires_grad_() for n in names}
        fields = {n: getattr(base, n) for n in base.__dataclass_fields__}
        fields.update(params)
        sliced = GaussianWorld(**fields).slice_at(torch.tensor([[0.3, 1.1]], dtype=F64))
        out = splat_to_voxels(sliced, TINY_GRID, cutoff=math.inf, backend=be)
        (out * weights).sum().backward()
        return {n: p.grad for n, p in params.items()}

    fast, ref = loss(backend), loss("reference")
    for n in names:
        assert_close(fast[n], ref[n], rtol=1e-6, atol=1e-8, msg=n)
    assert fast["scales"].abs().max() > 1e-6
