"""GaussianWorld / FullGaussianWorld: validation, slicing, joint 4D conditioning, save/load."""

from __future__ import annotations

import pytest
import torch
from torch.testing import assert_close

from gem_core.gaussians import (
    FullGaussianWorld, GaussianWorld, SlicedGaussians, condition_on_time, rotation_4d, structured_joint_gaussian,
)
from gem_core.geometry import rotation_from_quat_wxyz

F64 = torch.float64


def make_world(b: int = 2, q: int = 5, seed: int = 0, dtype: torch.dtype = F64) -> GaussianWorld:
    g = torch.Generator().manual_seed(seed)
    planar = torch.tensor([1.0, 1.0, 0.0], dtype=dtype)
    return GaussianWorld(
        means=torch.randn(b, q, 3, generator=g, dtype=dtype) * 3,
        t_anchor=torch.rand(b, q, generator=g, dtype=dtype) - 0.5,
        vel_ego=torch.randn(b, q, 3, generator=g, dtype=dtype) * planar,
        vel_dyn=torch.randn(b, q, 3, generator=g, dtype=dtype) * planar,
        alpha=torch.rand(b, q, generator=g, dtype=dtype),
        scales=0.1 + torch.rand(b, q, 3, generator=g, dtype=dtype),
        quats=torch.randn(b, q, 4, generator=g, dtype=dtype),
        sigma_t=0.3 + torch.rand(b, q, generator=g, dtype=dtype),
        opacity=torch.rand(b, q, generator=g, dtype=dtype) * 0.9,
        logits=torch.randn(b, q, 18, generator=g, dtype=dtype),
    )


def replaced(world: GaussianWorld, **changes: torch.Tensor) -> GaussianWorld:
    fields = {name: getattr(world, name) for name in world.__dataclass_fields__}
    fields.update(changes)
    return GaussianWorld(**fields)


def test_properties_and_shapes():
    w = make_world()
    assert (w.batch_size, w.num_gaussians) == (2, 5)
    assert_close(w.velocity, w.vel_ego + w.alpha[..., None] * w.vel_dyn)
    assert_close(w.class_probs.sum(-1), torch.ones(2, 5, dtype=F64))
    r = rotation_from_quat_wxyz(w.quats)
    expected = r @ torch.diag_embed(w.scales ** 2) @ r.transpose(-1, -2)
    assert_close(w.covariance, expected)


@pytest.mark.parametrize("t", [0.7, "batch", "batch_time"])
def test_slice_at_formula(t):
    w = make_world()
    times = {0.7: 0.7, "batch": torch.tensor([0.2, 1.5], dtype=F64),
             "batch_time": torch.tensor([[0.0, 1.0, 3.0], [0.5, 0.5, 2.0]], dtype=F64)}[t]
    s = w.slice_at(times)
    tt = s.times
    assert tt.shape[0] == 2
    dt = tt[:, :, None] - w.t_anchor[:, None]
    assert_close(s.means, w.means[:, None] + w.velocity[:, None] * dt[..., None])
    assert_close(s.opacity, w.opacity[:, None] * torch.exp(-dt ** 2 / (2 * w.sigma_t[:, None] ** 2)))
    assert_close(s.covariances, w.covariance)


def test_joint_conditioning_reproduces_structured_slice():
    w = make_world(q=7)
    times = torch.tensor([[-1.0, 0.0, 0.4, 3.0], [0.1, 1.37, 2.0, 2.5]], dtype=F64)
    mean4, cov4 = w.joint_gaussian()
    assert cov4.shape == (2, 7, 4, 4)
    assert_close(cov4, cov4.transpose(-1, -2))
    assert (torch.linalg.eigvalsh(cov4) > 0).all()
    cond_mean, cond_cov, weight = condition_on_time(mean4, cov4, times)
    s = w.slice_at(times)
    assert_close(cond_mean, s.means, rtol=0, atol=1e-12)
    assert_close(cond_cov, s.covariances, rtol=0, atol=1e-12)
    assert_close(w.opacity[:, None] * weight, s.opacity, rtol=0, atol=1e-12)


def test_conditional_covariance_independent_of_t():
    w = make_world()
    mean4, cov4 = structured_joint_gaussian(w.means, w.t_anchor, w.covariance, w.velocity, w.sigma_t)
    _, cov_a, _ = condition_on_time(mean4, cov4, torch.zeros(2, 1, dtype=F64))
    _, cov_b, _ = condition_on_time(mean4, cov4, torch.full((2, 1), 2.9, dtype=F64))
    assert_close(cov_a, cov_b, rtol=0, atol=0)


def test_rotation_4d_orthonormal_and_block_diagonal_for_conjugate_pair():
    g = torch.Generator().manual_seed(3)
    ql, qr = torch.randn(6, 4, generator=g, dtype=F64), torch.randn(6, 4, generator=g, dtype=F64)
    r4 = rotation_4d(ql, qr)
    assert_close(r4 @ r4.transpose(-1, -2), torch.eye(4, dtype=F64).expand(6, 4, 4))
    conj = ql * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=F64)
    r4 = rotation_4d(ql, conj)
    assert_close(r4[:, :3, :3], rotation_from_quat_wxyz(ql))
    assert_close(r4[:, 3, 3], torch.ones(6, dtype=F64))
    assert_close(r4[:, :3, 3], torch.zeros(6, 3, dtype=F64))


def test_full4d_without_coupling_equals_structured_with_zero_velocity():
    w = make_world(q=6)
    zero = torch.zeros_like(w.vel_ego)
    structured = replaced(w, vel_ego=zero, vel_dyn=zero)
    conj = w.quats * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=F64)
    full = FullGaussianWorld(
        means=torch.cat([w.means, w.t_anchor[..., None]], -1),
        scales=torch.cat([w.scales, w.sigma_t[..., None]], -1),
        q_left=w.quats, q_right=conj, opacity=w.opacity, logits=w.logits,
    )
    times = torch.tensor([[0.0, 0.8, 2.5], [1.0, 1.5, 3.0]], dtype=F64)
    a, b = full.slice_at(times), structured.slice_at(times)
    for name in ("means", "covariances", "opacity", "class_probs", "times"):
        assert_close(getattr(a, name), getattr(b, name), rtol=0, atol=1e-12)


def test_full4d_with_coupling_moves_the_mean():
    g = torch.Generator().manual_seed(5)
    full = FullGaussianWorld(
        means=torch.zeros(1, 3, 4, dtype=F64), scales=torch.tensor([0.2, 0.5, 0.8, 1.0], dtype=F64).expand(1, 3, 4),  # anisotropic
        q_left=torch.randn(1, 3, 4, generator=g, dtype=F64), q_right=torch.randn(1, 3, 4, generator=g, dtype=F64),
        opacity=torch.full((1, 3), 0.5, dtype=F64), logits=torch.zeros(1, 3, 18, dtype=F64),
    )
    s = full.slice_at(torch.tensor([[0.0, 1.0]], dtype=F64))
    assert_close(s.means[:, 0], torch.zeros(1, 3, 3, dtype=F64))
    assert s.means[:, 1].abs().max() > 1e-3           # space-time coupling: the mean drifts with t
    assert (torch.linalg.eigvalsh(s.covariances) > 0).all()
    assert (s.opacity[:, 1] < s.opacity[:, 0]).all()


def test_gradients_reach_every_parameter():
    w = make_world()
    for name in w.__dataclass_fields__:
        getattr(w, name).requires_grad_(True)
    s = w.slice_at(torch.tensor([[0.5, 2.0], [1.0, 3.0]], dtype=F64))
    loss = (s.means ** 2).sum() + s.opacity.sum() + s.covariances.sum() + (s.class_probs * torch.arange(18.)).sum()
    loss.backward()
    for name in w.__dataclass_fields__:
        grad = getattr(w, name).grad
        assert grad is not None and grad.abs().sum() > 0, name


@pytest.mark.parametrize("field,value,match", [
    ("scales", 0.0, "scales"), ("scales", -1.0, "scales"), ("sigma_t", 0.0, "sigma_t"),
    ("means", float("nan"), "means"), ("logits", float("inf"), "logits"), ("opacity", 1.5, "opacity"),
    ("quats", 0.0, "quats"),
])
def test_invalid_values_raise_naming_the_field(field, value, match):
    w = make_world()
    bad = getattr(w, field).clone()
    bad[0, 1] = value
    with pytest.raises(ValueError, match=match):
        replaced(w, **{field: bad})


def test_shape_mismatch_raises_a_sentence():
    w = make_world()
    with pytest.raises(ValueError, match=r"GaussianWorld\.scales must have shape \[B, Q, 3\]"):
        replaced(w, scales=w.scales[:, :3])
    with pytest.raises(ValueError, match="query times"):
        w.slice_at(torch.zeros(3))


def test_empty_world_slices():
    w = make_world(q=0)
    s = w.slice_at(1.0)
    assert isinstance(s, SlicedGaussians)
    assert s.means.shape == (2, 1, 0, 3) and s.opacity.shape == (2, 1, 0)


def test_save_load_roundtrip_and_detach(tmp_path):
    w = make_world(dtype=torch.float32)
    w.means.requires_grad_(True)
    path = tmp_path / "world.pt"
    w.save(path)
    loaded = GaussianWorld.load(path)
    for name in w.__dataclass_fields__:
        assert_close(getattr(loaded, name), getattr(w, name).detach())
    assert not w.detach().means.requires_grad
    assert w.to("cpu", dtype=F64).means.dtype == F64
    with pytest.raises(ValueError, match="GaussianWorld"):
        FullGaussianWorld.load(path)


def one_primitive(mu_s, mu_t, vel_ego, vel_dyn, alpha) -> GaussianWorld:
    t = lambda v: torch.tensor(v, dtype=F64)  # noqa: E731
    return GaussianWorld(means=t(mu_s)[None, None], t_anchor=t(mu_t)[None], vel_ego=t(vel_ego)[None, None],
                         vel_dyn=t(vel_dyn)[None, None], alpha=t(alpha)[None], scales=t([1.0, 1.0, 1.0])[None, None],
                         quats=t([1.0, 0, 0, 0])[None, None], sigma_t=t([1.0])[None], opacity=t([0.5])[None],
                         logits=torch.zeros(1, 1, 18, dtype=F64))


def test_slice_in_observation_frame_hand_computed():
    # A parked box 10 m ahead, anchored at μ_t = 1 s, while the ego drives at 5 m/s (v_ego = -5 x̂): at μ_t it
    # is at x = 5 in the ego frame of that time, so at the observation (t = 0) it was at x = 10, and there
    # it stays in the observation frame at every t; in the ego frame at t = 3 s it is at x = -5.
    parked = one_primitive([5.0, 2.0, 0.5], [1.0], [-5.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0])
    at_obs = parked.slice_at(torch.tensor([[0.0, 1.0, 3.0]], dtype=F64), frame_time=0.0)
    assert_close(at_obs.means[0, :, 0], torch.tensor([[10.0, 2.0, 0.5]] * 3, dtype=F64))
    assert_close(parked.slice_at(3.0).means[0, 0, 0], torch.tensor([-5.0, 2.0, 0.5], dtype=F64))
    # A car: μ_s = (4, 0, 0) at μ_t = 0.5 s, vel_ego = (-5, 0, 0), vel_dyn = (8, 1, 0), α = 0.75 -> its own motion
    # α v_dyn = (6, 0.75, 0). In the observation frame at t: μ_s + v (0 - μ_t) + α v_dyn t with v = (1, 0.75, 0):
    # t = 0: (3.5, -0.375, 0); t = 2: (15.5, 1.125, 0). In the ego frame at t = 2: μ_s + v·1.5 = (5.5, 1.125, 0).
    car = one_primitive([4.0, 0.0, 0.0], [0.5], [-5.0, 0.0, 0.0], [8.0, 1.0, 0.0], [0.75])
    obs = car.slice_at(torch.tensor([[0.0, 2.0]], dtype=F64), frame_time=0.0).means[0, :, 0]
    assert_close(obs, torch.tensor([[3.5, -0.375, 0.0], [15.5, 1.125, 0.0]], dtype=F64))
    assert_close(car.slice_at(2.0).means[0, 0, 0], torch.tensor([5.5, 1.125, 0.0], dtype=F64))
    # frame_time = t is the default form; opacity and covariance do not depend on the frame
    w = make_world()
    times = torch.tensor([[0.0, 1.0, 3.0], [0.5, 0.5, 2.0]], dtype=F64)
    same = w.slice_at(1.0, frame_time=1.0)
    assert_close(same.means, w.slice_at(1.0).means)
    a, b = w.slice_at(times, frame_time=0.0), w.slice_at(times)
    assert_close(a.opacity, b.opacity)
    assert_close(a.covariances, b.covariances)
    # the difference between the two frames is the ego-induced displacement over t (the static world's motion)
    assert_close(b.means - a.means, w.vel_ego[:, None] * times[..., None, None])
    with pytest.raises(ValueError, match="frame_time must be finite"):
        w.slice_at(1.0, frame_time=float("nan"))
