"""P2-Loss: circle-guided descriptor loss and batch-hard detector loss (P2-Net, Sec. 3.3).

For one item with C sampled correspondences (pixel X_i <-> point Y_i), descriptors are
compared by cosine similarity s_ij = <d(X_i), d(Y_j)>; s_p_i = s_ii.

Descriptor loss (circle loss, Eq. 4-5), each direction:
    L = mean_i log(1 + exp(eta_p (1 - m - s_p)) * sum_j exp(eta_n (s_n_j - m))),
    eta_p = zeta [1 + m - s_p]_+,  eta_n = zeta [s_n + m]_+  (detached),
with scale zeta = 10 and margin m = 0.2. For pixel X_i the negatives are the sampled points
farther than R_P from Y_i; for point Y_i, the sampled pixels farther than R_I from X_i. The
two directions are averaged.

Detector loss (Eq. 6): with s_n*_i = max(hardest negative of X_i among points, hardest
negative of Y_i among pixels),
    L_det = sum_i (xi_X_i xi_Y_i / sum_q xi_X_q xi_Y_q) (s_n*_i - s_p_i),
so high scores are pushed to where the positive beats the hardest negative.
Total (Eq. 7): L = L_desc + lambda L_det.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from p2data.config import content_field
from p2net.model.pixel import sample_bilinear


@dataclass(frozen=True)
class LossConfig:
    """Attributes:
        zeta: circle loss scale. margin: m.
        det_weight: lambda (0 = descriptor-only training).
        det_negatives: ``sampled`` (hardest among the step's other sampled correspondences,
            everything but the positive itself) or ``full`` (hardest over the whole image and
            fragment, outside the safe radii).
    """

    zeta: float = content_field(10.0)
    margin: float = content_field(0.2)
    det_weight: float = content_field(1.0)
    det_negatives: str = content_field("sampled")

    def __post_init__(self) -> None:
        if self.det_negatives not in ("sampled", "full"):
            raise ValueError(f"det_negatives must be sampled or full, got {self.det_negatives}")


def circle_loss(sim: torch.Tensor, neg_mask: torch.Tensor, zeta: float, m: float
                ) -> torch.Tensor:
    """Circle loss per anchor (row): positives on the diagonal, negatives where neg_mask.

    Args:
        sim: (C, C) similarities, row i = anchor i against candidates j.
        neg_mask: (C, C) bool, True where j is a valid negative of anchor i.

    Returns:
        (C,) loss per anchor (0 for an anchor without negatives and a satisfied positive).
    """
    s_p = sim.diagonal()
    eta_p = (zeta * (1 + m - s_p)).clamp(min=0).detach()
    eta_n = (zeta * (sim + m)).clamp(min=0).detach()
    logit_p = eta_p * (1 - m - s_p)
    logit_n = torch.where(neg_mask, eta_n * (sim - m), torch.full_like(sim, -torch.inf))
    lse_n = torch.logsumexp(logit_n, dim=1)
    # log(1 + exp(a) * sum_j exp(b_j)) = softplus(a + logsumexp_j b_j)
    return F.softplus(logit_p + lse_n)


def p2_loss(out: dict, batch: dict, cfg: LossConfig = LossConfig()) -> dict:
    """Loss and logs for a batch.

    Args:
        out: model output (desc_2d, desc_3d and either the dense score_2d, score_3d or the
            sampled score_2d_at, score_3d_at).
        batch: collated batch (pixel, point_index, points, safe radii).

    Returns:
        loss, desc_loss, det_loss (scalars with grad), and detached logs: d_pos, d_neg
        (mean positive / hardest-negative descriptor distance), accuracy (fraction of
        correspondences whose nearest sampled candidate is the true one, both directions).
    """
    sampled = "desc_2d_at" in out  # the model evaluated only the sampled correspondences
    B = len(out["desc_2d_at"] if sampled else out["desc_2d"])
    pts0 = batch["points"][0]
    desc_l, det_l, d_pos, d_neg, acc = [], [], [], [], []
    for b in range(B):
        pix = batch["pixel"][b].to(out["desc_3d"].dtype)
        pidx = batch["point_index"][b]
        if sampled:
            X = out["desc_2d_at"][b]  # (C, D)
            xi_x, xi_y = out["score_2d_at"][b], out["score_3d_at"][b]
        else:
            X = F.normalize(sample_bilinear(out["desc_2d"][b], pix), dim=1)  # (C, D)
            xi_x = sample_bilinear(out["score_2d"][b][None], pix)[:, 0]
            xi_y = out["score_3d"][pidx]
        Y = out["desc_3d"][pidx]  # (C, D)
        sim = X @ Y.T  # (C, C): pixel i vs point j
        p3 = pts0[pidx]
        far_3d = torch.cdist(p3, p3) > float(batch["safe_radius_m"][b])  # point j far from Y_i
        far_2d = torch.cdist(pix, pix) > float(batch["safe_radius_px"][b])  # pixel j far from X_i
        loss_x = circle_loss(sim, far_3d, cfg.zeta, cfg.margin)  # anchors: pixels
        loss_y = circle_loss(sim.T, far_2d, cfg.zeta, cfg.margin)  # anchors: points
        desc_l.append(0.5 * (loss_x.mean() + loss_y.mean()))

        s_p = sim.diagonal()
        if cfg.det_negatives == "sampled":
            not_self = ~torch.eye(len(sim), dtype=torch.bool, device=sim.device)
            hard_x = sim.masked_fill(~not_self, -2).max(dim=1).values
            hard_y = sim.T.masked_fill(~not_self, -2).max(dim=1).values
        else:
            all3 = out["desc_3d"][_item_slice(batch, b)]
            far = torch.cdist(p3, pts0[_item_slice(batch, b)]) > float(batch["safe_radius_m"][b])
            hard_x = (X @ all3.T).masked_fill(~far, -2).max(dim=1).values
            d2 = out["desc_2d"][b] if not sampled else F.normalize(out["feat_2d"][b], dim=0)
            h, w = d2.shape[1:]
            d2 = d2.flatten(1)  # (D, HW)
            vv, uu = torch.meshgrid(torch.arange(h, device=pix.device),
                                    torch.arange(w, device=pix.device), indexing="ij")
            grid = torch.stack([uu.flatten(), vv.flatten()], 1).to(pix.dtype)
            far2 = torch.cdist(pix, grid) > float(batch["safe_radius_px"][b])
            hard_y = (Y @ d2).masked_fill(~far2, -2).max(dim=1).values
        s_n = torch.maximum(hard_x, hard_y)
        w_det = xi_x * xi_y
        det_l.append((w_det / w_det.sum().clamp(min=1e-12) * (s_n - s_p)).sum())
        with torch.no_grad():
            d_pos.append(torch.sqrt((2 - 2 * s_p).clamp(min=0)).mean())
            d_neg.append(torch.sqrt((2 - 2 * s_n).clamp(min=0)).mean())
            idx = torch.arange(len(sim), device=sim.device)
            acc.append(0.5 * ((sim.argmax(1) == idx).float().mean()
                              + (sim.argmax(0) == idx).float().mean()))
    desc = torch.stack(desc_l).mean()
    det = torch.stack(det_l).mean()
    return {
        "loss": desc + cfg.det_weight * det,
        "desc_loss": desc,
        "det_loss": det,
        "d_pos": torch.stack(d_pos).mean().detach(),
        "d_neg": torch.stack(d_neg).mean().detach(),
        "accuracy": torch.stack(acc).mean().detach(),
    }


def _item_slice(batch: dict, b: int) -> slice:
    lengths = batch["lengths"][0]
    start = int(lengths[:b].sum())
    return slice(start, start + int(lengths[b]))
