"""UnO's self-supervised objective and the accuracies logged beside it.

Both variants of the paper use the same loss, the mean binary cross-entropy over all queries
(eq. L_world); they differ in how the queries are drawn (``loss.mode`` selects the sampler's
``balanced`` N+ = N- or ``unbalanced`` uniform-along-rays mode).
"""

import torch
import torch.nn.functional as F


def occupancy_bce(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Mean BCE of occupancy ``logits`` [B, Q] against bool ``labels`` [B, Q], computed in float32."""
    if logits.shape != labels.shape:
        raise ValueError(f"occupancy_bce: argument 'labels' must have the shape of 'logits' "
                         f"{tuple(logits.shape)}, got {tuple(labels.shape)}")
    return F.binary_cross_entropy_with_logits(logits.float(), labels.float())


@torch.no_grad()
def class_hits(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """[2, 2] float32 counts, rows (positives, negatives), columns (predicted right, total).

    A positive is predicted right when its logit is > 0, a negative when it is <= 0. Counts rather
    than ratios so that they can be summed over steps and processes before dividing.
    """
    predicted = logits > 0
    labels = labels.bool()
    right = torch.stack([(predicted & labels).sum(), (~predicted & ~labels).sum()])
    total = torch.stack([labels.sum(), (~labels).sum()])
    return torch.stack([right, total], dim=1).float()
