"""The classical baseline: plane-sweep stereo with zero-mean NCC, winner-take-all, no learning.

For each depth hypothesis (the network's, uniform in inverse depth) every reference is warped
into the source at that fronto-parallel depth with the network's own sampling code; the score is
the windowed zero-mean normalised cross-correlation of grey levels, averaged over the references
that see the pixel; each pixel takes the best-scoring depth.
"""

import torch
import torch.nn.functional as F

from model_export.epipolar import warp_references

WINDOW = 7


def _grey(images: torch.Tensor) -> torch.Tensor:
    """[..., 3, H, W] RGB -> [..., 1, H, W] luma."""
    weights = images.new_tensor([0.299, 0.587, 0.114]).reshape(3, 1, 1)
    return (images * weights).sum(-3, keepdim=True)


def _zncc(a: torch.Tensor, b: torch.Tensor, window: int) -> torch.Tensor:
    """Windowed zero-mean NCC of [M, 1, H, W] maps -> [M, 1, H, W] in [-1, 1]."""
    mean = lambda x: F.avg_pool2d(x, window, stride=1, padding=window // 2, count_include_pad=False)  # noqa: E731
    ma, mb = mean(a), mean(b)
    cov = mean(a * b) - ma * mb
    var_a = (mean(a * a) - ma * ma).clamp_min(0)
    var_b = (mean(b * b) - mb * mb).clamp_min(0)
    return cov / (var_a * var_b).sqrt().clamp_min(1e-6)


@torch.inference_mode()
def plane_sweep_depth(
    source: torch.Tensor,
    references: torch.Tensor,
    intrinsics: torch.Tensor,
    ref_from_source: torch.Tensor,
    hypotheses: torch.Tensor,
    window: int = WINDOW,
) -> torch.Tensor:
    """Winner-take-all depth [B, 1, H, W] (the network's input conventions and shapes)."""
    batch, views, _, height, width = references.shape
    source_grey = _grey(source)  # [B, 1, H, W]
    reference_grey = _grey(references)  # [B, N, 1, H, W]
    best_score = torch.full((batch, 1, height, width), -2.0)
    best_depth = torch.zeros(batch, 1, height, width)
    for depth in hypotheses:
        warped, outside = warp_references(
            reference_grey, intrinsics, ref_from_source, depth.reshape(1, 1, 1, 1)
        )  # [B, N, 1, H, W], [B, N, H, W]
        scores = _zncc(
            source_grey.unsqueeze(1).expand_as(warped).flatten(0, 1), warped.flatten(0, 1), window
        ).reshape(batch, views, 1, height, width)
        seen = (~outside).unsqueeze(2).float()
        score = (scores * seen).sum(1) / seen.sum(1).clamp_min(1)
        score = torch.where(seen.sum(1) > 0, score, torch.full_like(score, -2.0))
        better = score > best_score
        best_score = torch.where(better, score, best_score)
        best_depth = torch.where(better, depth.expand_as(best_depth), best_depth)
    return best_depth
