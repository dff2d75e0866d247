"""Training losses: Lovasz-softmax, the tokenizer objective and the world-model objective.

The Lovasz-softmax loss (Berman, Rannen Triki, Blaschko, CVPR 2018) is the
Lovasz extension of the Jaccard loss ``1 - IoU`` of each class, evaluated at the
vector of per-voxel errors ``|1[label == c] - p_c|``; it is a tight convex
surrogate of ``1 - IoU`` (equal to it when the errors are 0 / 1).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def lovasz_jaccard_grad(fg_sorted: torch.Tensor) -> torch.Tensor:
    """Increments of the Jaccard loss along a sorted error order.

    Args:
        fg_sorted: (C, P) float 0/1, foreground indicator of each class, its voxels
            sorted by decreasing error.

    Returns:
        (C, P): ``g[:, i] = Delta(S_i) - Delta(S_{i-1})`` where ``S_i`` is the set of
        the ``i + 1`` largest-error voxels counted as mispredicted and
        ``Delta(S) = 1 - |fg minus S| / |fg union S|``.
    """
    num_fg = fg_sorted.sum(dim=1, keepdim=True)  # (C, 1)
    intersection = num_fg - fg_sorted.cumsum(dim=1)  # |fg \ S_i|
    union = num_fg + (1.0 - fg_sorted).cumsum(dim=1)  # |fg U S_i|
    jaccard = 1.0 - intersection / union.clamp_min(1.0)  # Delta(S_i), (C, P)
    return torch.cat([jaccard[:, :1], jaccard[:, 1:] - jaccard[:, :-1]], dim=1)


def descending_order(values: torch.Tensor) -> torch.Tensor:
    """(C, P) -> (C, P) int64 indices sorting each row by decreasing value.

    On the CPU numpy's vectorised argsort is about 3x faster than ``torch.sort``
    (one 12 x 32,768 tokenizer-step sort: 10 ms against 30 ms); the order of equal
    values may differ between the two, which leaves the Lovasz loss unchanged (a
    block of equal errors contributes ``error x`` the block's summed increments).
    """
    if values.device.type != "cpu":
        return torch.argsort(values, dim=1, descending=True)
    flipped = np.negative(values.float().numpy())
    return torch.from_numpy(np.argsort(flipped, axis=1)).long()


def lovasz_softmax(
    probs: torch.Tensor,
    labels: torch.Tensor,
    only_present: bool = True,
    ignore_index: int | None = None,
) -> torch.Tensor:
    """Lovasz-softmax loss over all voxels of the batch together.

    Args:
        probs: (B, C, ...) class probabilities (softmax over dim 1).
        labels: (B, ...) int class ids in [0, C).
        only_present: average over the classes present in ``labels`` only
            (the usual choice); otherwise over all C classes.
        ignore_index: voxels with this label are left out.

    Returns:
        Scalar loss in [0, 1]; 0 when the batch holds no (non-ignored) voxel.
    """
    if probs.dim() < 2 or labels.shape != probs.shape[:1] + probs.shape[2:]:
        raise ValueError(
            f"lovasz_softmax: probs (B, C, ...) and labels (B, ...) must agree, "
            f"got {tuple(probs.shape)} and {tuple(labels.shape)}"
        )
    num_classes = probs.shape[1]
    probs_flat = probs.movedim(1, -1).reshape(-1, num_classes)  # (P, C)
    labels_flat = labels.reshape(-1)  # (P,)
    if ignore_index is not None:
        keep = labels_flat != ignore_index
        probs_flat, labels_flat = probs_flat[keep], labels_flat[keep]
    if labels_flat.numel() == 0:
        return probs.sum() * 0.0
    classes = torch.arange(num_classes, device=labels_flat.device)
    fg = (labels_flat[None, :] == classes[:, None]).to(probs_flat.dtype)  # (C, P)
    if only_present:
        present = fg.sum(dim=1) > 0
        fg = fg[present]
        class_probs = probs_flat.t()[present]  # (C', P)
    else:
        class_probs = probs_flat.t()
    errors = (fg - class_probs).abs()  # (C', P)
    order = descending_order(errors.detach())  # (C', P) int64
    errors_sorted = torch.gather(errors, 1, order)
    fg_sorted = torch.gather(fg, 1, order)
    per_class = (errors_sorted * lovasz_jaccard_grad(fg_sorted)).sum(dim=1)  # (C',)
    return per_class.mean()


def tokenizer_loss(
    logits: torch.Tensor,
    occ: torch.Tensor,
    vq_loss: torch.Tensor,
    ce_weight: float,
    lovasz_weight: float,
    vq_weight: float,
    lovasz_max_voxels: int = 0,
    generator: torch.Generator | None = None,
    class_weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Stage-1 objective: ``ce_weight * CE + lovasz_weight * Lovasz + vq_weight * VQ``.

    Args:
        logits: (B, C, X, Y, Z) class logits of the reconstruction.
        occ: (B, X, Y, Z) int64 class ids (the input frame).
        vq_loss: scalar codebook + commitment loss from the quantizer.
        lovasz_max_voxels: when > 0, the Lovasz term uses this many voxels per
            sample drawn without replacement (``generator`` makes it reproducible);
            the cross-entropy always uses every voxel.
        class_weights: (C,) cross-entropy weight per class (None = uniform); the
            weighted mean divides by the summed weights of the voxels, as torch does.

    Returns:
        (total loss, detached parts ``{"ce", "lovasz", "vq"}``).
    """
    batch, num_classes = logits.shape[:2]
    # classes last: a view of the decoder's (B, X, Y, Z, C) output, so neither the
    # cross-entropy nor the voxel draw copies the whole (B, C, X, Y, Z) tensor
    logits_flat = logits.float().movedim(1, -1).reshape(batch, -1, num_classes)  # (B, P, C)
    occ_flat = occ.reshape(batch, -1)  # (B, P)
    ce = F.cross_entropy(logits_flat.reshape(-1, num_classes), occ_flat.reshape(-1),
                         weight=class_weights)
    if lovasz_max_voxels > 0 and lovasz_max_voxels < occ_flat.shape[1]:
        pick = torch.stack([
            torch.randperm(occ_flat.shape[1], generator=generator)[:lovasz_max_voxels]
            for _ in range(batch)
        ]).to(occ.device)  # (B, P')
        logits_flat = torch.gather(logits_flat, 1, pick[:, :, None].expand(-1, -1, num_classes))
        occ_flat = torch.gather(occ_flat, 1, pick)
    # softmax of the Lovasz voxels only (the same probabilities as over the whole grid)
    lovasz = lovasz_softmax(logits_flat.softmax(dim=-1).movedim(-1, 1), occ_flat)
    total = ce_weight * ce + lovasz_weight * lovasz + vq_weight * vq_loss
    parts = {"ce": ce.detach(), "lovasz": lovasz.detach(), "vq": vq_loss.detach()}
    return total, parts


def worldmodel_loss(
    code_logits: torch.Tensor,
    target_codes: torch.Tensor,
    disp_modes: torch.Tensor,
    target_disp: torch.Tensor,
    command: torch.Tensor,
    code_weight: float,
    disp_weight: float,
    disp_all_modes: bool = True,
    disp_mask: torch.Tensor | None = None,
    disp_smooth: float = 0.0,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Stage-2 objective: next-frame code CE + ``disp_weight`` x L2 on the ego displacement.

    Args:
        code_logits: (B, T, H, W, N) logits over the N codebook entries; output t
            predicts the codes of frame t + 1.
        target_codes: (B, T, H, W) int64 codes of frames 1 .. T.
        disp_modes: (B, T, K, 2) decoded ego displacement per mode [m] (lidar frame).
        target_disp: (B, T, 2) ground-truth displacement of frames 1 .. T [m].
        command: (B, T, K) one-hot command selecting the scored mode.
        disp_all_modes: the L2 of every mode to the target (summed over modes), which
            trains the K modes alike; otherwise only the commanded mode's L2, as the
            reference OccWorld's pose loss does (it weights each mode by the command
            one-hot), so each mode learns from the windows of its command.
        disp_mask: (B, T) 1 where the displacement target is valid (default all).
        disp_smooth: [m] when > 0, the L2 norm ``|e|`` becomes the pseudo-Huber
            ``sqrt(|e|^2 + s^2) - s``: quadratic below ``s``, ``|e|`` beyond. The plain
            norm's gradient has unit length however small the error, so on windows the
            ego head's prior already gets right it is noise as large as the signal, and a
            residual head trained on it stays at the prior (it does not learn to read the
            scene: tests/test_train_modes.py).

    Returns:
        (total loss, detached parts ``{"code_ce", "disp_l2", "code_acc"}``).
    """
    num_codes = code_logits.shape[-1]
    code_ce = F.cross_entropy(code_logits.float().reshape(-1, num_codes), target_codes.reshape(-1))
    with torch.no_grad():
        code_acc = (code_logits.argmax(dim=-1) == target_codes).float().mean()
    diff = disp_modes.float() - target_disp[:, :, None, :].float()  # (B, T, K, 2)
    if disp_smooth > 0:
        err = (diff.square().sum(dim=-1) + disp_smooth**2).sqrt() - disp_smooth  # (B, T, K)
    else:
        err = diff.norm(dim=-1)  # (B, T, K)
    if disp_all_modes:
        per_step = err.sum(dim=-1)  # (B, T)
    else:
        per_step = (err * command.float()).sum(dim=-1)  # (B, T)
    if disp_mask is None:
        disp_l2 = per_step.mean()
    else:
        mask = disp_mask.float()
        disp_l2 = (per_step * mask).sum() / mask.sum().clamp_min(1.0)
    total = code_weight * code_ce + disp_weight * disp_l2
    parts = {"code_ce": code_ce.detach(), "disp_l2": disp_l2.detach(), "code_acc": code_acc}
    return total, parts


ENET_C = 1.02  # ENet class-weighting constant: w_c = 1 / ln(ENET_C + frequency_c)


def enet_class_weights(counts: torch.Tensor) -> torch.Tensor:
    """(C,) voxel counts per class -> (C,) weights ``1 / ln(1.02 + f_c)`` (Paszke et al. 2016)."""
    freq = counts.double() / counts.sum().clamp_min(1)
    return (1.0 / torch.log(ENET_C + freq)).float()
