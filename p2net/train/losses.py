"""P2-Loss: circle-guided descriptor loss and batch-hard detector loss (P2-Net, Sec. 3.3).

For one item with C sampled correspondences (pixel X_i <-> point Y_i), descriptors are
compared by cosine similarity s_ij = <d(X_i), d(Y_j)>; s_p_i = s_ii.

Descriptor loss (circle loss, Eq. 4-5), each direction:
    L = mean_i log(1 + exp(eta_p (1 - m - s_p)) * sum_j exp(eta_n (s_n_j - m))),
    eta_p = zeta [1 + m - s_p]_+,  eta_n = zeta [s_n + m]_+  (detached),
with scale zeta = 10 and margin m = 0.2. For pixel X_i the negatives are the sampled points
farther than R_P from Y_i; for point Y_i, the sampled pixels farther than R_I from X_i. The
two directions are averaged.

The official loss (networks/loss_p2net.py, ``descriptor_loss``) does not drop the masked
entries (the positive and every sample inside the safe radius): it subtracts 128 from
their similarity, ``neg_mat = dist_mat - 128 * mask``, and weighs it by
``clamp_min(neg_mat + m, 1e-6)``, so each masked entry keeps a logit of about
-10 * 128 * 1e-6 and adds about exp(0) = 1 to the negatives' sum. ``masked_negatives``
``official`` computes exactly that (the ``paper`` preset); ``dropped`` leaves them out of
the sum (the loss as Eq. 4-5 write it).

Detector loss (Eq. 6), with the hardest negative s_n*_i of correspondence i,
    L_det = sum_i (xi_X_i xi_Y_i / (sum_q xi_X_q xi_Y_q + 1e-6)) (s_n*_i - s_p_i),
so high scores are pushed to where the positive beats the hardest negative. The official
``detector_loss`` averages the two directions, s_n*_i - s_p_i = ((hardest among points of
X_i) + (hardest among pixels of Y_i)) / 2 - s_p_i (``det_hardest`` ``mean``); ``max`` takes
the larger of the two (the harder negative).
Total (Eq. 7): L = L_desc + lambda L_det. The official code divides the circle loss by
its scale zeta (``log_scale``) before the sum (``desc_divide_by_zeta``), which weighs the
detector term 10x more against the descriptor term than Eq. 7 read literally.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F

from p2net.model.outputs import P2NetOutput
from p2net.model.pixel import sample_bilinear
from p2net.train.config import LossConfig

__all__ = ["LossConfig", "circle_loss", "descriptor_loss", "detector_loss", "p2_loss"]

def circle_loss(sim: torch.Tensor, neg_mask: torch.Tensor, zeta: float, m: float,
                masked: str = "dropped") -> torch.Tensor:
    """Circle loss per anchor (row): positives on the diagonal, negatives where neg_mask.

    Args:
        sim: (C, C) similarities, row i = anchor i against candidates j.
        neg_mask: (C, C) bool, True where j is a valid negative of anchor i.
        masked: ``dropped`` (entries outside neg_mask are not in the sum) or ``official``
            (loss_p2net.py: they enter as sim - 128, weighted by clamp_min(. + m, 1e-6),
            about exp(0) = 1 each; the weights' floor is 1e-6 there, not 0).

    Returns:
        (C,) loss per anchor (0 for an anchor without negatives and a satisfied positive).
    """
    s_p = sim.diagonal()
    if masked == "official":
        neg = sim - 128.0 * (~neg_mask).to(sim.dtype)
        logit_p = zeta * (1 - m - s_p) * (1 + m - s_p).clamp(min=1e-6).detach()
        logit_n = zeta * (neg - m) * (neg + m).clamp(min=1e-6).detach()
        return F.softplus(logit_p + torch.logsumexp(logit_n, dim=1))
    eta_p = (zeta * (1 + m - s_p)).clamp(min=0).detach()
    eta_n = (zeta * (sim + m)).clamp(min=0).detach()
    logit_p = eta_p * (1 - m - s_p)
    logit_n = torch.where(neg_mask, eta_n * (sim - m), torch.full_like(sim, -torch.inf))
    lse_n = torch.logsumexp(logit_n, dim=1)
    # log(1 + exp(a) * sum_j exp(b_j)) = softplus(a + logsumexp_j b_j)
    return F.softplus(logit_p + lse_n)


#: Negatives nearer than this (m) to the anchor's point are left out of ``margin_far``:
#: evaluation counts such a match as correct (p2net.eval.config.Thresholds.inlier_m).
FAR_M = 0.045


def descriptor_loss(sim: torch.Tensor, far_3d: torch.Tensor, far_2d: torch.Tensor,
                    cfg: LossConfig) -> torch.Tensor:
    """The circle loss of one item in both directions, averaged (Eq. 4-5).

    Args:
        sim: (C, C) similarities, pixel i (row) against point j (column).
        far_3d: (C, C) bool, point j lies at least R_P from point i (pixel i's negatives);
            far_2d: (C, C) bool, pixel j at least R_I from pixel i (point i's negatives).
    """
    loss_x = circle_loss(sim, far_3d, cfg.zeta, cfg.margin, cfg.masked_negatives)
    loss_y = circle_loss(sim.T, far_2d, cfg.zeta, cfg.margin, cfg.masked_negatives)
    return 0.5 * (loss_x.mean() + loss_y.mean())


def detector_loss(s_p: torch.Tensor, hard_x: torch.Tensor, hard_y: torch.Tensor,
                  xi_x: torch.Tensor, xi_y: torch.Tensor, cfg: LossConfig) -> torch.Tensor:
    """The batch-hard detector loss of one item (Eq. 6).

    Args:
        s_p: (C,) positive similarities; hard_x: (C,) the hardest negative of each pixel
            among points, hard_y: (C,) of each point among pixels.
        xi_x, xi_y: (C,) detection scores of the pixels and points.
    """
    # s_n* - s_p per correspondence (the mean's form in the official order of operations)
    gap = torch.maximum(hard_x, hard_y) - s_p if cfg.det_hardest == "max" else \
        ((hard_x - s_p) + (hard_y - s_p)) / 2
    w_det = xi_x * xi_y
    return (gap * w_det).sum() / (w_det.sum() + 1e-6)


def p2_loss(out: P2NetOutput | Mapping, batch: dict, cfg: LossConfig = LossConfig(),
            det: bool = True) -> dict:
    """Loss and logs for a batch: :func:`descriptor_loss` and :func:`detector_loss` per item,
    averaged, combined as Eq. 7.

    Args:
        out: the model's outputs (desc_3d and either the dense desc_2d, score_2d, score_3d
            or the sampled desc_2d_at, score_2d_at, score_3d_at; a mapping with those names
            is taken too).
        batch: collated batch (pixel, point_index, points, safe radii).
        det: add the detector loss (False: descriptors only, as in a warm-up; det_loss is
            still computed and logged).

    Returns:
        loss, desc_loss, det_loss (scalars with grad), and detached logs: d_pos, d_neg
        (mean positive / hardest-negative descriptor distance), accuracy (fraction of
        correspondences whose nearest sampled candidate is the true one, both directions),
        the detector's health: margin (mean s_p - hardest s_n among the other samples:
        what the detector loss is fed), margin_far (the same with only negatives farther
        than FAR_M from the anchor's point, those evaluation counts as wrong), score_2d_cv
        and score_3d_cv (std / mean of the sampled detection scores: 0 = a detector that
        ranks nothing).
    """
    out = P2NetOutput.of(out)
    B = len(out.desc_2d_at if out.sampled else out.desc_2d)
    desc_l, det_l = [], []
    logs: dict[str, list] = {k: [] for k in LOGS}
    for b in range(B):
        pix = batch["pixel"][b].to(out.desc_3d.dtype)
        pidx = batch["point_index"][b]
        if out.sampled:
            X = out.desc_2d_at[b]  # (C, D)
            xi_x, xi_y = out.score_2d_at[b], out.score_3d_at[b]
        else:
            X = F.normalize(sample_bilinear(out.desc_2d[b], pix), dim=1)  # (C, D)
            xi_x = sample_bilinear(out.score_2d[b][None], pix)[:, 0]
            xi_y = out.score_3d[pidx]
        Y = out.desc_3d[pidx]  # (C, D)
        # (C, C): pixel i vs point j, clamped to [-1, 1] as the official get_dist_mat
        # (rounding can put a unit vectors' product a little outside)
        sim = (X @ Y.T).clamp(-1, 1)
        p3 = batch["points"][0][pidx]
        scale = cfg.safe_radius_scale
        dist_3d = torch.cdist(p3, p3)
        # A negative lies at least the safe radius away (the official masks d < R: pixels
        # exactly R apart, common at integer positions, are negatives).
        far_3d = dist_3d >= scale * float(batch["safe_radius_m"][b])  # point j far from Y_i
        far_2d = torch.cdist(pix, pix) >= scale * float(batch["safe_radius_px"][b])  # pixel j
        desc_l.append(descriptor_loss(sim, far_3d, far_2d, cfg))
        hard_x, hard_y = _hardest_negatives(out, batch, b, sim, X, Y, p3, pix, cfg)
        det_l.append(detector_loss(sim.diagonal(), hard_x, hard_y, xi_x, xi_y, cfg))
        with torch.no_grad():
            for k, v in _health(sim, hard_x, hard_y, dist_3d, xi_x, xi_y).items():
                logs[k].append(v)
    desc = torch.stack(desc_l).mean()
    if cfg.desc_divide_by_zeta:
        desc = desc / cfg.zeta
    det_loss = torch.stack(det_l).mean()
    return {
        "loss": desc + cfg.det_weight * det_loss if det else desc,
        "desc_loss": desc,
        "det_loss": det_loss,
        **{k: torch.stack(v).nanmean().detach() for k, v in logs.items()},
    }


#: The detached logs of :func:`p2_loss`.
LOGS = ("d_pos", "d_neg", "accuracy", "margin", "margin_far", "score_2d_cv", "score_3d_cv")


def _hardest_negatives(out: P2NetOutput, batch: dict, b: int, sim, X, Y, p3, pix,
                       cfg: LossConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(C,) hardest negative of each pixel among points and of each point among pixels:
    among the other sampled correspondences (``det_negatives`` sampled), or over the whole
    fragment and image outside the safe radii (full)."""
    if cfg.det_negatives == "sampled":
        not_self = ~torch.eye(len(sim), dtype=torch.bool, device=sim.device)
        return (sim.masked_fill(~not_self, -2).max(dim=1).values,
                sim.T.masked_fill(~not_self, -2).max(dim=1).values)
    pts0 = batch["points"][0]
    all3 = out.desc_3d[_item_slice(batch, b)]
    far = torch.cdist(p3, pts0[_item_slice(batch, b)]) > float(batch["safe_radius_m"][b])
    hard_x = (X @ all3.T).masked_fill(~far, -2).max(dim=1).values
    d2 = out.desc_2d[b] if not out.sampled else F.normalize(out.feat_2d[b], dim=0)
    h, w = d2.shape[1:]
    d2 = d2.flatten(1)  # (D, HW)
    vv, uu = torch.meshgrid(torch.arange(h, device=pix.device),
                            torch.arange(w, device=pix.device), indexing="ij")
    grid = torch.stack([uu.flatten(), vv.flatten()], 1).to(pix.dtype)
    far2 = torch.cdist(pix, grid) > float(batch["safe_radius_px"][b])
    return hard_x, (Y @ d2).masked_fill(~far2, -2).max(dim=1).values


def _health(sim, hard_x, hard_y, dist_3d, xi_x, xi_y) -> dict[str, torch.Tensor]:
    """One item's logs (see :func:`p2_loss`)."""
    s_p = sim.diagonal()
    s_n = torch.maximum(hard_x, hard_y)
    idx = torch.arange(len(sim), device=sim.device)
    far = dist_3d > FAR_M
    hx = sim.masked_fill(~far, -2).max(dim=1).values
    hy = sim.T.masked_fill(~far, -2).max(dim=1).values
    has = far.any(dim=1)
    return {
        "d_pos": torch.sqrt((2 - 2 * s_p).clamp(min=0)).mean(),
        "d_neg": torch.sqrt((2 - 2 * s_n).clamp(min=0)).mean(),
        "accuracy": 0.5 * ((sim.argmax(1) == idx).float().mean()
                           + (sim.argmax(0) == idx).float().mean()),
        "margin": (s_p - s_n).mean(),
        "margin_far": ((s_p - torch.maximum(hx, hy))[has].mean() if has.any()
                       else s_p.new_tensor(float("nan"))),
        "score_2d_cv": xi_x.std() / xi_x.mean().clamp(min=1e-12),
        "score_3d_cv": xi_y.std() / xi_y.mean().clamp(min=1e-12),
    }


def _item_slice(batch: dict, b: int) -> slice:
    lengths = batch["lengths"][0]
    start = int(lengths[:b].sum())
    return slice(start, start + int(lengths[b]))
