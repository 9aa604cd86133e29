"""The continuous 4D Gaussian world: structured primitives, slicing at a query time, the full-4D ablation.

A structured primitive (GEM) has a spatial mean μ_s, a spatial covariance Σ_{s|t} = R S Sᵀ Rᵀ, a
temporal anchor μ_t with temporal scale σ_t and a constant velocity v = v_ego + α v_dyn. Sliced at time t
its mean moves to μ_s + v (t − μ_t), its covariance stays Σ_{s|t}, and its opacity is modulated by the
temporal weight w(t) = exp(−(t − μ_t)² / (2 σ_t²)).

This is exactly Gaussian conditioning of the joint 4D Gaussian with mean (μ_s, μ_t) and covariance

    Σ4 = [[Σ_{s|t} + σ_t² v vᵀ, σ_t² v],
          [σ_t² vᵀ,             σ_t²  ]]

on t (see :func:`structured_joint_gaussian` and :func:`condition_on_time`). The ablation
:class:`FullGaussianWorld` learns an unconstrained Σ4 = R4 S4 S4ᵀ R4ᵀ with a 4D rotation built from a
pair of unit quaternions (left and right isoclinic rotations) and is sliced by the same conditioning.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path

import torch
from torch import Tensor

from gem_core.classes import NUM_CLASSES
from gem_core.geometry import quat_normalize, rotation_from_quat_wxyz

__all__ = [
    "GaussianWorld", "FullGaussianWorld", "SlicedGaussians",
    "structured_joint_gaussian", "condition_on_time", "rotation_4d",
]


def _times_tensor(t: float | Tensor, batch_size: int, like: Tensor) -> Tensor:
    """Query times as a [B, T] tensor (seconds) from a float, a [B] or a [B, T] tensor."""
    if isinstance(t, Tensor):
        t = t.to(device=like.device, dtype=like.dtype)
        if t.dim() == 0:
            t = t.reshape(1, 1).expand(batch_size, 1)
        elif t.dim() == 1:
            if t.shape[0] != batch_size:
                raise ValueError(f"query times of shape [B] must have B = {batch_size}, got {tuple(t.shape)}")
            t = t[:, None]
        elif t.dim() == 2:
            if t.shape[0] != batch_size:
                raise ValueError(f"query times of shape [B, T] must have B = {batch_size}, got {tuple(t.shape)}")
        else:
            raise ValueError(f"query times must be a float, [B] or [B, T], got shape {tuple(t.shape)}")
        if not torch.isfinite(t).all():
            raise ValueError("query times must be finite")
        return t
    t = float(t)
    if t != t or t in (float("inf"), float("-inf")):
        raise ValueError(f"query time must be finite, got {t}")
    return torch.full((batch_size, 1), t, device=like.device, dtype=like.dtype)


@dataclass
class SlicedGaussians:
    """The 3D Gaussians seen at query times: what the splatter consumes.

    Attributes:
        means: [B, T, Q, 3] metres, ego frame (at the query time).
        covariances: [B, Q, 3, 3] m², time-invariant spatial covariance.
        opacity: [B, T, Q] effective opacity o·w(t) in [0, 1].
        class_probs: [B, Q, 18] softmax of the class logits (index 17 = free).
        times: [B, T] query times, seconds.
    """

    means: Tensor
    covariances: Tensor
    opacity: Tensor
    class_probs: Tensor
    times: Tensor

    def __post_init__(self) -> None:
        if self.means.dim() != 4 or self.means.shape[-1] != 3:
            raise ValueError(f"SlicedGaussians.means must be [B, T, Q, 3], got {tuple(self.means.shape)}")
        b, t, q, _ = self.means.shape
        expected = {
            "covariances": (b, q, 3, 3), "opacity": (b, t, q), "class_probs": (b, q, NUM_CLASSES), "times": (b, t),
        }
        for name, shape in expected.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise ValueError(f"SlicedGaussians.{name} must have shape {shape} (from means [B, T, Q, 3] = "
                                 f"{tuple(self.means.shape)}), got {got}")

    @property
    def batch_size(self) -> int:
        return self.means.shape[0]

    @property
    def num_times(self) -> int:
        return self.means.shape[1]

    @property
    def num_gaussians(self) -> int:
        return self.means.shape[2]


def _check_finite(owner: str, name: str, value: Tensor) -> None:
    if not torch.isfinite(value).all():
        raise ValueError(f"{owner}.{name} contains non-finite values (NaN or inf)")


def _check_positive(owner: str, name: str, value: Tensor) -> None:
    if value.numel() and not (value > 0).all():
        raise ValueError(f"{owner}.{name} must be strictly positive, got min {value.min().item():.3g}")


def _check_opacity(owner: str, value: Tensor) -> None:
    if value.numel() and not ((value >= 0) & (value <= 1)).all():
        raise ValueError(f"{owner}.opacity must lie in [0, 1], got range [{value.min().item():.3g}, "
                         f"{value.max().item():.3g}]")


def _check_quats(owner: str, name: str, value: Tensor) -> None:
    if value.numel() and not (value.norm(dim=-1) > 1e-8).all():
        raise ValueError(f"{owner}.{name} contains zero-length quaternions")


def _check_shapes(owner: str, obj: object, expected: dict[str, tuple[int, ...]]) -> None:
    """Check each field against a shape template; -1 = the batch size B, -2 = the number Q of Gaussians."""
    first = getattr(obj, next(iter(expected)))
    if first.dim() < 2:
        raise ValueError(f"{owner}.{next(iter(expected))} must be batch first [B, Q, ...], got {tuple(first.shape)}")
    b, q = first.shape[:2]
    for name, template in expected.items():
        value = getattr(obj, name)
        if not isinstance(value, Tensor):
            raise ValueError(f"{owner}.{name} must be a torch.Tensor, got {type(value).__name__}")
        shape = tuple(b if d == -1 else q if d == -2 else d for d in template)
        if tuple(value.shape) != shape:
            pretty = ", ".join("B" if d == -1 else "Q" if d == -2 else str(d) for d in template)
            raise ValueError(f"{owner}.{name} must have shape [{pretty}] = {shape} (B = {b}, Q = {q}), "
                             f"got {tuple(value.shape)}")
        if value.device != first.device:
            raise ValueError(f"{owner}.{name} is on {value.device}, other fields on {first.device}")


class _TensorValue:
    """Shared value behaviour of the Gaussian-world dataclasses: device moves, detaching, safe save/load."""

    def _replace_tensors(self, fn):  # type: ignore[no-untyped-def]
        return type(self)(**{f.name: fn(getattr(self, f.name)) for f in fields(self)})  # type: ignore[arg-type]

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None):  # type: ignore[no-untyped-def]
        """A copy with every tensor moved to ``device`` (and cast to floating ``dtype`` if given)."""
        return self._replace_tensors(lambda x: x.to(device=device, dtype=dtype))

    def detach(self):  # type: ignore[no-untyped-def]
        """A copy with every tensor detached from the autograd graph."""
        return self._replace_tensors(lambda x: x.detach())

    def save(self, path: str | Path) -> None:
        """Save as a plain dict of CPU tensors (loadable with ``torch.load(weights_only=True)``)."""
        payload = {f.name: getattr(self, f.name).detach().cpu().contiguous() for f in fields(self)}  # type: ignore[arg-type]
        payload["__kind__"] = torch.tensor([ord(c) for c in type(self).__name__], dtype=torch.int64)
        torch.save(payload, str(path))

    @classmethod
    def load(cls, path: str | Path, map_location: torch.device | str = "cpu"):  # type: ignore[no-untyped-def]
        """Load a world saved with :meth:`save`; safe loading (tensors only)."""
        payload = torch.load(str(path), map_location=map_location, weights_only=True)
        if not isinstance(payload, dict):
            raise ValueError(f"{path}: expected a dict of tensors, got {type(payload).__name__}")
        kind = payload.pop("__kind__", None)
        if kind is not None and "".join(chr(int(c)) for c in kind) != cls.__name__:
            raise ValueError(f"{path} holds a {''.join(chr(int(c)) for c in kind)}, not a {cls.__name__}")
        names = [f.name for f in fields(cls)]  # type: ignore[arg-type]
        missing = [n for n in names if n not in payload]
        if missing:
            raise ValueError(f"{path}: missing fields {missing} for {cls.__name__}")
        return cls(**{n: payload[n] for n in names})


@dataclass
class GaussianWorld(_TensorValue):
    """Structured 4D semantic Gaussians (GEM), batch first; validated on construction.

    Attributes:
        means: [B, Q, 3] μ_s, metres: the position at t = μ_t, in the ego frame at μ_t (slice_at(t) moves it
            by v (t − μ_t) into the ego frame at t).
        t_anchor: [B, Q] μ_t, seconds.
        vel_ego: [B, Q, 3] ego-induced scene velocity, m/s (z = 0).
        vel_dyn: [B, Q, 3] dynamic velocity, m/s (z = 0).
        alpha: [B, Q] dynamic weight α in [0, 1].
        scales: [B, Q, 3] metres, > 0 (S of Σ_{s|t} = R S Sᵀ Rᵀ).
        quats: [B, Q, 4] unit quaternions (w, x, y, z), R of Σ_{s|t}.
        sigma_t: [B, Q] σ_t, seconds, > 0.
        opacity: [B, Q] o in [0, 1].
        logits: [B, Q, 18] Occ3D class logits (index 17 = free).
    """

    means: Tensor
    t_anchor: Tensor
    vel_ego: Tensor
    vel_dyn: Tensor
    alpha: Tensor
    scales: Tensor
    quats: Tensor
    sigma_t: Tensor
    opacity: Tensor
    logits: Tensor

    def __post_init__(self) -> None:
        owner = "GaussianWorld"
        _check_shapes(owner, self, {
            "means": (-1, -2, 3), "t_anchor": (-1, -2), "vel_ego": (-1, -2, 3), "vel_dyn": (-1, -2, 3),
            "alpha": (-1, -2), "scales": (-1, -2, 3), "quats": (-1, -2, 4), "sigma_t": (-1, -2),
            "opacity": (-1, -2), "logits": (-1, -2, NUM_CLASSES),
        })
        with torch.no_grad():
            for f in fields(self):
                _check_finite(owner, f.name, getattr(self, f.name))
            _check_positive(owner, "scales", self.scales)
            _check_positive(owner, "sigma_t", self.sigma_t)
            _check_opacity(owner, self.opacity)
            _check_quats(owner, "quats", self.quats)

    @property
    def batch_size(self) -> int:
        return self.means.shape[0]

    @property
    def num_gaussians(self) -> int:
        return self.means.shape[1]

    @property
    def velocity(self) -> Tensor:
        """v = v_ego + α v_dyn: [B, Q, 3] m/s."""
        return self.vel_ego + self.alpha[..., None] * self.vel_dyn

    @property
    def class_probs(self) -> Tensor:
        """Softmax of the class logits: [B, Q, 18]."""
        return torch.softmax(self.logits, dim=-1)

    @property
    def covariance(self) -> Tensor:
        """Σ_{s|t} = R S Sᵀ Rᵀ: [B, Q, 3, 3] m²."""
        r = rotation_from_quat_wxyz(self.quats)
        rs = r * self.scales[..., None, :]
        return rs @ rs.transpose(-1, -2)

    def slice_at(self, t: float | Tensor, frame_time: float | None = None) -> SlicedGaussians:
        """The 3D Gaussians at query time(s) t, expressed in the ego frame at t or at a fixed ``frame_time``.

        Args:
            t: seconds; a float (same for the batch), [B] (one time per sample) or [B, T].
            frame_time: None (default): positions in the ego frame *at each query time t* (as Occ3D labels of
                that future keyframe are, what training and scoring use). A float f (seconds, e.g. 0.0 = the
                observation): positions in the ego frame at time f for every t. Only the ego-induced part
                of the velocity moves the world between ego frames, so the primitive at time t sits at
                μ_s + v (f − μ_t) + α v_dyn (t − f) in the ego frame at f: with f = 0 the static world stays
                put and only dynamic motion remains (the frame ROS outputs stamped at the observation use).
                First order in the ego motion, like v_ego itself: the covariance is not rotated.

        Returns:
            SlicedGaussians with means μ_s + v (t − μ_t) [B, T, Q, 3] (or the ``frame_time`` form above),
            covariance Σ_{s|t} [B, Q, 3, 3] and effective opacity o·exp(−(t − μ_t)² / (2 σ_t²)) [B, T, Q].
        """
        times = _times_tensor(t, self.batch_size, self.means)
        dt = times[:, :, None] - self.t_anchor[:, None, :]                      # [B, T, Q] s
        if frame_time is None:
            means = self.means[:, None] + self.velocity[:, None] * dt[..., None]    # [B, T, Q, 3], ego at t
        else:
            f = float(frame_time)
            if not math.isfinite(f):
                raise ValueError(f"frame_time must be finite (seconds) or None, got {frame_time}")
            to_frame = f - self.t_anchor[:, None, :]                                 # [B, 1, Q] s, μ_t -> f
            after = (times - f)[:, :, None, None]                                    # [B, T, 1, 1] s, f -> t
            dyn = (self.alpha[..., None] * self.vel_dyn)[:, None]                    # [B, 1, Q, 3] m/s
            means = self.means[:, None] + self.velocity[:, None] * to_frame[..., None] + dyn * after
        weight = torch.exp(-0.5 * (dt / self.sigma_t[:, None]) ** 2)             # w(t), [B, T, Q]
        return SlicedGaussians(means=means, covariances=self.covariance, opacity=self.opacity[:, None] * weight,
                               class_probs=self.class_probs, times=times)

    def joint_gaussian(self) -> tuple[Tensor, Tensor]:
        """The equivalent joint 4D Gaussian; see :func:`structured_joint_gaussian`."""
        return structured_joint_gaussian(self.means, self.t_anchor, self.covariance, self.velocity, self.sigma_t)


def structured_joint_gaussian(means: Tensor, t_anchor: Tensor, covariance: Tensor, velocity: Tensor,
                              sigma_t: Tensor) -> tuple[Tensor, Tensor]:
    """The joint 4D Gaussian equivalent to a structured primitive.

    Args:
        means: [..., 3] μ_s, metres.
        t_anchor: [...] μ_t, seconds.
        covariance: [..., 3, 3] Σ_{s|t}, m².
        velocity: [..., 3] v, m/s.
        sigma_t: [...] σ_t, seconds.

    Returns:
        (mean4 [..., 4] = (μ_s, μ_t), cov4 [..., 4, 4] = [[Σ + σ_t² v vᵀ, σ_t² v], [σ_t² vᵀ, σ_t²]]),
        coordinates ordered (x, y, z, t).
    """
    var_t = sigma_t ** 2
    sv = var_t[..., None] * velocity                                             # σ_t² v, [..., 3]
    top = torch.cat([covariance + sv[..., :, None] * velocity[..., None, :], sv[..., :, None]], dim=-1)
    bottom = torch.cat([sv, var_t[..., None]], dim=-1)[..., None, :]
    return torch.cat([means, t_anchor[..., None]], dim=-1), torch.cat([top, bottom], dim=-2)


def condition_on_time(mean4: Tensor, cov4: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Condition joint 4D Gaussians (x, y, z, t) on time.

    Args:
        mean4: [B, Q, 4] (μ_s, μ_t).
        cov4: [B, Q, 4, 4] joint covariance, symmetric positive definite.
        t: [B, T] query times, seconds.

    Returns:
        (conditional mean μ_s + Σ_st Σ_tt⁻¹ (t − μ_t) [B, T, Q, 3],
         conditional covariance Σ_ss − Σ_st Σ_tt⁻¹ Σ_ts [B, Q, 3, 3] (independent of t),
         temporal marginal weight exp(−(t − μ_t)² / (2 Σ_tt)) [B, T, Q], unnormalised so that it is 1 at μ_t).
    """
    var_t = cov4[..., 3, 3]                                                      # Σ_tt, [B, Q]
    gain = cov4[..., :3, 3] / var_t[..., None]                                   # Σ_st Σ_tt⁻¹, [B, Q, 3]
    dt = t[:, :, None] - mean4[:, None, :, 3]                                    # [B, T, Q]
    cond_mean = mean4[:, None, :, :3] + gain[:, None] * dt[..., None]
    cond_cov = cov4[..., :3, :3] - gain[..., :, None] * cov4[..., None, 3, :3]
    weight = torch.exp(-0.5 * dt ** 2 / var_t[:, None])
    return cond_mean, cond_cov, weight


def _left_matrix(q: Tensor) -> Tensor:
    """L(q): p ↦ q ⊗ p as a 4x4 matrix in the quaternion basis (w, x, y, z). q: [..., 4] -> [..., 4, 4]."""
    a, b, c, d = q.unbind(-1)
    return torch.stack([
        a, -b, -c, -d,
        b, a, -d, c,
        c, d, a, -b,
        d, -c, b, a,
    ], dim=-1).reshape(*q.shape[:-1], 4, 4)


def _right_matrix(q: Tensor) -> Tensor:
    """R(q): p ↦ p ⊗ q as a 4x4 matrix in the quaternion basis (w, x, y, z). q: [..., 4] -> [..., 4, 4]."""
    p, q1, r, s = q.unbind(-1)
    return torch.stack([
        p, -q1, -r, -s,
        q1, p, s, -r,
        r, -s, p, q1,
        s, r, -q1, p,
    ], dim=-1).reshape(*q.shape[:-1], 4, 4)


_XYZT_FROM_WXYZ = (1, 2, 3, 0)  # 4D coordinate (x, y, z, t) ↔ quaternion component (x, y, z, w)


def rotation_4d(q_left: Tensor, q_right: Tensor) -> Tensor:
    """4D rotation R4 = L(q_l) R(q_r) acting on (x, y, z, t) coordinates.

    The 4D point (x, y, z, t) is identified with the quaternion (t, x, y, z), so R4 u = q_l ⊗ u ⊗ q_r.
    With q_r = conj(q_l) it rotates xyz by rotation_from_quat_wxyz(q_l) and leaves t unchanged (no space-time coupling).

    Args:
        q_left, q_right: [..., 4] quaternions (w, x, y, z); normalised here.

    Returns:
        [..., 4, 4] orthonormal matrices, rows and columns ordered (x, y, z, t).
    """
    r = _left_matrix(quat_normalize(q_left)) @ _right_matrix(quat_normalize(q_right))
    perm = list(_XYZT_FROM_WXYZ)
    return r[..., perm, :][..., :, perm]


@dataclass
class FullGaussianWorld(_TensorValue):
    """Ablation: unconstrained 4D Gaussians Σ4 = R4 S4 S4ᵀ R4ᵀ, sliced by Gaussian conditioning.

    Attributes:
        means: [B, Q, 4] (x, y, z, t) mean; metres and seconds.
        scales: [B, Q, 4] (x, y, z, t) scales along the rotated axes; metres / seconds, > 0.
        q_left: [B, Q, 4] left isoclinic quaternion (w, x, y, z).
        q_right: [B, Q, 4] right isoclinic quaternion (w, x, y, z).
        opacity: [B, Q] o in [0, 1].
        logits: [B, Q, 18] Occ3D class logits.
    """

    means: Tensor
    scales: Tensor
    q_left: Tensor
    q_right: Tensor
    opacity: Tensor
    logits: Tensor

    def __post_init__(self) -> None:
        owner = "FullGaussianWorld"
        _check_shapes(owner, self, {
            "means": (-1, -2, 4), "scales": (-1, -2, 4), "q_left": (-1, -2, 4), "q_right": (-1, -2, 4),
            "opacity": (-1, -2), "logits": (-1, -2, NUM_CLASSES),
        })
        with torch.no_grad():
            for f in fields(self):
                _check_finite(owner, f.name, getattr(self, f.name))
            _check_positive(owner, "scales", self.scales)
            _check_opacity(owner, self.opacity)
            _check_quats(owner, "q_left", self.q_left)
            _check_quats(owner, "q_right", self.q_right)

    @property
    def batch_size(self) -> int:
        return self.means.shape[0]

    @property
    def num_gaussians(self) -> int:
        return self.means.shape[1]

    @property
    def class_probs(self) -> Tensor:
        """Softmax of the class logits: [B, Q, 18]."""
        return torch.softmax(self.logits, dim=-1)

    @property
    def covariance(self) -> Tensor:
        """Σ4 = R4 S4 S4ᵀ R4ᵀ: [B, Q, 4, 4], coordinates (x, y, z, t)."""
        rs = rotation_4d(self.q_left, self.q_right) * self.scales[..., None, :]
        return rs @ rs.transpose(-1, -2)

    def slice_at(self, t: float | Tensor, frame_time: float | None = None) -> SlicedGaussians:
        """The 3D Gaussians at query time(s) t by conditioning Σ4 on t (same interface as GaussianWorld).

        Raises:
            ValueError: ``frame_time`` given: a full 4D Gaussian has one velocity, with no ego-induced part to
                take out, so it can only be sliced in the ego frame at t.
        """
        if frame_time is not None:
            raise ValueError("FullGaussianWorld.slice_at: frame_time needs the decoupled velocity (vel_ego + α "
                             "vel_dyn) of GaussianWorld; a full 4D Gaussian is sliced in the ego frame at t only")
        times = _times_tensor(t, self.batch_size, self.means)
        means, cov, weight = condition_on_time(self.means, self.covariance, times)
        return SlicedGaussians(means=means, covariances=cov, opacity=self.opacity[:, None] * weight,
                               class_probs=self.class_probs, times=times)
