"""Losses of the paper: the CLVO curriculum losses for VO (§3.3) and the Embedding Distance Loss (eq. 1).

Pose vectors are (..., 6): translation in metres, then axis-angle rotation in radians, the
motion T_i_j from camera i to camera j (KITTI convention).
"""

from __future__ import annotations

import torch

from models.errors import ShapeError
from models.geometry import compose_window, pose_to_vec_torch, se3_inverse_torch, vec_to_pose_torch


def _check_vec(x: torch.Tensor, name: str) -> None:
    if x.shape[-1] != 6:
        raise ShapeError(f"{name}: expected (..., 6) pose vectors, got {tuple(x.shape)}")


def relative_pose_loss(pred: torch.Tensor, target: torch.Tensor, rot_weight: float = 100.0) -> torch.Tensor:
    """L_rel: per-pair error of 6-DoF vectors, ``|t - t*|^2 + rot_weight * |w - w*|^2``, averaged.

    Shape: pred, target (..., 6). Rotations are ~100x smaller than translations per frame, so
    the weight keeps both terms of the same order, as in DeepVO/CLVO.
    """
    _check_vec(pred, "relative_pose_loss pred")
    if pred.shape != target.shape:
        raise ShapeError(f"relative_pose_loss: pred {tuple(pred.shape)} vs target {tuple(target.shape)}")
    dt = (pred[..., :3] - target[..., :3]).pow(2).sum(-1)
    dr = (pred[..., 3:] - target[..., 3:]).pow(2).sum(-1)
    return (dt + rot_weight * dr).mean()


def composition_loss(pred: torch.Tensor, target: torch.Tensor, rot_weight: float = 100.0) -> torch.Tensor:
    """L_comp: CLVO's windowed composition loss.

    Shape: pred, target (B, w, 6), w consecutive relative motions. Both are composed over the
    window (T_{0,k} for k = 1..w, differentiably) and the composed poses compared through the
    error pose inv(T*) T, whose translation and rotation vector should vanish.
    """
    _check_vec(pred, "composition_loss pred")
    if pred.dim() != 3 or pred.shape != target.shape:
        raise ShapeError(f"composition_loss: expected two (B, w, 6), got {tuple(pred.shape)}, {tuple(target.shape)}")
    comp_pred = compose_window(vec_to_pose_torch(pred))
    comp_true = compose_window(vec_to_pose_torch(target))
    err = pose_to_vec_torch(se3_inverse_torch(comp_true) @ comp_pred)
    return (err[..., :3].pow(2).sum(-1) + rot_weight * err[..., 3:].pow(2).sum(-1)).mean()


def curriculum_loss(pred: torch.Tensor, target: torch.Tensor, alpha: float, rot_weight: float = 100.0) -> torch.Tensor:
    """alpha * L_rel + (1 - alpha) * L_comp over windows (B, w, 6) (CLVO, the paper's §3.3)."""
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must lie in [0, 1], got {alpha}")
    loss = alpha * relative_pose_loss(pred, target, rot_weight)
    if alpha < 1.0:
        loss = loss + (1.0 - alpha) * composition_loss(pred, target, rot_weight)
    return loss


# --------------------------------------------------------------------------- mapping (§3.1, §3.3.2)


def _check_rows(name: str, *xs: torch.Tensor, width: int | None = None) -> None:
    shape = tuple(xs[0].shape)
    if xs[0].dim() != 2 or (width is not None and shape[1] != width):
        want = f"(B, {width})" if width is not None else "(B, D)"
        raise ShapeError(f"{name}: expected {want}, got {shape}")
    for x in xs[1:]:
        if tuple(x.shape) != shape:
            raise ShapeError(f"{name}: all three must have the same shape, got {shape} and {tuple(x.shape)}")


def edl_valid_mask(
    p_i: torch.Tensor, p_a: torch.Tensor, p_b: torch.Tensor, min_baseline_m: float = 0.1
) -> torch.Tensor:
    """Triplets whose position ratio is defined: both distances to p_b at least ``min_baseline_m``.

    When the car stands still between frames i+a and i+b, |p_a - p_b| is ~0 and the target
    ratio r_p is noise divided by noise; such triplets carry no information and are masked.
    Shape: p_* (B, 3) -> (B,) bool.
    """
    d_ab = (p_a - p_b).norm(dim=-1)
    d_ib = (p_i - p_b).norm(dim=-1)
    return (d_ab >= min_baseline_m) & (d_ib >= min_baseline_m)


def embedding_distance_loss(
    E_i: torch.Tensor,
    E_a: torch.Tensor,
    E_b: torch.Tensor,
    p_i: torch.Tensor,
    p_a: torch.Tensor,
    p_b: torch.Tensor,
    eps: float = 1e-8,
    min_baseline_m: float = 0.1,
) -> torch.Tensor:
    """Embedding Distance Loss, the paper's eq. (1), made into a loss.

    For frames i, i+a, i+b (the paper: a = 2, b = 12) with embeddings E and camera
    positions p::

        r_E^2 = |E_i - E_b|^2 / |E_a - E_b|^2,   r_p^2 = |p_i - p_b|^2 / |p_a - p_b|^2
        EDL   = mean over valid triplets of (r_E^2 - r_p^2)^2

    Eq. (1) as printed is the bare difference r_E^2 - r_p^2. That is unbounded below: an
    optimiser minimises it by collapsing E_i onto E_{i+b} (r_E -> 0) whatever the positions
    say, so it is no loss. Squaring the difference puts the minimum, zero, exactly where the
    embedding ratio equals the position ratio, which is what §3.1 says EDL is for ("distance
    rates instead of direct distances").

    Being a ratio of distances, the loss is invariant to scaling and translating all
    embeddings (and all positions). Squared distances are used directly, so there is no sqrt
    whose gradient blows up at zero; ``eps`` guards the embedding denominator when E_{i+a}
    and E_{i+b} coincide (it is tiny, so scale invariance holds for any sensible scale).
    Triplets with a near-zero position baseline are masked (:func:`edl_valid_mask`); if none
    is valid the result is a zero that still carries the graph.

    Shape:
        - E_i, E_a, E_b: (B, D)
        - p_i, p_a, p_b: (B, 3), metres (ground truth or VO)
        - output: scalar
    """
    _check_rows("embedding_distance_loss E", E_i, E_a, E_b)
    _check_rows("embedding_distance_loss p", p_i, p_a, p_b, width=3)
    if p_i.shape[0] != E_i.shape[0]:
        raise ShapeError(f"embedding_distance_loss: {E_i.shape[0]} embeddings but {p_i.shape[0]} positions")
    p_i, p_a, p_b = (p.to(E_i.dtype) for p in (p_i, p_a, p_b))
    valid = edl_valid_mask(p_i, p_a, p_b, min_baseline_m)
    r_e2 = (E_i - E_b).pow(2).sum(-1) / ((E_a - E_b).pow(2).sum(-1) + eps)
    r_p2 = (p_i - p_b).pow(2).sum(-1) / (p_a - p_b).pow(2).sum(-1).clamp_min(min_baseline_m**2)
    per = (r_e2 - r_p2).pow(2)
    if not bool(valid.any()):
        return (E_i.sum() + E_a.sum() + E_b.sum()) * 0.0
    return per[valid].mean()


def kl_divergence(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, sigma^2) || N(0, I)), summed over latent dimensions, averaged over the batch.

    Shape: mu, logvar (B, D) -> scalar.
    """
    if mu.dim() != 2 or mu.shape != logvar.shape:
        raise ShapeError(f"kl_divergence: expected two (B, D), got {tuple(mu.shape)} and {tuple(logvar.shape)}")
    return 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).sum(-1).mean()


def reconstruction_loss(recon: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean absolute error per pixel and channel.

    L1 rather than MSE: it keeps edges (which is what tells places apart) instead of
    trading them for a blurry mean, and it is less dominated by sky and saturated regions.
    Shape: recon, target (B, 3, H, W) in [0, 1] -> scalar.
    """
    if recon.shape != target.shape or recon.dim() != 4:
        raise ShapeError(
            f"reconstruction_loss: expected two (B, C, H, W), got {tuple(recon.shape)}, {tuple(target.shape)}"
        )
    return (recon - target).abs().mean()


def place_contrastive_loss(
    views: torch.Tensor, bank: torch.Tensor, positive: torch.Tensor, ignore: torch.Tensor, temperature: float = 0.1
) -> torch.Tensor:
    """Cross-view place loss: each view's embedding nearer its own keyframe's than other places'.

    Beyond the paper. EDL (eq. 1) shapes ratios of distances along one drive; it never says that
    a place seen at dusk, from another lane or through another camera is the same place seen in
    daylight, which is what relocalization under a changed world needs (issue 11). This is the
    InfoNCE of metric learning: row ``r`` of ``views`` is another view of the keyframe at
    ``bank[positive[r]]``, and every other bank entry is a negative, except those ``ignore``
    marks (places too near the keyframe to call different, such as its neighbours along the
    drive), which are left out of the softmax. Embeddings are compared by dot product over
    ``temperature``; give unit-norm ones (the stored embeddings are).

    Shape:
        - views: (V, D); bank: (N, D); positive: (V,) int64 into the bank
        - ignore: (V, N) bool, True where a bank entry is neither the positive nor a negative
        - output: scalar, the mean over views of -log softmax at the positive
    """
    if views.dim() != 2 or bank.dim() != 2 or views.shape[1] != bank.shape[1]:
        raise ShapeError(
            f"place_contrastive_loss: expected (V, D) views and (N, D) bank, got {tuple(views.shape)}, "
            f"{tuple(bank.shape)}"
        )
    if positive.shape != (views.shape[0],) or ignore.shape != (views.shape[0], bank.shape[0]):
        raise ShapeError(
            f"place_contrastive_loss: positive {tuple(positive.shape)} and ignore {tuple(ignore.shape)} do not "
            f"match {views.shape[0]} views and {bank.shape[0]} bank entries"
        )
    if temperature <= 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    logits = views @ bank.T / temperature
    rows = torch.arange(views.shape[0], device=views.device)
    keep = ~ignore
    keep[rows, positive] = True  # the positive is always in its own softmax
    logits = logits.masked_fill(~keep, float("-inf"))
    return -(logits[rows, positive] - torch.logsumexp(logits, dim=1)).mean()
