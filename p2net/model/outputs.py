"""What the network returns and the loss, the trainer and the extractor read: one typed
record, so both sides name the same fields."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields, replace

import torch


@dataclass(frozen=True)
class P2NetOutput:
    """Outputs of :class:`p2net.model.p2net.P2Net` (a field the pass did not compute is None).

    Attributes:
        feat_3d: (N_0, D) raw point features (hard detection runs on them); desc_3d: the
            same L2-normalised.
        feat_2d: (B, D, H, W) raw pixel features; desc_2d: (B, D, H, W) L2-normalised
            (dense pass only).
        score_2d: (B, H, W), score_3d: (N_0,): the soft detection scores (dense pass).
        desc_2d_at: (B, C, D) the raw map interpolated at the batch's sampled pixels, then
            L2-normalised; score_2d_at, score_3d_at: (B, C) the scores there (sampled pass:
            what the loss needs).
    """

    feat_3d: torch.Tensor | None = None
    desc_3d: torch.Tensor | None = None
    feat_2d: torch.Tensor | None = None
    desc_2d: torch.Tensor | None = None
    score_2d: torch.Tensor | None = None
    score_3d: torch.Tensor | None = None
    desc_2d_at: torch.Tensor | None = None
    score_2d_at: torch.Tensor | None = None
    score_3d_at: torch.Tensor | None = None

    @property
    def sampled(self) -> bool:
        """Whether only the sampled correspondences were scored (the training pass)."""
        return self.desc_2d_at is not None

    def merged(self, other: P2NetOutput) -> P2NetOutput:
        """These outputs with ``other``'s computed fields added (the two branches' passes)."""
        return replace(self, **{f.name: getattr(other, f.name) for f in fields(other)
                                if getattr(other, f.name) is not None})

    @classmethod
    def of(cls, out: P2NetOutput | Mapping) -> P2NetOutput:
        """``out`` itself, or a mapping with the same names made into one (scripts that build
        the outputs by hand, the parity judge)."""
        if isinstance(out, cls):
            return out
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(out) - names)
        if unknown:
            raise ValueError(f"unknown P2-Net outputs {unknown}; the fields are {sorted(names)}")
        return cls(**dict(out))
