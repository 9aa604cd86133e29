"""Gaussian-to-voxel splatting: probabilistic superposition with local aggregation (GaussianFormer-2 style).

For sliced Gaussians i with mean μ_i, covariance Σ_i, effective opacity o_i = o·w(t) and class distribution
c_i (class_probs over the 17 non-free classes, renormalised), at every voxel centre x:

    g_i(x)   = exp(−½ (x − μ_i)ᵀ Σ_i⁻¹ (x − μ_i)),   a_i(x) = min(o_i g_i(x), 1 − ε)
    p(x)     = 1 − Π_i (1 − a_i(x))                           occupancy
    p(c | x) = Σ_i a_i n_i c_ic / Σ_i a_i n_i                   density-weighted mixture (default)
    n_i      = 1 / √((2π)³ |Σ_i|)                                 so a_i n_i = o_i N(x; μ_i, Σ_i) where unclamped
    probs[..., c] = p(x) p(c | x) for c < 17,  probs[..., 17] = 1 − p(x)  (free)

The class mixture weights each Gaussian by its opacity times its *normalised* density, as GaussianFormer-2
(and GEM, which splats GaussianFormer-2 style) does: a large Gaussian spreads its vote over its volume, so it
cannot out-vote the small ones that a car or a pedestrian needs. ``mixture="opacity"`` keeps the older
weighting by o·g alone (n_i = 1), as an ablation. The occupancy p(x) is the same for both. Every backend
implements the mixture by scaling c_i by n_i before aggregation (the kernels already divide by Σ_i a_i Σ_c c_ic),
so gradients reach the covariance through n_i by autograd.

Each Gaussian only touches the voxels within ``cutoff`` standard deviations (Mahalanobis distance
d ≤ cutoff; its axis-aligned box has half-extent cutoff·√Σ_aa ≤ cutoff·σ_max). Voxels no Gaussian touches
are free. Backends: ``"reference"`` (every Gaussian against every voxel, no cut-off; for tests on small
grids), ``"torch"`` (vectorised local aggregation with an analytic, chunked backward; any device),
``"cpp"`` (the fused CPU kernel of gem_core.kernels) and ``"auto"`` (cpp on CPU when it loads, else torch;
``GEM_SPLAT_NO_COMPILE=1`` or ``gem_core.kernels.load(build_if_missing=False)`` at start-up: never compile).

Inference (no input needs a gradient, or grad mode is off): the C++ backends skip Gaussians whose
effective opacity is ≤ ``INFERENCE_MIN_OPACITY`` (they change no probability by more than about that) and
keep no state for a backward; :func:`splat_sparse` then uses the kernel's sparse pass, which accumulates
only the transmittance per voxel, thresholds it, and computes the class mixture only for the kept voxels;
it never materialises the dense [B, T, X, Y, Z, 18] tensor, checks the inputs and prepares radii and c
itself (no torch reductions or copies, each of which can cost a thread wake-up of milliseconds on a loaded
machine), and selects exactly as the dense path does: same Σ⁻¹, so the occupancy is bitwise the dense C++
forward's; c is renormalised in double, so a label may differ only where two classes tie to rounding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Sequence

import torch
from torch import Tensor

from gem_core.classes import FREE, NUM_CLASSES, NUM_SEMANTIC
from gem_core.config import OCC3D_GRID, GridConfig
from gem_core.gaussians import SlicedGaussians
from gem_core.kernels.cpu_splat import cpu_splat_extension

__all__ = ["splat_to_voxels", "splat_sparse", "splat_reference", "SparseOccupancy", "voxel_centres", "Backend",
           "Mixture", "MIXTURES", "DEFAULT_MIXTURE", "density_normaliser", "INFERENCE_MIN_OPACITY"]

Backend = Literal["auto", "cpp", "torch", "reference"]
Mixture = Literal["density", "opacity"]
MIXTURES: tuple[str, ...] = ("density", "opacity")
DEFAULT_MIXTURE: Mixture = "density"
_INV_SQRT_2PI_CUBED = (2.0 * math.pi) ** -1.5

OPACITY_EPS = 1e-6          # a_i is clamped to 1 − ε so that log-transmittance stays finite
_MAX_PAIRS = 1 << 20        # torch path: (Gaussian, voxel) pairs processed per chunk
INFERENCE_MIN_OPACITY = 1e-7  # C++ inference paths skip Gaussians with o·w(t) <= this


@dataclass
class SparseOccupancy:
    """Occupied voxels only.

    Attributes:
        indices: [N, 5] long (b, t, i, j, k).
        labels: [N] long, argmax class in 0..16.
        probability: [N] float, occupancy p(x) = 1 − free.
        centres: [N, 3] metres, voxel centres in the ego frame at the query time.
    """

    indices: Tensor
    labels: Tensor
    probability: Tensor
    centres: Tensor


def voxel_centres(grid: GridConfig, device: torch.device | str | None = None,
                  dtype: torch.dtype = torch.float32) -> Tensor:
    """Voxel centres of ``grid``: [X, Y, Z, 3] metres."""
    axes = [lo + (torch.arange(n, device=device, dtype=dtype) + 0.5) * grid.voxel_size
            for (lo, _), n in zip((grid.x_range, grid.y_range, grid.z_range), grid.shape)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)


def _check_mixture(mixture: str) -> None:
    if mixture not in MIXTURES:
        raise ValueError(f"splat mixture must be one of {MIXTURES}, got {mixture!r}")


def density_normaliser(covariances: Tensor) -> Tensor:
    """n_i = 1 / √((2π)³ |Σ_i|), the Gaussian density's normalising factor: [..., 3, 3] -> [...] (1/m³)."""
    c = covariances
    det = (c[..., 0, 0] * (c[..., 1, 1] * c[..., 2, 2] - c[..., 1, 2] * c[..., 2, 1])
           - c[..., 0, 1] * (c[..., 1, 0] * c[..., 2, 2] - c[..., 1, 2] * c[..., 2, 0])
           + c[..., 0, 2] * (c[..., 1, 0] * c[..., 2, 1] - c[..., 1, 1] * c[..., 2, 0]))
    return _INV_SQRT_2PI_CUBED * det.clamp_min(1e-30).rsqrt()


def _semantic_distribution(class_probs: Tensor, covariances: Tensor | None = None,
                           mixture: str = DEFAULT_MIXTURE) -> Tensor:
    """c_i: class_probs over the 17 non-free classes, renormalised, times n_i for the density mixture.

    [B, Q, 18] (covariances [B, Q, 3, 3]) -> [B, Q, 17].
    """
    sem = class_probs[..., :NUM_SEMANTIC]
    c = sem / sem.sum(-1, keepdim=True).clamp_min(1e-12)
    if mixture == "density":
        if covariances is None:
            raise ValueError("the density mixture needs the covariances")
        c = c * density_normaliser(covariances)[..., None]
    return c


def _symmetric_inverse_6(cov: Tensor) -> Tensor:
    """Precision Σ⁻¹ of symmetric 3x3 covariances by the adjugate: [..., 3, 3] -> [..., 6] (00 01 02 11 12 22)."""
    a, b, c = cov[..., 0, 0], cov[..., 0, 1], cov[..., 0, 2]
    d, e, f = cov[..., 1, 1], cov[..., 1, 2], cov[..., 2, 2]
    i00 = d * f - e * e
    i01 = c * e - b * f
    i02 = b * e - c * d
    i11 = a * f - c * c
    i12 = b * c - a * e
    i22 = a * d - b * b
    det = a * i00 + b * i01 + c * i02
    return torch.stack([i00, i01, i02, i11, i12, i22], dim=-1) / det[..., None]


def _check_inputs(sliced: SlicedGaussians, cutoff: float) -> None:
    if not cutoff > 0:
        raise ValueError(f"splat cutoff must be positive (in standard deviations), got {cutoff}")
    for name in ("means", "covariances", "opacity", "class_probs"):
        if not torch.isfinite(getattr(sliced, name)).all():
            raise ValueError(f"SlicedGaussians.{name} contains non-finite values (NaN or inf)")
    if sliced.num_gaussians:
        c = sliced.covariances.detach()
        # Sylvester's criterion: leading principal minors of a positive definite matrix are positive.
        m1 = c[..., 0, 0]
        m2 = c[..., 0, 0] * c[..., 1, 1] - c[..., 0, 1] * c[..., 1, 0]
        m3 = (c[..., 0, 0] * (c[..., 1, 1] * c[..., 2, 2] - c[..., 1, 2] * c[..., 2, 1])
              - c[..., 0, 1] * (c[..., 1, 0] * c[..., 2, 2] - c[..., 1, 2] * c[..., 2, 0])
              + c[..., 0, 2] * (c[..., 1, 0] * c[..., 2, 1] - c[..., 1, 1] * c[..., 2, 0]))
        if not ((m1 > 0) & (m2 > 0) & (m3 > 0)).all():
            raise ValueError("SlicedGaussians.covariances must be positive definite (zero or negative scales?)")


def _all_free(sliced: SlicedGaussians, grid: GridConfig) -> Tensor:
    b, t = sliced.batch_size, sliced.num_times
    out = torch.zeros(b, t, *grid.shape, NUM_CLASSES, dtype=sliced.means.dtype, device=sliced.means.device)
    out[..., FREE] = 1
    # Keep the output connected to the (empty) inputs so that backward() through it is defined.
    return out + 0 * (sliced.means.sum() + sliced.opacity.sum())


def _kernel_inputs(sliced: SlicedGaussians, cutoff: float,
                   mixture: str = DEFAULT_MIXTURE) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Flatten the slices n = b·T + t: means [N, Q, 3], precision [N, Q, 6], opacity [N, Q], c [N, Q, 17], radius."""
    b, t, q = sliced.batch_size, sliced.num_times, sliced.num_gaussians
    n = b * t
    prec = _symmetric_inverse_6(sliced.covariances)
    radius = (cutoff * torch.diagonal(sliced.covariances.detach(), dim1=-2, dim2=-1).sqrt()) * (1 + 1e-6)
    cls = _semantic_distribution(sliced.class_probs, sliced.covariances, mixture)

    def per_slice(x: Tensor) -> Tensor:
        return x[:, None].expand(b, t, *x.shape[1:]).reshape(n, q, x.shape[-1])

    return (sliced.means.reshape(n, q, 3), per_slice(prec), sliced.opacity.reshape(n, q), per_slice(cls),
            per_slice(radius))


def _grid_args(grid: GridConfig, cutoff: float) -> tuple[list[float], float, list[int], float]:
    return list(grid.origin), float(grid.voxel_size), list(grid.shape), float(cutoff) ** 2


# --------------------------------------------------------------------------------------------------------
# The fused C++ kernel
# --------------------------------------------------------------------------------------------------------
class _CppSplat(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, prec, opac, cls, radius, grid: GridConfig, cutoff: float):  # type: ignore[override]
        ext = cpu_splat_extension()
        args = _grid_args(grid, cutoff)
        inputs = [x.contiguous() for x in (means, prec, opac, cls, radius)]
        out, trans, mass = ext.forward(*inputs, *args, OPACITY_EPS, True, 0.0)
        ctx.save_for_backward(out, trans, mass, *inputs)
        ctx.args = args
        return out

    @staticmethod
    def backward(ctx, grad_out):  # type: ignore[override]
        ext = cpu_splat_extension()
        out, trans, mass, *inputs = ctx.saved_tensors
        g_means, g_prec, g_opac, g_cls = ext.backward(grad_out.contiguous(), out, trans, mass, *inputs, *ctx.args,
                                                      OPACITY_EPS)
        return g_means, g_prec, g_opac, g_cls, None, None, None


# --------------------------------------------------------------------------------------------------------
# The torch local-aggregation path (any device): chunked pair lists, analytic backward that recomputes g
# --------------------------------------------------------------------------------------------------------
def _gaussian_boxes(means: Tensor, radius: Tensor, grid: GridConfig) -> tuple[Tensor, Tensor]:
    """Voxel index boxes: (lo [G, 3] long, count [G, 3] long, 0 when empty) for flat means/radius [G, 3]."""
    origin = torch.tensor(grid.origin, dtype=means.dtype, device=means.device)
    dims = torch.tensor(grid.shape, device=means.device)
    lo_f = (means - radius - origin) / grid.voxel_size - 0.5
    hi_f = (means + radius - origin) / grid.voxel_size - 0.5
    lo = torch.ceil(lo_f.clamp(-1.0, float(max(grid.shape)))).long().clamp_min(0)
    hi = torch.minimum(torch.floor(hi_f.clamp(-1.0, float(max(grid.shape)))).long(), dims - 1)
    count = (hi - lo + 1).clamp_min(0)
    return lo, count


def _pair_chunks(means: Tensor, prec: Tensor, radius: Tensor, grid: GridConfig, cut2: float, max_pairs: int):
    """Yield (gaussian [P] long, voxel [P] long (flat n·V + (i·Y + j)·Z + k), delta [P, 3], d2 [P]) per chunk.

    means, prec, radius: [N, Q, ·] flattened to G = N·Q Gaussians; only pairs with d² ≤ cut2 are kept.
    """
    n, q = means.shape[:2]
    X, Y, Z = grid.shape
    V = X * Y * Z
    flat_means, flat_prec = means.reshape(-1, 3), prec.reshape(-1, 6)
    lo, count = _gaussian_boxes(flat_means, radius.reshape(-1, 3), grid)
    total = count.prod(-1)                                                      # voxels per Gaussian box
    ends = torch.cumsum(total, 0)
    ends_cpu = ends.cpu()
    num = int(ends_cpu[-1]) if len(ends_cpu) else 0
    origin = torch.tensor(grid.origin, dtype=means.dtype, device=means.device)
    g_start = 0
    while g_start < n * q and num:
        base = int(ends_cpu[g_start - 1]) if g_start else 0
        g_end = int(torch.searchsorted(ends_cpu, base + max_pairs, right=True))
        g_end = max(g_end, g_start + 1)
        ids = torch.arange(g_start, g_end, device=means.device)
        gauss = torch.repeat_interleave(ids, total[g_start:g_end])
        if gauss.numel():
            offset = torch.arange(gauss.numel(), device=means.device) - (ends[gauss] - total[gauss] - base)
            cnt = count[gauss]
            ijk = torch.stack([offset // (cnt[:, 1] * cnt[:, 2]), (offset // cnt[:, 2]) % cnt[:, 1],
                               offset % cnt[:, 2]], dim=-1) + lo[gauss]
            centre = origin + (ijk.to(means.dtype) + 0.5) * grid.voxel_size
            delta = centre - flat_means[gauss]
            p = flat_prec[gauss]
            dx, dy, dz = delta.unbind(-1)
            d2 = (p[:, 0] * dx * dx + p[:, 3] * dy * dy + p[:, 5] * dz * dz
                  + 2 * (p[:, 1] * dx * dy + p[:, 2] * dx * dz + p[:, 4] * dy * dz))
            keep = d2 <= cut2
            voxel = (gauss // q) * V + (ijk[:, 0] * Y + ijk[:, 1]) * Z + ijk[:, 2]
            yield gauss[keep], voxel[keep], delta[keep], d2[keep]
        g_start = g_end


def _alpha_cut2(opac: Tensor, cut2: float, min_alpha: float) -> Tensor:
    """Per-Gaussian squared cut-off: min(cutoff², 2 ln(o / min_alpha)), where o·exp(−d²/2) ≥ min_alpha
    (−inf for o ≤ min_alpha: the Gaussian adds nothing). The C++ kernel's rule, same order of operations."""
    o = opac.double()
    c2 = torch.where(o > min_alpha, 2.0 * torch.log(o / min_alpha), torch.full_like(o, -math.inf))
    return c2.clamp(max=cut2)


def _torch_local_forward(means, prec, opac, cls, radius, grid: GridConfig, cutoff: float,
                         min_alpha: float = 0.0) -> tuple[Tensor, Tensor, Tensor]:
    """The torch path's forward: (out [N·V, 18], log-transmittance [N·V] f64, mass [N·V] f64).

    min_alpha > 0 (inference only) drops the lane values a = o·g below it, by each Gaussian's own cut-off.
    """
    n = means.shape[0]
    V = math.prod(grid.shape)
    cut2 = float(cutoff) ** 2
    flat_opac, flat_cls = opac.reshape(-1), cls.reshape(-1, cls.shape[-1])
    csum = flat_cls.sum(-1)
    own_cut2 = _alpha_cut2(flat_opac, cut2, min_alpha) if min_alpha > 0 else None
    log_t = torch.zeros(n * V, dtype=torch.float64, device=means.device)   # Σ log(1 − a)
    mass = torch.zeros(n * V, dtype=torch.float64, device=means.device)    # M = Σ a Σ_c c
    mix = torch.zeros(n * V, NUM_SEMANTIC, dtype=means.dtype, device=means.device)
    for gauss, voxel, _, d2 in _pair_chunks(means, prec, radius, grid, cut2, _MAX_PAIRS):
        if own_cut2 is not None:
            keep = d2.double() <= own_cut2[gauss]
            gauss, voxel, d2 = gauss[keep], voxel[keep], d2[keep]
        a = (flat_opac[gauss] * torch.exp(-0.5 * d2)).clamp(max=1 - OPACITY_EPS)
        log_t.index_add_(0, voxel, torch.log1p(-a.double()))
        mass.index_add_(0, voxel, (a * csum[gauss]).double())
        mix.index_add_(0, voxel, a[:, None] * flat_cls[gauss])
    trans = torch.exp(log_t)
    occ = -torch.expm1(log_t)
    scale = torch.where(mass > 0, occ / mass.clamp_min(1e-300), torch.zeros_like(mass))
    out = torch.cat([mix * scale[:, None].to(mix.dtype), trans[:, None].to(mix.dtype)], dim=-1)
    return out, log_t, mass


class _TorchLocalSplat(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, prec, opac, cls, radius, grid: GridConfig, cutoff: float):  # type: ignore[override]
        n = means.shape[0]
        out, log_t, mass = _torch_local_forward(means, prec, opac, cls, radius, grid, cutoff)
        ctx.save_for_backward(out, log_t, mass, means, prec, opac, cls, radius)
        ctx.grid, ctx.cutoff = grid, cutoff
        return out.reshape(n, *grid.shape, NUM_CLASSES)

    @staticmethod
    def backward(ctx, grad_out):  # type: ignore[override]
        out, log_t, mass, means, prec, opac, cls, radius = ctx.saved_tensors
        G = grad_out.reshape(-1, NUM_CLASSES)
        trans, occ = torch.exp(log_t), -torch.expm1(log_t)
        # Per voxel: S = Σ_c G_c q_c with q_c = out_c / p, U = T (S − G_free), pm = p / M.
        sq = (G[:, :NUM_SEMANTIC].double() * out[:, :NUM_SEMANTIC].double()).sum(-1)
        S = torch.where(occ > 0, sq / occ.clamp_min(1e-300), torch.zeros_like(sq))
        U = trans * (S - G[:, FREE].double())
        PM = torch.where(mass > 0, occ / mass.clamp_min(1e-300), torch.zeros_like(mass))
        flat_means, flat_prec = means.reshape(-1, 3), prec.reshape(-1, 6)
        flat_opac, flat_cls = opac.reshape(-1), cls.reshape(-1, cls.shape[-1])
        csum = flat_cls.sum(-1)
        dt = torch.float64
        g_means = torch.zeros(flat_means.shape, dtype=dt, device=means.device)
        g_prec = torch.zeros(flat_prec.shape, dtype=dt, device=means.device)
        g_opac = torch.zeros(flat_opac.shape, dtype=dt, device=means.device)
        g_cls = torch.zeros(flat_cls.shape, dtype=dt, device=means.device)
        for gauss, voxel, delta, d2 in _pair_chunks(means, prec, radius, ctx.grid, float(ctx.cutoff) ** 2,
                                                     _MAX_PAIRS):
            g = torch.exp(-0.5 * d2).double()
            raw = flat_opac[gauss].double() * g
            saturated = raw > 1 - OPACITY_EPS
            a = raw.clamp(max=1 - OPACITY_EPS)
            Gv = G[voxel, :NUM_SEMANTIC].double()
            pm, s = PM[voxel], S[voxel]
            g_cls.index_add_(0, gauss, (a * pm)[:, None] * (Gv - s[:, None]))
            gdotc = (Gv * flat_cls[gauss].double()).sum(-1)
            h = U[voxel] / (1 - a) + pm * (gdotc - s * csum[gauss].double())      # dℓ/da
            h = torch.where(saturated, torch.zeros_like(h), h)
            g_opac.index_add_(0, gauss, h * g)
            e = h * a                                                              # dℓ/dg · g
            d = delta.double()
            ed = e[:, None] * d
            g_means.index_add_(0, gauss, ed)                                      # multiplied by P below
            outer = torch.stack([ed[:, 0] * d[:, 0] * 0.5, ed[:, 0] * d[:, 1], ed[:, 0] * d[:, 2],
                                 ed[:, 1] * d[:, 1] * 0.5, ed[:, 1] * d[:, 2], ed[:, 2] * d[:, 2] * 0.5], dim=-1)
            g_prec.index_add_(0, gauss, -outer)
        p = flat_prec.double()
        pmat = torch.stack([p[:, 0], p[:, 1], p[:, 2], p[:, 1], p[:, 3], p[:, 4], p[:, 2], p[:, 4], p[:, 5]],
                           dim=-1).reshape(-1, 3, 3)
        g_means = (pmat @ g_means[:, :, None])[..., 0]
        cast = means.dtype
        return (g_means.to(cast).reshape(means.shape), g_prec.to(cast).reshape(prec.shape),
                g_opac.to(cast).reshape(opac.shape), g_cls.to(cast).reshape(cls.shape), None, None, None)


# --------------------------------------------------------------------------------------------------------
# The slow dense reference
# --------------------------------------------------------------------------------------------------------
def splat_reference(sliced: SlicedGaussians, grid: GridConfig = OCC3D_GRID,
                    mixture: Mixture = DEFAULT_MIXTURE) -> Tensor:
    """Plain dense splat: every Gaussian against every voxel, no cut-off. Small grids only.

    Written from the formulas (the density N(x; μ, Σ) by torch.linalg.det), not from the kernels' inputs.

    Args:
        sliced: Gaussians at the query times (means [B, T, Q, 3], covariances [B, Q, 3, 3], ...).
        grid: the voxel grid.
        mixture: "density" (o·N(x; μ, Σ), GaussianFormer-2) or "opacity" (o·g) class weights.

    Returns:
        [B, T, X, Y, Z, 18] class probabilities (index 17 = free), summing to 1 over the last dim.
    """
    b, t, q = sliced.batch_size, sliced.num_times, sliced.num_gaussians
    centres = voxel_centres(grid, sliced.means.device, sliced.means.dtype).reshape(-1, 3)     # [V, 3]
    delta = centres[None, None, None] - sliced.means[:, :, :, None]                        # [B, T, Q, V, 3]
    precision = torch.linalg.inv(sliced.covariances)                                       # [B, Q, 3, 3]
    d2 = torch.einsum("btqvi,bqij,btqvj->btqv", delta, precision, delta)
    a = (sliced.opacity[..., None] * torch.exp(-0.5 * d2)).clamp(max=1 - OPACITY_EPS)      # [B, T, Q, V]
    trans = torch.prod(1 - a, dim=2)                                                       # [B, T, V]
    sem = sliced.class_probs[..., :NUM_SEMANTIC]
    cls = sem / sem.sum(-1, keepdim=True).clamp_min(1e-12)                                # [B, Q, 17]
    _check_mixture(mixture)
    if mixture == "density":  # a · (2π)^(-3/2) |Σ|^(-1/2): o·N(x; μ, Σ) where a is not clamped
        cls = cls * (torch.linalg.det(sliced.covariances) * (2 * math.pi) ** 3).rsqrt()[..., None]
    mix = torch.einsum("btqv,bqc->btvc", a, cls)
    mass = mix.sum(-1, keepdim=True)
    safe = torch.where(mass > 0, mass, torch.ones_like(mass))
    sem = torch.where(mass > 0, (1 - trans)[..., None] * mix / safe, torch.zeros_like(mix))
    out = torch.cat([sem, trans[..., None]], dim=-1)
    return out.reshape(b, t, *grid.shape, NUM_CLASSES)


# --------------------------------------------------------------------------------------------------------
# Public entry points
# --------------------------------------------------------------------------------------------------------
def _needs_grad(sliced: SlicedGaussians) -> bool:
    """Whether autograd must see the splat: grad mode on and some input tensor requires a gradient."""
    return torch.is_grad_enabled() and any(
        t.requires_grad for t in (sliced.means, sliced.covariances, sliced.opacity, sliced.class_probs))


def _use_cpp(sliced: SlicedGaussians, backend: Backend) -> bool:
    """Whether ``backend`` runs the C++ kernel for these inputs (raises when "cpp" cannot)."""
    if backend not in ("auto", "cpp", "torch", "reference"):
        raise ValueError(f"splat backend must be 'auto', 'cpp', 'torch' or 'reference', got {backend!r}")
    on_cpu = sliced.means.device.type == "cpu"
    if backend == "cpp":
        if not on_cpu:
            raise ValueError(f"splat backend 'cpp' needs CPU tensors, got {sliced.means.device}")
        if cpu_splat_extension() is None:
            raise RuntimeError("splat backend 'cpp' requested but the C++ kernel could not be loaded "
                               "(build it with `make setup` or `python -m gem_core.kernels.build`)")
        return True
    return backend == "auto" and on_cpu and cpu_splat_extension() is not None


def _contiguous_kernel_inputs(sliced: SlicedGaussians, cutoff: float, mixture: str) -> list[Tensor]:
    return [x.contiguous() for x in _kernel_inputs(sliced, cutoff, mixture)]


def splat_to_voxels(sliced: SlicedGaussians, grid: GridConfig = OCC3D_GRID, cutoff: float = 3.0,
                    backend: Backend = "auto", mixture: Mixture = DEFAULT_MIXTURE) -> Tensor:
    """Splat sliced Gaussians into the voxel grid (differentiable w.r.t. every input tensor).

    Args:
        sliced: Gaussians at the query times; means [B, T, Q, 3] m, covariances [B, Q, 3, 3] m²,
            opacity [B, T, Q] (effective, o·w(t)), class_probs [B, Q, 18].
        grid: the voxel grid (default Occ3D 200 x 200 x 16, 0.4 m).
        cutoff: local-aggregation radius in standard deviations (Mahalanobis distance); ``math.inf`` touches
            every voxel. Ignored by the reference backend.
        backend: "auto" (C++ kernel on CPU when it loads, else torch), "cpp", "torch" or "reference".
        mixture: class weights, "density" (o·N(x; μ, Σ), the default) or "opacity" (o·g, the ablation).

    Returns:
        [B, T, X, Y, Z, 18] probabilities summing to 1 over the last dim; index 17 = free = 1 − occupancy.
        Without gradients the C++ backends skip Gaussians with o·w(t) ≤ ``INFERENCE_MIN_OPACITY``.
    """
    use_cpp = _use_cpp(sliced, backend)
    _check_mixture(mixture)
    _check_inputs(sliced, cutoff)
    if sliced.num_gaussians == 0:
        return _all_free(sliced, grid)
    if backend == "reference":
        return splat_reference(sliced, grid, mixture)
    shape = (sliced.batch_size, sliced.num_times, *grid.shape, NUM_CLASSES)
    if use_cpp and not _needs_grad(sliced):
        ext = cpu_splat_extension()
        out, _, _ = ext.forward(*_contiguous_kernel_inputs(sliced, cutoff, mixture), *_grid_args(grid, cutoff),
                                OPACITY_EPS, False, INFERENCE_MIN_OPACITY)
        return out.reshape(shape)
    fn = _CppSplat if use_cpp else _TorchLocalSplat
    out = fn.apply(*_kernel_inputs(sliced, cutoff, mixture), grid, float(cutoff))
    return out.reshape(shape)


def _allowed_classes(classes: Sequence[int] | None, device: torch.device) -> Tensor | None:
    """[17] bool mask of the labels to keep, or None for all."""
    if classes is None:
        return None
    allowed = torch.zeros(NUM_SEMANTIC, dtype=torch.bool, device=device)
    for c in classes:
        if not 0 <= int(c) < NUM_SEMANTIC:
            raise ValueError(f"splat_sparse classes must be in 0..{NUM_SEMANTIC - 1}, got {c}")
        allowed[int(c)] = True
    return allowed


def _axis_centres(grid: GridConfig, device: torch.device, dtype: torch.dtype) -> list[Tensor]:
    """Voxel-centre coordinates along x, y, z: [X], [Y], [Z] metres (the values of :func:`voxel_centres`)."""
    return [lo + (torch.arange(n, device=device, dtype=dtype) + 0.5) * grid.voxel_size
            for (lo, _), n in zip((grid.x_range, grid.y_range, grid.z_range), grid.shape)]


def _splat_sparse_cpp(sliced: SlicedGaussians, grid: GridConfig, min_probability: float, allowed: Tensor | None,
                      cutoff: float, min_alpha: float, mixture: str) -> SparseOccupancy:
    """Inference-only sparse splat by the C++ kernel's two-pass ``sparse_forward`` (no dense grid)."""
    dtype, device = sliced.means.dtype, sliced.means.device
    if sliced.num_gaussians == 0:
        empty = torch.zeros(0, dtype=torch.long, device=device)
        return SparseOccupancy(indices=empty.reshape(0, 5), labels=empty,
                               probability=torch.zeros(0, dtype=dtype, device=device),
                               centres=torch.zeros(0, 3, dtype=dtype, device=device))
    ext = cpu_splat_extension()
    b, t, q = sliced.batch_size, sliced.num_times, sliced.num_gaussians
    mask = allowed if allowed is not None else torch.zeros(0, dtype=torch.bool)
    # Σ⁻¹ by the dense path's own (elementwise, serial) ops, so that d² and the cut-off test are identical; the
    # kernel checks and prepares the rest itself: no torch reductions or copies on the way.
    indices, labels, occupancy, centres = ext.sparse_forward(
        sliced.means.reshape(b * t, q, 3).contiguous(), sliced.covariances.contiguous(),
        _symmetric_inverse_6(sliced.covariances).contiguous(),
        sliced.opacity.reshape(b * t, q).contiguous(), sliced.class_probs.contiguous(), list(grid.origin),
        float(grid.voxel_size), list(grid.shape), float(cutoff), OPACITY_EPS, float(min_probability),
        INFERENCE_MIN_OPACITY, float(min_alpha), t, mask, *_axis_centres(grid, device, dtype),
        mixture == "density")
    return SparseOccupancy(indices=indices, labels=labels, probability=occupancy, centres=centres)


def splat_sparse(sliced: SlicedGaussians, grid: GridConfig = OCC3D_GRID, min_probability: float = 0.5,
                 classes: Sequence[int] | None = None, cutoff: float = 3.0,
                 backend: Backend = "auto", min_alpha: float = 0.0,
                 mixture: Mixture = DEFAULT_MIXTURE) -> SparseOccupancy:
    """Occupied voxels only: those with occupancy ≥ ``min_probability`` (and a label in ``classes`` if given).

    Without gradients (grad mode off or no input requiring one) and with the C++ backend, this runs the
    kernel's sparse pass (no dense grid, B·T slices in one call); its result equals the dense path's.

    Args:
        sliced: as for :func:`splat_to_voxels`.
        grid: the voxel grid.
        min_probability: occupancy threshold in [0, 1] (0 keeps every voxel with occupancy > 0).
        classes: keep only voxels whose argmax label (0..16) is one of these; None keeps all.
        cutoff, backend: as for :func:`splat_to_voxels`.
        min_alpha: inference-time approximation, 0 (default) = exact. Each Gaussian's contribution
            a = o·w(t)·g(x) to a voxel is left out where it is below ``min_alpha``: its cut-off shrinks to
            d² ≤ 2 ln(o·w(t) / min_alpha) (a faint Gaussian touches fewer voxels; one with o·w(t) ≤
            min_alpha none). 1/255 is the 3D Gaussian Splatting rasteriser's rule; it changes a voxel's
            occupancy by at most the sum of the left-out contributions. Not differentiable: a ValueError
            when an input needs a gradient.
        mixture: as for :func:`splat_to_voxels` (it decides the labels, not the occupancy).

    Returns:
        SparseOccupancy with indices [N, 5] (b, t, i, j, k) in row-major order, labels [N], probability [N],
        centres [N, 3] m.
    """
    if not 0 <= min_probability <= 1:
        raise ValueError(f"min_probability must be in [0, 1], got {min_probability}")
    if not 0 <= min_alpha < 1:
        raise ValueError(f"min_alpha must be in [0, 1), got {min_alpha}")
    _check_mixture(mixture)
    allowed = _allowed_classes(classes, sliced.means.device)
    if _use_cpp(sliced, backend) and not _needs_grad(sliced):
        if not cutoff > 0:
            raise ValueError(f"splat cutoff must be positive (in standard deviations), got {cutoff}")
        return _splat_sparse_cpp(sliced, grid, min_probability, allowed, cutoff, min_alpha, mixture)
    if min_alpha > 0:
        probs = _splat_faint_dropped(sliced, grid, cutoff, backend, min_alpha, mixture)
    else:
        probs = splat_to_voxels(sliced, grid, cutoff=cutoff, backend=backend, mixture=mixture)
    occupancy = 1 - probs[..., FREE]
    keep = occupancy >= min_probability
    if min_probability == 0:
        keep = keep & (occupancy > 0)
    labels_dense = probs[..., :NUM_SEMANTIC].argmax(-1)
    if allowed is not None:
        keep = keep & allowed[labels_dense]
    indices = keep.nonzero()
    centres = voxel_centres(grid, probs.device, probs.dtype)[indices[:, 2], indices[:, 3], indices[:, 4]]
    return SparseOccupancy(indices=indices, labels=labels_dense[keep], probability=occupancy[keep], centres=centres)


def _splat_faint_dropped(sliced: SlicedGaussians, grid: GridConfig, cutoff: float, backend: Backend,
                         min_alpha: float, mixture: str = DEFAULT_MIXTURE) -> Tensor:
    """Dense probabilities with contributions below ``min_alpha`` left out (torch path; splat_sparse's fallback)."""
    if _needs_grad(sliced):
        raise ValueError("min_alpha > 0 is an inference-only approximation: no input may require a gradient")
    if backend == "reference":
        raise ValueError("the reference backend has no cut-off, so no min_alpha")
    _check_inputs(sliced, cutoff)
    shape = (sliced.batch_size, sliced.num_times, *grid.shape, NUM_CLASSES)
    if sliced.num_gaussians == 0:
        return _all_free(sliced, grid)
    out, _, _ = _torch_local_forward(*_kernel_inputs(sliced, cutoff, mixture), grid, cutoff, min_alpha)
    return out.reshape(shape)
