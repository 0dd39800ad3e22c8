"""Low-rank matching: each attention stage's query . key product folded to fewer dimensions.

A stage's matching logit is q . k: a source pixel's query q against a reference key k sampled at
one hypothesis, both c channels (``attention_reduction``), so the head samples c channels per
hypothesis and reference. Over real features that bilinear form has few directions that carry
weight. With the second moments S_q = E[q q^T] = L_q L_q^T and S_k = E[k k^T] = L_k L_k^T,

    q . k = (L_q^-1 q)^T G (L_k^-1 k),   G = L_q^T L_k = U S V^T,

and keeping the r largest singular values, q' = S_r^1/2 U_r^T L_q^-1 q and
k' = S_r^1/2 V_r^T L_k^-1 k give q' . k' ~ q . k (equal at r = c), the error in the whitened
form being the share of sum(S^2) left out (:attr:`StageMoments.energy`). Both maps are linear, so
they fold into the query convolution (weight and bias) and into the key convolution (bias-free;
the stage's own or the slim trunk's): the network keeps its code, its keys get r channels, and
the head samples and multiplies r channels per hypothesis instead of c. The logits' scale stays
1/sqrt(c): the fold approximates the same logits. Each folded stage's layout is chosen again for
r channels (:func:`model_export.attention.layout_for`: ``scannet_robust``'s layer4, similarity
first at c = 128, samples its r keys instead).

The bundled checkpoint at ranks 16 / 8 / 4 (layer2 / layer3 / layer4, of 32 / 64 / 128): AbsRel on
12 rendered validation scenes and the real frame at 288x384 and 480x640 within -0.4..+0.3% of
the unfolded network; at 12 / 4 / 4 up to +1.5%, at 8 on layer2 up to +12%
(docs/engine.md#low-rank-matching).
"""

import copy
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import torch
from torch import nn

from model_export.attention import layout_for
from model_export.data.synthetic import SyntheticDataset
from model_export.evaluation import Sample, evaluate, network_predictor, rendered_samples
from model_export.inputs import network_inputs
from model_export.mvs2d import MVS2D
from model_export.resnet import STAGE_STRIDES
from model_export.validation import VALIDATION_VIEWS, validation_data
from mvs2d_contract.onnx_io import ModelMetadata

FIT_SCENES = 16
"""Rendered training scenes the moments are taken over (at the training resolution)."""


@dataclass(frozen=True, eq=False)
class StageMoments:
    """One stage's second moments of queries (over source pixels) and keys (over reference
    pixels), float64 [c, c] each."""

    query: np.ndarray
    key: np.ndarray

    @cached_property
    def factors(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(L_q, L_k, U, S, V^T): the Cholesky factors of the moments (a trace-relative 1e-9
        added to the diagonal, for channels that never fire) and the SVD of L_q^T L_k; computed
        once."""
        channels = self.query.shape[0]
        factors = [
            np.linalg.cholesky(m + 1e-9 * np.trace(m) / channels * np.eye(channels))
            for m in (self.query, self.key)
        ]
        u, s, vt = np.linalg.svd(factors[0].T @ factors[1])
        return factors[0], factors[1], u, s, vt

    def energy(self, rank: int) -> float:
        """The share of the whitened form's sum(S^2) that ``rank`` directions keep."""
        s = self.factors[3]
        return float(np.sum(s[:rank] ** 2) / np.sum(s**2))

    def projections(self, rank: int) -> tuple[np.ndarray, np.ndarray]:
        """[r, c] maps (A^T, B^T) with (A^T q) . (B^T k) ~ q . k."""
        l_q, l_k, u, s, vt = self.factors
        root = np.sqrt(s[:rank])[:, None]
        return root * (u[:, :rank].T @ np.linalg.inv(l_q)), root * (vt[:rank] @ np.linalg.inv(l_k))


def key_convolution(model: MVS2D, stage: str) -> nn.Conv2d:
    """The bias-free 1x1 convolution that gives ``stage``'s reference keys: the stage's own, or
    the slim reference trunk's."""
    own = model.attention[stage].key
    return own if own is not None else model.reference_trunk.keys[stage]


def matching_moments(model: MVS2D, samples: Iterable[Sample]) -> dict[str, StageMoments]:
    """Each attention stage's :class:`StageMoments`, over ``samples`` (run through ``model`` at
    their own size)."""
    sums = {stage: {"query": 0.0, "key": 0.0} for stage in model.attention}
    counts = {stage: {"query": 0, "key": 0} for stage in model.attention}

    def hook(stage: str, part: str):
        def add(_module: nn.Module, _inputs: tuple, out: torch.Tensor) -> None:
            rows = out.detach().double().transpose(0, 1).flatten(1)  # [c, pixels]
            sums[stage][part] = sums[stage][part] + (rows @ rows.T).numpy()
            counts[stage][part] += rows.shape[1]

        return add

    handles = []
    for stage in model.attention:
        handles.append(model.attention[stage].query.register_forward_hook(hook(stage, "query")))
        handles.append(key_convolution(model, stage).register_forward_hook(hook(stage, "key")))
    try:
        with torch.inference_mode():
            for sample in samples:
                model.eval()(
                    *network_inputs(
                        sample.images[None], sample.intrinsics[None], sample.world_to_camera[None]
                    )
                )
    finally:
        for handle in handles:
            handle.remove()
    return {
        stage: StageMoments(*(sums[stage][p] / counts[stage][p] for p in ("query", "key")))
        for stage in model.attention
    }


def check_ranks(model: MVS2D, ranks: dict[str, int]) -> None:
    """Raise ValueError for a stage of ``ranks`` the model has not, or a rank outside 1..c."""
    for stage, rank in ranks.items():
        if stage not in model.attention:
            raise ValueError(f"{stage} is not an attention stage of this model")
        channels = model.attention[stage].query.out_channels
        if not 1 <= rank <= channels:
            raise ValueError(f"{stage}: rank {rank} is outside 1..{channels} (its query channels)")


def fold_matching(model: MVS2D, moments: dict[str, StageMoments], ranks: dict[str, int]) -> None:
    """Fold each stage of ``ranks`` to that many query/key channels, in place (see the module
    docstring); raises ValueError as :func:`check_ranks` does."""
    check_ranks(model, ranks)
    for stage, rank in ranks.items():
        attention = model.attention[stage]
        to_query, to_key = (torch.from_numpy(m) for m in moments[stage].projections(rank))
        query = nn.Conv2d(attention.query.in_channels, rank, 1)
        query.weight.data = _folded(to_query, attention.query.weight)[..., None, None]
        query.bias.data = _folded(to_query, attention.query.bias)
        old_key = key_convolution(model, stage)
        key = nn.Conv2d(old_key.in_channels, rank, 1, bias=False)
        key.weight.data = _folded(to_key, old_key.weight)[..., None, None]
        attention.query = query
        if attention.key is not None:
            attention.key = key
        else:
            model.reference_trunk.keys[stage] = key
        attention.key_channels = rank
        samples = attention.depth_code.weight.shape[0] * attention.band
        attention.layout = layout_for(rank, samples, STAGE_STRIDES[stage])


def _folded(projection: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``projection`` [r, c] float64 applied to a 1x1 convolution's ``weight`` [c, C, 1, 1] (or
    bias [c]), in float64, back in the weight's dtype: [r, C] (or [r])."""
    rows = weight.detach().double().reshape(weight.shape[0], -1)  # [c, C], or [c, 1] for a bias
    folded = projection @ rows
    return (folded[:, 0] if weight.dim() == 1 else folded).to(weight.dtype)


def fold_measured(
    model: MVS2D,
    metadata: ModelMetadata,
    ranks: dict[str, int],
    scenes: int,
    frames: list[Path],
    fp16_weights: bool = False,
) -> tuple[MVS2D, dict]:
    """``model`` folded to ``ranks`` (moments over :data:`FIT_SCENES` rendered training scenes at
    its training resolution), and the record ``mvs2d-export`` writes into the file
    (``matching_fold``): ranks, channels and kept energy per stage, and AbsRel of the unfolded
    and folded network (PyTorch) on the validation data (``scenes`` rendered validation scenes
    per size, the ScanNet-style ``frames``), ``absrel_change`` the worst relative change.
    ``metadata`` is the model's (``mvs2d-export``'s, for the validation sizes); ``model`` itself
    is untouched. ``fp16_weights``: the folded weights rounded to fp16 and back (as a file
    that stores fp16 holds them) before they are measured."""
    check_ranks(model, ranks)
    config = model.config
    size = config.training_resolution
    fit = SyntheticDataset("train", FIT_SCENES, VALIDATION_VIEWS, size)
    moments = matching_moments(model, rendered_samples(fit, "fit"))
    folded = copy.deepcopy(model)
    fold_matching(folded, moments, ranks)
    if fp16_weights:
        folded = folded.half().float()
    depth_range = (config.min_depth, config.max_depth)
    per_data = {}
    for name, (data_size, samples) in validation_data(metadata, scenes, frames).items():
        base = evaluate(network_predictor(model), samples(), data_size, depth_range)["abs_rel"]
        ours = evaluate(network_predictor(folded), samples(), data_size, depth_range)["abs_rel"]
        per_data[name] = {
            "absrel_unfolded": round(base, 5),
            "absrel": round(ours, 5),
            "absrel_change": round((ours - base) / base, 5),
        }
    worst = max(per_data.values(), key=lambda r: abs(r["absrel_change"]))
    record = {
        "ranks": dict(ranks),
        "channels": {stage: model.attention[stage].query.out_channels for stage in ranks},
        "energy": {stage: round(moments[stage].energy(r), 6) for stage, r in ranks.items()},
        "fit": f"{FIT_SCENES} rendered training scenes at {size[0]}x{size[1]}",
        **worst,
        "data": per_data,
    }
    return folded, record
