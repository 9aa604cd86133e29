"""Splatting: the fast paths (C++ kernel, torch local aggregation) against the dense reference."""

from __future__ import annotations

import math

import pytest
import torch
from torch.testing import assert_close

from gem_core.classes import FREE
from gem_core.config import GridConfig
from gem_core.gaussians import GaussianWorld, SlicedGaussians
from gem_core.kernels import cpu_splat_extension
from gem_core.splat import splat_reference, splat_sparse, splat_to_voxels, voxel_centres

F64 = torch.float64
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
    out = splat_to_voxels(sliced, SMALL_GRID, cutoff=3.0, backend=backend)
    other = splat_to_voxels(sliced, SMALL_GRID, cutoff=3.0, backend="cpp" if backend == "torch" else "torch") \
        if cpu_splat_extension() is not None else out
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
