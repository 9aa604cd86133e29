"""Losses: hand cases, the Lovász fast path against the level-set reference, gradients."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from gem_core.classes import FREE, NUM_CLASSES
from gem_core.config import TrainConfig
from gem_core.losses import (
    coarsen_labels,
    gem_loss,
    jaccard_loss_of_set,
    lovasz_softmax,
    lovasz_softmax_reference,
    occupancy_cross_entropy,
    planning_mse,
)


def _random_probs(shape, c, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(*shape, c, generator=g, dtype=dtype) * 2
    return logits.softmax(-1)


def test_cross_entropy_hand_case():
    probs = torch.tensor([[0.5, 0.5], [0.9, 0.1], [0.2, 0.8]], dtype=torch.float64)
    labels = torch.tensor([0, 1, 1])
    expected = -(math.log(0.5) + math.log(0.1) + math.log(0.8)) / 3
    assert occupancy_cross_entropy(probs, labels).item() == pytest.approx(expected)
    mask = torch.tensor([True, False, True])
    assert occupancy_cross_entropy(probs, labels, mask).item() == pytest.approx(-(math.log(0.5) + math.log(0.8)) / 2)
    # eps clamp: a zero probability gives -log(eps), not inf.
    zero = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    assert occupancy_cross_entropy(zero, torch.tensor([1]), eps=1e-6).item() == pytest.approx(-math.log(1e-6))


def test_cross_entropy_empty_mask_is_zero_and_differentiable():
    probs = _random_probs((4,), 3, 0).requires_grad_()
    loss = occupancy_cross_entropy(probs, torch.zeros(4, dtype=torch.long), torch.zeros(4, dtype=torch.bool))
    loss.backward()
    assert loss.item() == 0.0 and probs.grad is not None


def test_jaccard_of_set_hand_values():
    fg = torch.tensor([True, True, False, False])
    assert jaccard_loss_of_set(torch.tensor([False] * 4), fg) == 0.0
    # M = {0}: fg \ M = {1}, fg ∪ M = {0, 1} -> 1 - 1/2.
    assert jaccard_loss_of_set(torch.tensor([True, False, False, False]), fg) == pytest.approx(0.5)
    # M = {2}: fg \ M = {0, 1}, fg ∪ M = {0, 1, 2} -> 1 - 2/3.
    assert jaccard_loss_of_set(torch.tensor([False, False, True, False]), fg) == pytest.approx(1 / 3)


def test_lovasz_known_values():
    # Perfect one-hot predictions: zero loss.
    labels = torch.tensor([0, 1, 2, 1])
    perfect = torch.nn.functional.one_hot(labels, 3).double()
    assert lovasz_softmax(perfect, labels).item() == pytest.approx(0.0)
    # Completely wrong one-hot predictions: every present class loses Δ_J(everything) = 1.
    wrong = torch.nn.functional.one_hot((labels + 1) % 3, 3).double()
    assert lovasz_softmax(wrong, labels).item() == pytest.approx(1.0)
    # Two voxels, two classes, hand-computed. labels [0, 1]; p = [[0.8, 0.2], [0.4, 0.6]].
    # class 0: errors (0.2, 0.4); sorted desc: voxel1 (0.4, fg=0), voxel0 (0.2, fg=1).
    #   Δ({1}) = 1 - 1/2 = 0.5, Δ({1, 0}) = 1 - 0/2 = 1 -> loss = 0.4·0.5 + 0.2·0.5 = 0.3
    # class 1: errors (0.2, 0.4) on voxels (0 fg=0, 1 fg=1); sorted: voxel1 (0.4, fg=1), voxel0 (0.2, fg=0)
    #   Δ({1}) = 1 - 0/1 = 1, Δ({1, 0}) = 1 -> loss = 0.4·1 + 0.2·0 = 0.4
    p = torch.tensor([[0.8, 0.2], [0.4, 0.6]], dtype=torch.float64)
    assert lovasz_softmax(p, torch.tensor([0, 1])).item() == pytest.approx((0.3 + 0.4) / 2)
    assert lovasz_softmax_reference(p, torch.tensor([0, 1])).item() == pytest.approx((0.3 + 0.4) / 2)


def test_lovasz_extension_matches_set_function_on_vertices():
    """On 0/1 error vectors the Lovász extension equals Δ_J itself (brute force over all 2^5 subsets).

    Two classes: the errors |fg − p_c| are the same vector m for both columns, so the loss is the mean
    of Δ_J(M; fg_0) and Δ_J(M; fg_1) with M = {i : m_i = 1}.
    """
    labels = torch.tensor([0, 0, 1, 0, 1])
    fg0, fg1 = labels == 0, labels == 1
    for bits in itertools.product([0, 1], repeat=5):
        m = torch.tensor(bits, dtype=torch.float64)
        p0 = torch.where(fg0, 1 - m, m)
        probs = torch.stack([p0, 1 - p0], -1)
        expected = (jaccard_loss_of_set(m.bool(), fg0) + jaccard_loss_of_set(m.bool(), fg1)) / 2
        assert lovasz_softmax(probs, labels).item() == pytest.approx(expected)
        assert lovasz_softmax_reference(probs, labels).item() == pytest.approx(expected)


@pytest.mark.parametrize("shape,c,seed", [((7,), 3, 0), ((3, 4), 5, 1), ((2, 3, 3), 4, 2), ((11,), 18, 3)])
def test_lovasz_fast_matches_reference_values_and_gradients(shape, c, seed):
    probs = _random_probs(shape, c, seed).requires_grad_()
    g = torch.Generator().manual_seed(seed + 100)
    labels = torch.randint(0, c, shape, generator=g)
    mask = torch.rand(shape, generator=g) > 0.2
    for m in (None, mask):
        for classes in ("present", "all"):
            fast = lovasz_softmax(probs, labels, m, classes)
            ref = lovasz_softmax_reference(probs, labels, m, classes)
            torch.testing.assert_close(fast, ref)
            (g_fast,) = torch.autograd.grad(fast, probs)
            (g_ref,) = torch.autograd.grad(ref, probs)
            torch.testing.assert_close(g_fast, g_ref)


def test_lovasz_gradcheck():
    probs = _random_probs((6,), 4, 5).requires_grad_()
    labels = torch.tensor([0, 1, 1, 3, 2, 0])
    assert torch.autograd.gradcheck(lambda p: lovasz_softmax(p, labels), (probs,), eps=1e-7, atol=1e-5)
    assert torch.autograd.gradcheck(lambda p: occupancy_cross_entropy(p, labels), (probs,), eps=1e-7, atol=1e-5)


def test_lovasz_ignores_masked_voxels():
    probs = _random_probs((5,), 3, 9)
    labels = torch.tensor([0, 1, 2, 2, 1])
    mask = torch.tensor([True, True, False, True, False])
    torch.testing.assert_close(lovasz_softmax(probs, labels, mask), lovasz_softmax(probs[mask], labels[mask]))
    assert lovasz_softmax(probs, labels, torch.zeros(5, dtype=torch.bool)).item() == 0.0


def test_lovasz_on_a_voxel_subset_estimates_the_whole():
    """``max_voxels``: the loss of a uniform random subset, close to the full loss on a large grid; a bound at or
    above the supervised count changes nothing; the subset's gradient reaches only its voxels."""
    gen = torch.Generator().manual_seed(3)
    labels = torch.randint(0, 4, (60_000,), generator=gen)
    probs = torch.softmax(torch.randn(60_000, 4, generator=gen) + 2.0 * torch.nn.functional.one_hot(labels, 4), -1)
    mask = torch.rand(60_000, generator=gen) > 0.2
    full = lovasz_softmax(probs, labels, mask)
    torch.testing.assert_close(lovasz_softmax(probs, labels, mask, max_voxels=int(mask.sum())), full)
    torch.manual_seed(0)
    estimates = torch.stack([lovasz_softmax(probs, labels, mask, max_voxels=6_000) for _ in range(8)])
    assert (estimates - full).abs().max() < 0.02, (estimates, full)
    leaf = probs.clone().requires_grad_(True)
    lovasz_softmax(leaf, labels, mask, max_voxels=1_000).backward()
    touched = (leaf.grad.abs().sum(-1) > 0)
    assert 0 < touched.sum() <= 1_000 and not touched[~mask].any()
    with pytest.raises(ValueError, match="max_voxels"):
        lovasz_softmax(probs, labels, mask, max_voxels=-1)
    with pytest.raises(ValueError, match="lovasz_max_voxels"):
        TrainConfig(lovasz_max_voxels=-1)


def test_planning_mse_and_total_weights():
    pred = torch.tensor([[[1.0, 0.0], [2.0, 1.0]]])
    gt = torch.tensor([[[1.0, 1.0, 0.3], [2.0, 3.0, 0.1]]])
    assert planning_mse(pred, gt).item() == pytest.approx((0 + 1 + 0 + 4) / 4)
    probs = _random_probs((1, 2, 2, 2, 2), NUM_CLASSES, 4, torch.float32)
    labels = torch.randint(0, NUM_CLASSES, (1, 2, 2, 2, 2), generator=torch.Generator().manual_seed(0))
    mask = torch.ones_like(labels, dtype=torch.bool)
    mask[0, 0, 0] = False
    cfg = TrainConfig()
    terms = gem_loss(probs, labels, mask, pred, gt, cfg)
    expected = 6.0 * terms.ce + 1.0 * terms.lovasz + 1.0 * terms.plan
    torch.testing.assert_close(terms.total, expected)
    torch.testing.assert_close(terms.ce, occupancy_cross_entropy(probs, labels, mask))
    unmasked = gem_loss(probs, labels, mask, pred, gt, TrainConfig(use_camera_mask=False))
    torch.testing.assert_close(unmasked.ce, occupancy_cross_entropy(probs, labels))


def test_shape_errors_are_clear():
    with pytest.raises(ValueError, match="disagree"):
        occupancy_cross_entropy(torch.rand(3, 4), torch.zeros(2, dtype=torch.long))
    with pytest.raises(ValueError, match="mask"):
        lovasz_softmax(torch.rand(3, 4), torch.zeros(3, dtype=torch.long), torch.ones(2, dtype=torch.bool))
    with pytest.raises(ValueError, match="waypoints"):
        planning_mse(torch.rand(1, 6, 3), torch.rand(1, 6, 3))


def test_coarsen_labels():
    labels = torch.full((4, 4, 2), FREE)
    labels[0, 0, 0] = 4
    labels[1, 1, 1] = 4
    labels[0, 1, 0] = 11
    labels[3, 3, 1] = 16
    mask = torch.zeros(4, 4, 2, dtype=torch.bool)
    mask[2, 2, 0] = True
    coarse, cmask = coarsen_labels(labels, mask, 2)
    assert coarse.shape == (2, 2, 1)
    assert coarse[0, 0, 0] == 4            # two cars beat one driveable surface, free ignored
    assert coarse[1, 1, 0] == 16
    assert coarse[0, 1, 0] == FREE and coarse[1, 0, 0] == FREE
    assert cmask.tolist() == [[[False], [False]], [[False], [True]]]
    with pytest.raises(ValueError, match="divisible"):
        coarsen_labels(torch.zeros(3, 4, 2, dtype=torch.long), None, 2)


def test_coarsen_labels_keeps_every_block_in_place():
    """Each coarse voxel summarises exactly its own f³ fine voxels (checked against a loop)."""
    from gem_core.losses import coarsen_labels

    g = torch.Generator().manual_seed(0)
    labels = torch.full((2, 8, 6, 4), 17, dtype=torch.long)
    occupied = torch.rand(labels.shape, generator=g) < 0.3
    labels[occupied] = torch.randint(0, 17, (int(occupied.sum()),), generator=g)
    mask = torch.rand(labels.shape, generator=g) < 0.2
    coarse, cmask = coarsen_labels(labels, mask, 2)
    assert coarse.shape == (2, 4, 3, 2)
    for b in range(2):
        for i in range(4):
            for j in range(3):
                for k in range(2):
                    block = labels[b, 2 * i:2 * i + 2, 2 * j:2 * j + 2, 2 * k:2 * k + 2].reshape(-1)
                    occ = block[block != 17]
                    want = 17 if occ.numel() == 0 else int(torch.bincount(occ, minlength=17).argmax())
                    assert int(coarse[b, i, j, k]) == want
                    assert bool(cmask[b, i, j, k]) == bool(mask[b, 2 * i:2 * i + 2, 2 * j:2 * j + 2, 2 * k:2 * k + 2].any())
    # a ground layer at fine z index 2 lands in coarse z index 1
    ground = torch.full((4, 4, 16), 17, dtype=torch.long)
    ground[:, :, 2] = 11
    c, _ = coarsen_labels(ground, None, 2)
    assert (c[:, :, 1] == 11).all() and (c[:, :, [0, 2, 3, 4, 5, 6, 7]] == 17).all()


def test_weighted_cross_entropy_matches_torch_and_reduces_to_the_mean():
    """class_weights: the weighted mean of torch's cross_entropy(weight=...); uniform weights = the plain mean."""
    g = torch.Generator().manual_seed(3)
    logits = torch.randn(2, 3, 4, 18, generator=g, dtype=torch.float64)
    probs = logits.softmax(-1)
    labels = torch.randint(0, 18, (2, 3, 4), generator=g)
    mask = torch.rand(2, 3, 4, generator=g) > 0.3
    w = torch.rand(18, generator=g, dtype=torch.float64) + 0.5
    got = occupancy_cross_entropy(probs, labels, mask, class_weights=w)
    ref = torch.nn.functional.cross_entropy(probs.log()[mask], labels[mask], weight=w)
    assert torch.allclose(got, ref, atol=1e-10)
    plain = occupancy_cross_entropy(probs, labels, mask)
    assert torch.allclose(occupancy_cross_entropy(probs, labels, mask, class_weights=torch.full((18,), 3.0,
                                                  dtype=torch.float64)), plain, atol=1e-12)
    with pytest.raises(ValueError, match="class_weights"):
        occupancy_cross_entropy(probs, labels, mask, class_weights=w[:5])


def test_train_config_rejects_bad_class_weights():
    from gem_core.config import TrainConfig

    assert TrainConfig(class_weights=tuple([1.0] * 18)).class_weights == tuple([1.0] * 18)
    for bad in ((1.0, 2.0), tuple([1.0] * 17 + [0.0])):
        with pytest.raises(ValueError, match="class_weights"):
            TrainConfig(class_weights=bad)
