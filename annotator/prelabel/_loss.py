"""Training losses: weighted cross-entropy, Lovasz-softmax, the per-class Gaussian NLL."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F


def class_weights(counts: npt.ArrayLike, ignore: tuple[int, ...] = (0,)) -> npt.NDArray[np.float32]:
    """Inverse square-root frequency per class (C,), 0 for ignored and absent classes, mean 1 over the rest."""
    counts = np.asarray(counts, np.float64)
    freq = counts / max(counts.sum(), 1.0)
    w = np.where(counts > 0, 1.0 / np.sqrt(np.maximum(freq, 1e-12)), 0.0)
    w[list(ignore)] = 0.0
    present = w > 0
    if present.any():
        w[present] /= w[present].mean()
    return w.astype(np.float32)


def _lovasz_grad(gt_sorted: torch.Tensor) -> torch.Tensor:
    """Gradient of the Lovasz extension of the Jaccard loss w.r.t. errors sorted along each
    row (Berman et al.); (K, P) ground truth of K classes at once."""
    gts = gt_sorted.sum(1, keepdim=True)
    intersection = gts - gt_sorted.cumsum(1)
    union = gts + (1 - gt_sorted).cumsum(1)
    jaccard = 1.0 - intersection / union
    return torch.cat((jaccard[:, :1], jaccard[:, 1:] - jaccard[:, :-1]), 1)


def lovasz_softmax(probs: torch.Tensor, labels: torch.Tensor, ignore: int = 0) -> torch.Tensor:
    """Lovasz-softmax loss over the classes present, pixels labelled ``ignore`` left out.

    Args:
        probs: (B, C, H, W) class probabilities. labels: (B, H, W) int64 training ids.
    """
    c = probs.shape[1]
    p = probs.permute(1, 0, 2, 3).reshape(c, -1)
    y = labels.reshape(-1)
    keep = y != ignore
    p, y = p[:, keep], y[keep]
    if y.numel() == 0:
        return probs.sum() * 0.0
    present = torch.unique(y)
    fg = (y[None, :] == present[:, None]).to(p.dtype)  # (K, P)
    errors = (fg - p[present]).abs()
    errors_sorted, perm = torch.sort(errors, dim=1, descending=True)  # every class in one sort
    grad = _lovasz_grad(torch.gather(fg, 1, perm))
    return (errors_sorted * grad).sum(1).mean()


def segmentation_loss(logits: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Weighted cross-entropy (class 0 ignored) + Lovasz-softmax, as SalsaNext trains."""
    ce = F.cross_entropy(logits, labels, weight=weights, ignore_index=0) if (labels > 0).any() else logits.sum() * 0.0
    return ce + lovasz_softmax(F.softmax(logits, dim=1), labels)


def class_gaussian_nll(pred: torch.Tensor, labels: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Per-class Gaussian negative log likelihood of predicted reflectivity.

    Each class's (normalised) reflectivity is a Gaussian N(mean[c], std[c]^2) measured on the
    training data; a pixel of class c scores -log N(pred; mean[c], std[c]^2). Averaged per class,
    then over the classes present, so small classes count as much as ground.

    Args:
        pred: (B, 1, H, W). labels: (B, H, W) training ids (0 ignored). mean, std: (C,).
    """
    y = labels.reshape(-1)
    x = pred.reshape(-1)
    keep = y > 0
    y, x = y[keep], x[keep]
    if y.numel() == 0:
        return pred.sum() * 0.0
    s = std[y]
    nll = 0.5 * ((x - mean[y]) / s) ** 2 + torch.log(s)
    c = mean.shape[0]
    per_class = torch.zeros(c, dtype=nll.dtype, device=nll.device).index_add_(0, y, nll)
    n = torch.bincount(y, minlength=c).to(nll.dtype)
    present = n > 0
    return (per_class[present] / n[present]).mean()
