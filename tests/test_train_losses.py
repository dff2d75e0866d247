"""Lovasz-softmax against hand-computed values and a set-based brute force."""

from __future__ import annotations

import pytest
import torch

from worldmodel.train.losses import (
    descending_order,
    lovasz_softmax,
    tokenizer_loss,
    worldmodel_loss,
)


def jaccard_loss_of_set(fg: list[int], mispredicted: set[int]) -> float:
    """Delta(M) = 1 - |fg minus M| / |fg union M| from explicit sets (independent of cumsums)."""
    fg_set = {i for i, f in enumerate(fg) if f}
    union = fg_set | mispredicted
    if not union:
        return 0.0
    return 1.0 - len(fg_set - mispredicted) / len(union)


def lovasz_extension_brute(errors: list[float], fg: list[int]) -> float:
    """Lovasz extension of Delta at ``errors``: sum_i e_(i) [Delta(S_i) - Delta(S_{i-1})]."""
    order = sorted(range(len(errors)), key=lambda i: -errors[i])
    total, prev, chosen = 0.0, 0.0, set()
    for i in order:
        chosen.add(i)
        cur = jaccard_loss_of_set(fg, chosen)
        total += errors[i] * (cur - prev)
        prev = cur
    return total


def test_lovasz_hand_computed_binary():
    # Class 1 present on voxels 0 and 2; p(class 1) = 0.8, 0.3, 0.4 -> errors 0.2, 0.3, 0.6.
    # Sorted: voxel 2 (fg, Delta 1/2), voxel 1 (bg, Delta 2/3), voxel 0 (fg, Delta 1).
    # Class 1: 0.6 * 1/2 + 0.3 * 1/6 + 0.2 * 1/3 = 5/12.
    # Class 0 (voxel 1): p0 = 0.2, 0.7, 0.6 -> errors 0.2, 0.3, 0.6; sorted voxel 2 (bg,
    # Delta 1/2), voxel 1 (fg, Delta 1), voxel 0 (bg, Delta 1): 0.6/2 + 0.3/2 + 0 = 0.45.
    p1 = torch.tensor([0.8, 0.3, 0.4])
    probs = torch.stack([1 - p1, p1])[None]  # (B=1, C=2, P=3)
    labels = torch.tensor([[1, 0, 1]])
    loss = lovasz_softmax(probs, labels)
    assert loss.item() == pytest.approx((5 / 12 + 0.45) / 2, abs=1e-6)


def test_lovasz_perfect_and_worst():
    labels = torch.tensor([[0, 1, 2, 1]])
    onehot = torch.nn.functional.one_hot(labels, 3).permute(0, 2, 1).float()
    assert lovasz_softmax(onehot, labels).item() == pytest.approx(0.0, abs=1e-7)
    wrong = torch.nn.functional.one_hot((labels + 1) % 3, 3).permute(0, 2, 1).float()
    assert lovasz_softmax(wrong, labels).item() == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lovasz_matches_set_brute_force(seed):
    gen = torch.Generator().manual_seed(seed)
    logits = torch.randn(2, 4, 5, generator=gen)  # (B, C, P)
    labels = torch.randint(0, 4, (2, 5), generator=gen)
    probs = logits.softmax(dim=1)
    flat_p = probs.permute(0, 2, 1).reshape(-1, 4)
    flat_l = labels.reshape(-1).tolist()
    per_class = []
    for c in range(4):
        fg = [int(label == c) for label in flat_l]
        if not any(fg):
            continue
        errors = [abs(f - float(p)) for f, p in zip(fg, flat_p[:, c].tolist(), strict=True)]
        per_class.append(lovasz_extension_brute(errors, fg))
    expected = sum(per_class) / len(per_class)
    assert lovasz_softmax(probs, labels).item() == pytest.approx(expected, abs=1e-6)


def test_descending_order_sorts_rows_like_torch():
    gen = torch.Generator().manual_seed(0)
    values = torch.rand(3, 200, generator=gen)  # distinct almost surely
    expected = torch.sort(values, dim=1, descending=True).indices
    assert torch.equal(descending_order(values), expected)
    ties = torch.tensor([[0.5, 0.9, 0.5, 0.1, 0.9]])
    order = descending_order(ties)
    assert order.dtype == torch.long
    assert sorted(order[0].tolist()) == list(range(5))
    picked = ties[0, order[0]]
    assert torch.all(picked[:-1] >= picked[1:])


def test_lovasz_with_tied_errors_matches_brute_force():
    # Quantised probabilities make many equal errors: whatever order the sort gives
    # them, a block of equal errors contributes the same amount.
    gen = torch.Generator().manual_seed(5)
    probs = (torch.rand(1, 2, 12, generator=gen) * 4).round() / 4
    probs = torch.cat([probs[:, :1], 1 - probs[:, :1]], dim=1)  # (B=1, C=2, P=12)
    labels = torch.randint(0, 2, (1, 12), generator=gen)
    per_class = []
    for c in range(2):
        fg = [int(v == c) for v in labels[0].tolist()]
        errors = [abs(f - p) for f, p in zip(fg, probs[0, c].tolist(), strict=True)]
        per_class.append(lovasz_extension_brute(errors, fg))
    expected = sum(per_class) / 2
    assert lovasz_softmax(probs, labels).item() == pytest.approx(expected, abs=1e-6)


@pytest.mark.parametrize("layout", ["contiguous", "classes_last"])
def test_tokenizer_loss_voxel_draw_uses_whole_grid_probabilities(layout):
    # The Lovasz voxels' softmax is taken after the draw; it must equal the whole
    # grid's softmax at those voxels, for the decoder's classes-last layout too.
    gen = torch.Generator().manual_seed(1)
    logits = torch.randn(2, 5, 6, 6, 3, generator=gen)
    if layout == "classes_last":
        logits = logits.permute(0, 2, 3, 4, 1).contiguous().permute(0, 4, 1, 2, 3)
    occ = torch.randint(0, 5, (2, 6, 6, 3), generator=gen)
    weights = torch.linspace(0.5, 2.0, 5)
    _, parts = tokenizer_loss(logits, occ, torch.tensor(0.0), 1.0, 1.0, 1.0,
                              lovasz_max_voxels=40,
                              generator=torch.Generator().manual_seed(7),
                              class_weights=weights)
    draw = torch.Generator().manual_seed(7)
    pick = torch.stack([torch.randperm(108, generator=draw)[:40] for _ in range(2)])
    probs = logits.softmax(dim=1).reshape(2, 5, -1)
    expected = lovasz_softmax(torch.gather(probs, 2, pick[:, None, :].expand(-1, 5, -1)),
                              torch.gather(occ.reshape(2, -1), 1, pick))
    assert parts["lovasz"].item() == pytest.approx(expected.item(), abs=1e-6)
    ce = torch.nn.functional.cross_entropy(logits, occ, weight=weights)
    assert parts["ce"].item() == pytest.approx(ce.item(), rel=1e-6)


def test_lovasz_is_tight_on_hard_predictions():
    # For 0/1 errors the extension equals 1 - IoU of each class (averaged over present classes).
    labels = torch.tensor([[0, 0, 1, 1, 2, 2]])
    pred = torch.tensor([[0, 1, 1, 1, 2, 0]])
    probs = torch.nn.functional.one_hot(pred, 3).permute(0, 2, 1).float()
    ious = []
    for c in range(3):
        inter = ((labels == c) & (pred == c)).sum().item()
        union = ((labels == c) | (pred == c)).sum().item()
        ious.append(inter / union)
    expected = sum(1 - i for i in ious) / 3
    assert lovasz_softmax(probs, labels).item() == pytest.approx(expected, abs=1e-6)


def test_lovasz_ignore_and_shape_errors():
    probs = torch.full((1, 2, 3), 0.5)
    labels = torch.tensor([[1, 255, 0]])
    ref = lovasz_softmax(probs[:, :, [0, 2]], labels[:, [0, 2]])
    assert lovasz_softmax(probs, labels, ignore_index=255).item() == pytest.approx(ref.item())
    with pytest.raises(ValueError, match="must agree"):
        lovasz_softmax(probs, labels[:, :2])


def test_lovasz_gradient_flows():
    logits = torch.randn(1, 3, 2, 2, requires_grad=True)
    labels = torch.tensor([[[0, 1], [2, 1]]])
    lovasz_softmax(logits.softmax(1), labels).backward()
    assert logits.grad is not None and torch.isfinite(logits.grad).all()
    assert logits.grad.abs().sum() > 0


def test_tokenizer_loss_weights_combine():
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(1, 3, 4, 4, 2, generator=gen)
    occ = torch.randint(0, 3, (1, 4, 4, 2), generator=gen)
    vq = torch.tensor(0.25)
    total, parts = tokenizer_loss(logits, occ, vq, ce_weight=10.0, lovasz_weight=1.0,
                                  vq_weight=2.0)
    ce = torch.nn.functional.cross_entropy(logits, occ)
    assert parts["ce"].item() == pytest.approx(ce.item(), rel=1e-6)
    expected = 10 * ce + parts["lovasz"] + 2 * 0.25
    assert total.item() == pytest.approx(expected.item(), rel=1e-6)


def test_worldmodel_loss_modes():
    code_logits = torch.zeros(1, 2, 1, 1, 4)
    code_logits[0, 0, 0, 0, 1] = 10.0  # right for frame 1, wrong for frame 2
    target_codes = torch.tensor([1, 2]).view(1, 2, 1, 1)
    disp = torch.tensor([[[[0.0, 1.0], [3.0, 4.0], [0.0, 0.0]]] * 2])  # (1, 2, 3, 2)
    target = torch.zeros(1, 2, 2)
    cmd = torch.tensor([[[0.0, 1.0, 0.0]] * 2])
    _, all_parts = worldmodel_loss(code_logits, target_codes, disp, target, cmd, 1.0, 0.1,
                                   disp_all_modes=True)
    _, one_parts = worldmodel_loss(code_logits, target_codes, disp, target, cmd, 1.0, 0.1,
                                   disp_all_modes=False)
    assert all_parts["disp_l2"].item() == pytest.approx(6.0)  # 1 + 5 + 0
    assert one_parts["disp_l2"].item() == pytest.approx(5.0)  # the commanded (left) mode
    assert all_parts["code_acc"].item() == pytest.approx(0.5)


def test_enet_class_weights_and_weighted_ce():
    from worldmodel.train.losses import enet_class_weights

    counts = torch.tensor([98.0, 2.0, 0.0])  # frequencies 0.98, 0.02, 0
    w = enet_class_weights(counts)
    expected = [1 / torch.log(torch.tensor(1.02 + f)).item() for f in (0.98, 0.02, 0.0)]
    assert torch.allclose(w, torch.tensor(expected), rtol=1e-6)
    assert w[1] > w[0]  # the rare class weighs more
    gen = torch.Generator().manual_seed(1)
    logits = torch.randn(1, 3, 2, 2, 1, generator=gen)
    occ = torch.tensor([[[[0], [1]], [[0], [2]]]])
    _, parts = tokenizer_loss(logits, occ, torch.tensor(0.0), 1.0, 0.0, 0.0, class_weights=w)
    nll = -logits.log_softmax(1).gather(1, occ[:, None]).squeeze(1)  # (1, 2, 2, 1)
    wv = w[occ]
    assert parts["ce"].item() == pytest.approx(((nll * wv).sum() / wv.sum()).item(), rel=1e-6)


def test_worldmodel_loss_smooth_displacement():
    """The pseudo-Huber displacement term: 0 at 0, ~|e|^2 / 2s below s, ~|e| - s beyond."""
    code_logits = torch.zeros(1, 1, 1, 1, 2)
    target_codes = torch.zeros(1, 1, 1, 1, dtype=torch.long)
    cmd = torch.tensor([[[0.0, 0.0, 1.0]]])
    target = torch.zeros(1, 1, 2)
    for e, want in ((0.0, 0.0), (0.01, 0.01**2 / 1.0), (30.0, 30.0 - 0.5)):
        modes = torch.tensor([[[[0.0, 0.0], [0.0, 0.0], [0.0, e]]]], requires_grad=True)
        _, parts = worldmodel_loss(code_logits, target_codes, modes, target, cmd, 1.0, 1.0,
                                   disp_all_modes=False, disp_smooth=0.5)
        assert parts["disp_l2"].item() == pytest.approx(want, rel=1e-3, abs=1e-9)
    modes = torch.zeros(1, 1, 3, 2, requires_grad=True)
    total, _ = worldmodel_loss(code_logits, target_codes, modes, target, cmd, 1.0, 1.0,
                               disp_all_modes=False, disp_smooth=0.5)
    total.backward()
    assert torch.isfinite(modes.grad).all() and modes.grad.abs().max() == 0.0  # smooth at 0
