"""Epipolar attention: fuse reference-view features into the source image's depth encoder.

For each source pixel p at one encoder stage, the query q(p) attends over the D depth hypotheses
d_1..d_D of every reference view i. The key of hypothesis k is the reference key map sampled where
p at depth d_k projects; its value is the hypothesis' depth code times a mask code (one learned
vector for "inside the reference image and in front of it", one for "outside"). The attention
output, summed over views, is added to the encoder feature (paper Sec. 3.2).

A stage with a band (``MVS2DConfig.band_layers``) samples each hypothesis' key at K points across
the line and joins them (:func:`join_band`).
"""

import math

import torch
import torch.nn.functional as F
from torch import nn

from model_export.epipolar import sample_references
from mvs2d_contract.onnx_io import MAX_SIDE

INSIDE, OUTSIDE = 0, 1
"""Rows of the mask code table."""

HYPOTHESES_PER_CHUNK = 4
"""Hypotheses sampled and dotted with the query at a time in the ``sampled`` layout. The keys
sampled at every hypothesis at once ([B, N, c, D, h, w] float32: 20 MB per reference at 480x640
for layer2) go out to memory and back; a chunk's stay in the CPU's caches. The sum runs over
channels, not hypotheses, so the numbers are the same (``benchmarks/attention_layout.py``)."""


def layout_for(channels: int, num_samples: int, stride: int) -> str:
    """The cheaper logits layout of a stage that is safe at every working resolution.

    ``sampled`` samples each reference's c-channel keys at the S samples of each source pixel (its
    D hypotheses, times K on a band) and dots them with its query: c x S values per source pixel
    and reference. ``similarity`` first dots every query with every key of a reference map of
    h' x w' pixels (one matrix product, which runs on the CPU's matrix units) and then samples
    that one-channel map: h' x w' values per source pixel. The two are equal because bilinear
    sampling is linear in the map (zero padding included). ``similarity`` is chosen where it needs no more memory than
    ``sampled`` even for the largest map (``MAX_SIDE`` / stride on each side): for ResNet-18's
    stride-32 stage (c = 128, D = 32) and no other of the released layouts.
    """
    largest_map = (MAX_SIDE // stride) ** 2
    return "similarity" if largest_map <= channels * num_samples else "sampled"


def join_band(logits: torch.Tensor, band: int) -> torch.Tensor:
    """Join each hypothesis' ``band`` samples into one logit, as one softmax over hypotheses
    joins extra hypotheses: logit_d = log sum_k exp(logit_dk), so that softmax_d(logit_d) is the
    softmax over all D x K samples summed over k.

    Written out as max + log sum exp(x - max), not ``torch.logsumexp``: OpenVINO 2026.4's ONNX
    reader turns the latter's ReduceLogSumExp into a scalar and refuses the graph. The max carries
    no gradient (the function does not depend on it).

    Args:
        logits: [B, N, D*K, h, w] scaled dot products, hypothesis d's sample k at d*K + k.
    Returns:
        [B, N, D, h, w].
    """
    if band == 1:
        return logits
    samples = logits.unflatten(2, (-1, band))  # [B, N, D, K, h, w]
    peak = samples.detach().amax(dim=3, keepdim=True)
    return peak.squeeze(3) + (samples - peak).exp().sum(dim=3).log()


def sampled_logits(
    query: torch.Tensor, keys: torch.Tensor, grid: torch.Tensor, hypotheses_per_chunk: int
) -> torch.Tensor:
    """Unscaled dot products of each source pixel's query with the keys sampled at its
    hypotheses, ``hypotheses_per_chunk`` hypotheses at a time.

    Args:
        query: [B, c, h, w]; keys: [B, N, c, h', w']; grid: [B, N, S, h, w, 2] (S samples: the
            D hypotheses, times K on a band).
    Returns:
        [B, N, S, h, w].
    """
    query = query.unsqueeze(1).unsqueeze(3)  # [B, 1, c, 1, h, w]
    chunks = [
        (query * sample_references(keys, part)).sum(2)  # [B, N, chunk, h, w]
        for part in grid.split(hypotheses_per_chunk, dim=2)
    ]
    return torch.cat(chunks, dim=2)


def similarity_logits(query: torch.Tensor, keys: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """The same as :func:`sampled_logits`, through the similarity of every query to every key.

    Args:
        query: [B, c, h, w]; keys: [B, N, c, h', w']; grid: [B, N, S, h, w, 2].
    Returns:
        [B, N, S, h, w].
    """
    batch, views, _, ref_height, ref_width = keys.shape
    num_depths, height, width = grid.shape[2], grid.shape[3], grid.shape[4]
    similarity = query.flatten(2).transpose(1, 2).unsqueeze(1) @ keys.flatten(3)  # [B, N, hw, h'w']
    pixels = batch * views * height * width
    per_pixel_grid = grid.permute(0, 1, 3, 4, 2, 5).reshape(pixels, num_depths, 1, 2)
    sampled = F.grid_sample(
        similarity.reshape(pixels, 1, ref_height, ref_width),
        per_pixel_grid,
        mode="bilinear",
        padding_mode="zeros",
        align_corners=True,
    )  # [B*N*h*w, 1, D, 1]
    return sampled.reshape(batch, views, height, width, num_depths).permute(0, 1, 4, 2, 3)


class DepthCode(nn.Module):
    """The value vector of each depth hypothesis: ``weight`` [D, C].

    ``learned`` is trained; ``cosine`` is the transformer's sinusoidal position code; ``linear`` is
    one random direction scaled by the hypothesis index; ``uniform`` is one random vector for all
    hypotheses (no depth information: the paper's ablation). The random ones are seeded, and all
    non-learned codes are buffers stored in checkpoints.
    """

    def __init__(self, kind: str, num_hypotheses: int, channels: int, seed: int = 0) -> None:
        super().__init__()
        if kind == "learned":
            self.weight = nn.Parameter(torch.randn(num_hypotheses, channels))
            return
        generator = torch.Generator().manual_seed(seed)
        index = torch.arange(num_hypotheses, dtype=torch.float32).unsqueeze(1)
        if kind == "cosine":
            frequency = torch.exp(
                torch.arange(0, channels, 2).float() * (-math.log(10000.0) / channels)
            )
            code = torch.zeros(num_hypotheses, channels)
            code[:, 0::2] = torch.sin(index * frequency)
            code[:, 1::2] = torch.cos(index * frequency)[:, : channels // 2]
        elif kind == "linear":
            code = torch.randn(1, channels, generator=generator) * index
        elif kind == "uniform":
            code = torch.randn(1, channels, generator=generator).repeat(num_hypotheses, 1)
        else:
            raise ValueError(f"unknown depth code {kind!r}")
        self.register_buffer("weight", code)


class EpipolarAttention(nn.Module):
    """Scaled dot-product attention over depth hypotheses along epipolar lines, at one stage.

    Parameter names (``query``, ``key``, ``mask_code``, ``depth_code``, ``value_out``,
    ``matching_out``, ``encoder_out``) are part of the checkpoint format.
    """

    def __init__(
        self,
        channels: int,
        num_hypotheses: int,
        depth_code: str,
        reduction: int,
        trained_views: int,
        stride: int,
        band: int = 1,
        key_projection: bool = True,
    ) -> None:
        """``key_projection``: whether the stage turns reference maps into keys itself (False
        where a trunk of the references' own gives the keys: ``reference_trunk = "slim"``)."""
        super().__init__()
        att_channels = channels // reduction
        self.key_channels = att_channels
        self.query = nn.Conv2d(channels, att_channels, 1)
        self.key = nn.Conv2d(channels, att_channels, 1, bias=False) if key_projection else None
        self.mask_code = nn.Embedding(2, att_channels)
        self.depth_code = DepthCode(depth_code, num_hypotheses, att_channels)
        self.value_out = nn.Conv2d(att_channels, channels, 1)
        self.matching_out = nn.Conv2d(channels, channels, 1)
        self.encoder_out = nn.Conv2d(channels, channels, 1)
        self.scale = 1.0 / math.sqrt(att_channels)
        self.trained_views = trained_views
        """Views per training sample, source included: the view sum is scaled to its references."""
        self.band = band
        """Samples per hypothesis: 1 on the line, K on a band (not a weight; :func:`join_band`)."""
        self.layout = layout_for(att_channels, num_hypotheses * band, stride)
        """How the logits are computed (not a weight; :func:`layout_for`)."""
        self.hypotheses_per_chunk = HYPOTHESES_PER_CHUNK
        """Hypotheses at a time in the ``sampled`` layout."""

    def reference_keys(self, reference_features: torch.Tensor) -> torch.Tensor:
        """The key maps [M, c, h, w] of M reference feature-extractor maps [M, C, h, w].

        They depend on one reference image alone, so a caller may compute them once per image
        and reuse them across requests (``service.reference_cache``).
        """
        if self.key is None:
            raise ValueError("this stage has no key projection: the references' trunk gives keys")
        return self.key(reference_features)

    def matching_logits(
        self, query: torch.Tensor, keys: torch.Tensor, grid: torch.Tensor
    ) -> torch.Tensor:
        """Scaled dot products [B, N, D, h, w] of the queries [B, c, h, w] with the keys
        [B, N, c, h, w] sampled at ``grid`` (as in :meth:`forward`), a band's samples joined."""
        if self.layout == "similarity":
            logits = similarity_logits(query, keys, grid)
        else:
            logits = sampled_logits(query, keys, grid, self.hypotheses_per_chunk)
        return join_band(logits * self.scale, self.band)

    def forward(
        self,
        encoder_feature: torch.Tensor,
        source_feature: torch.Tensor,
        keys: torch.Tensor,
        grid: torch.Tensor,
        outside: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Fuse one stage.

        Args:
            encoder_feature: [B, C, h, w] the source image's depth-encoder feature.
            source_feature: [B, C, h, w] the source image's feature-extractor map.
            keys: [B, N, c, h, w] the references' key maps (:meth:`reference_keys`).
            grid: [B, N, D*K, h, w, 2] normalised sample positions of the D hypotheses (far to
                near; K = ``band`` samples each) in each reference map
                (``mvs2d_contract.sampling.epipolar_sampling``).
            outside: [B, N, D, h, w] bool, hypotheses outside a reference image or behind it.
        Returns:
            [B, C, h, w] fused depth-encoder feature, and the matching logits [B, N, D, h, w]
            (scaled dot products before the softmax over hypotheses).
        """
        logits = self.matching_logits(self.query(source_feature), keys, grid)
        weights = logits.softmax(dim=2)

        # value(k) = depth_code[k] * mask_code[outside(k)]: split the weights by mask row
        # and contract over hypotheses with one matmul each. The sum over views is taken as
        # (trained_views - 1) x the mean, so N references weigh what the trained count did.
        outside_weights = weights * outside.to(weights.dtype)
        inside_weights = weights - outside_weights
        code = self.depth_code.weight  # [D, c]
        inside = (inside_weights.permute(0, 1, 3, 4, 2) @ code).mean(1)  # [B, h, w, c]
        outside_part = (outside_weights.permute(0, 1, 3, 4, 2) @ code).mean(1)
        attended = (
            inside * self.mask_code.weight[INSIDE] + outside_part * self.mask_code.weight[OUTSIDE]
        )
        attended = attended.permute(0, 3, 1, 2) * (self.trained_views - 1)  # [B, c, h, w]

        fused = self.value_out(attended) + self.matching_out(source_feature)
        return encoder_feature + self.encoder_out(encoder_feature) + fused, logits
