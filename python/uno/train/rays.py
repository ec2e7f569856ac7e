"""Ray geometry shared by pseudo-labelling and the held-out evaluation."""

import torch


def clip_rays_to_roi(origins: torch.Tensor, points: torch.Tensor, pos_mask: torch.Tensor, roi):
    """Ends rays that leave the BEV region ``roi`` = ((x_lo, x_hi), (y_lo, y_hi)) where they leave it.

    A return beyond the ROI still proves the ray free up to the ROI's edge, so the clipped ray keeps
    its negatives there; it loses its positive (the return is not in the ROI). Without this, rays to
    far returns, picked in proportion to their length, would spend most negatives outside a small ROI.
    Origins must lie inside the ROI. Returns (points [R, 3], pos_mask [R]).
    """
    lo = torch.tensor([roi[0][0], roi[1][0]], dtype=points.dtype, device=points.device)
    hi = torch.tensor([roi[0][1], roi[1][1]], dtype=points.dtype, device=points.device)
    d = points[:, :2] - origins[:, :2]
    bound = torch.where(d > 0, hi, lo)
    # Fraction of the ray at which it crosses each slab's far side (inf when parallel to it).
    u = torch.where(d != 0, (bound - origins[:, :2]) / d, torch.full_like(d, float("inf")))
    u_exit = u.amin(dim=1).clamp(max=1.0)
    clipped = origins + u_exit[:, None] * (points - origins)
    return clipped, pos_mask & (u_exit >= 1.0)
