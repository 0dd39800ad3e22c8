"""MVS2D (Yang et al., CVPR 2022): a 2D U-Net on the source image, fused with epipolar attention.

Vocabulary: the *source* image is the one whose depth is estimated; *references* are the other
views (the original code names them the other way round).
"""

import torch
from torch import nn

from model_export.attention import EpipolarAttention
from model_export.config import MVS2DConfig
from model_export.decoder import DepthDecoder, DepthRegressor, FeatureUNet, Refinement
from model_export.reference_trunk import SlimReferenceTrunk
from model_export.resnet import STAGE_CHANNELS, STAGE_STRIDES, STAGES, ResNet18
from mvs2d_contract.onnx_io import matching_logits_name, reference_keys_name, sampling_feed

DEPTH_FEATURES = 256
"""Channels of the depth features fed to the regressor and the refinement."""


def inverse_depth_range(min_depth: float, max_depth: float, count: int) -> torch.Tensor:
    """``count`` depths uniform in inverse depth, far (``max_depth``) to near, as float32.

    Computed in float64 and cast, like the original release.
    """
    inverse = torch.linspace(1.0 / max_depth, 1.0 / min_depth, count, dtype=torch.float64)
    return (1.0 / inverse).float()


class MVS2D(nn.Module):
    """The network. One instance takes any N >= 1 references and any H, W that are multiples of 32.

    Submodules: ``feature_extractor`` (ResNet-18 cut after the last attention stage, run on every
    view, or on the source alone where ``reference_trunk`` is set), ``depth_encoder`` (ResNet-18
    on the source), ``attention`` (one :class:`EpipolarAttention` per fused stage), ``decoder``,
    ``unet``, ``depth_regressor``, ``refine`` and, for ``config.reference_trunk == "slim"``,
    ``reference_trunk`` (:class:`SlimReferenceTrunk`: the references' keys). Buffers:
    ``depth_hypotheses`` [D] and ``depth_anchors`` [A], far to near.
    """

    def __init__(self, config: MVS2DConfig) -> None:
        super().__init__()
        self.config = config
        layers = config.attention_layers
        self.feature_extractor = ResNet18(last_stage=layers[-1]) if layers else None
        self.depth_encoder = ResNet18()
        slim = config.reference_trunk == "slim"
        self.attention = nn.ModuleDict(
            {
                name: EpipolarAttention(
                    STAGE_CHANNELS[name],
                    config.num_hypotheses,
                    config.depth_code,
                    config.attention_reduction,
                    trained_views=config.trained_views,
                    stride=STAGE_STRIDES[name],
                    band=len(config.sampling_offsets(name)),
                    key_projection=not slim,
                )
                for name in layers
            }
        )
        self.reference_trunk = (
            SlimReferenceTrunk({name: self.attention[name].key_channels for name in layers})
            if slim
            else None
        )
        self.decoder = DepthDecoder()
        out_channels = DEPTH_FEATURES + (1 if config.confidence_head else 0)
        self.unet = FeatureUNet(64, out_channels)
        self.depth_regressor = DepthRegressor(DEPTH_FEATURES, config.num_anchors)
        self.refine = Refinement(DEPTH_FEATURES)
        self.register_buffer(
            "depth_hypotheses",
            inverse_depth_range(config.min_depth, config.max_depth, config.num_hypotheses),
        )
        self.register_buffer(
            "depth_anchors",
            inverse_depth_range(config.min_depth, config.max_depth, config.num_anchors),
        )

    def forward(
        self,
        source: torch.Tensor,
        references: torch.Tensor,
        intrinsics: torch.Tensor,
        ref_from_source: torch.Tensor,
    ) -> dict[str, torch.Tensor]:
        """Estimate the source image's depth.

        Args:
            source: [B, 3, H, W] RGB in [0, 1] (no mean/std normalisation); H, W multiples of 32.
            references: [B, N, 3, H, W] likewise.
            intrinsics: [B, N+1, 3, 3] pixels, at H x W, source first.
            ref_from_source: [B, N, 4, 4] source-camera -> reference-camera rigid transforms
                (metres, or the training data's unit).
        Returns:
            ``depth`` [B, 1, H, W]; ``depth_coarse`` [B, 1, H/4, W/4] (the softmax expectation
            before refinement); ``confidence`` [B, 1, H, W] in [0, 1] (probability mass within
            ``confidence_window`` anchors of the expected one); with the confidence head also
            ``uncertainty`` [B, 1, H, W] (Laplacian scale, depth units) and ``log_uncertainty``.
        """
        sampling = self.sampling(intrinsics, ref_from_source, tuple(source.shape[-2:]))
        return self.forward_sampled(source, references, sampling)

    def sampling(
        self,
        intrinsics: torch.Tensor,
        ref_from_source: torch.Tensor,
        image_size: tuple[int, int],
    ) -> list[torch.Tensor]:
        """The epipolar grids and outside masks of every attention stage, computed in float64 by
        ``mvs2d_contract.onnx_io.sampling_feed`` from this model's own hypotheses (no gradient flows: they
        depend on the cameras only).

        Returns:
            [grid, outside] per stage in ``attention_layers`` order: grid [B, N, D*K, h, w, 2]
            float32 (K band samples per hypothesis, 1 off a band), outside [B, N, D, h, w] bool,
            on the intrinsics' device.
        """
        feed = sampling_feed(
            tuple(self.attention),
            tuple(STAGE_STRIDES[name] for name in self.attention),
            self.depth_hypotheses.detach().cpu().double().numpy(),
            tuple(self.config.sampling_offsets(name) for name in self.attention),
            intrinsics.detach().cpu().double().numpy(),
            ref_from_source.detach().cpu().double().numpy(),
            image_size,
        )
        return [torch.from_numpy(v).to(intrinsics.device) for v in feed.values()]

    def forward_sampled(
        self,
        source: torch.Tensor,
        references: torch.Tensor | None,
        sampling: list[torch.Tensor],
    ) -> dict[str, torch.Tensor]:
        """:meth:`forward` with the geometry already turned into ``sampling`` (see
        :meth:`sampling`). Its outputs also hold each attention stage's matching logits and the
        references' keys (:meth:`reference_keys`).

        All views go through the feature extractor in one batch, as in the original release
        (in training its batch norms take statistics over them all); the exported graph runs
        the references apart instead (:meth:`reference_keys`, then :meth:`forward_keyed`),
        which in eval mode computes the same. With a slim ``reference_trunk`` the references
        go through it alone and the source through the feature extractor.
        """
        if self.feature_extractor is None:
            return self.forward_keyed(source, {}, sampling)
        if self.reference_trunk is not None:
            return self.forward_keyed(source, self.reference_keys(references), sampling)
        batch, count = references.shape[:2]
        views = torch.cat([source.unsqueeze(1), references], dim=1).flatten(0, 1)
        source_maps, keys = {}, {}
        for name, maps in self.matching_maps(views).items():
            maps = maps.reshape(batch, count + 1, *maps.shape[1:])
            source_maps[name] = maps[:, 0]
            keys[name] = self._stage_keys(name, maps[:, 1:])
        return self.forward_keyed(source, keys, sampling, source_maps)

    def matching_maps(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        """The feature extractor's maps [M, C, H/s, W/s] of images [M, 3, H, W] at each
        attention stage."""
        return self.feature_extractor.stage_maps(images, self.attention)

    def reference_keys(self, references: torch.Tensor | None) -> dict[str, torch.Tensor]:
        """What the network takes from the references: one key map [B, N, c, H/s, W/s] per
        attention stage (c = its channels / ``attention_reduction``; empty for ``mono``, which
        may be given None).

        Each reference's keys depend on that image alone (the feature extractor, then the
        stage's key projection; or the slim ``reference_trunk``), so a server may compute them
        once per image and reuse them.
        """
        if self.feature_extractor is None:
            return {}
        batch, count = references.shape[:2]
        if self.reference_trunk is not None:
            keys = self.reference_trunk(references.flatten(0, 1))
            return {name: k.reshape(batch, count, *k.shape[1:]) for name, k in keys.items()}
        maps = self.matching_maps(references.flatten(0, 1))
        return {
            name: self._stage_keys(name, stage_maps.reshape(batch, count, *stage_maps.shape[1:]))
            for name, stage_maps in maps.items()
        }

    def _stage_keys(self, name: str, maps: torch.Tensor) -> torch.Tensor:
        """Keys [B, N, c, h, w] of one stage from the references' maps [B, N, C, h, w]."""
        keys = self.attention[name].reference_keys(maps.flatten(0, 1))
        return keys.reshape(maps.shape[0], maps.shape[1], *keys.shape[1:])

    def forward_keyed(
        self,
        source: torch.Tensor,
        keys: dict[str, torch.Tensor],
        sampling: list[torch.Tensor],
        source_maps: dict[str, torch.Tensor] | None = None,
    ) -> dict[str, torch.Tensor]:
        """:meth:`forward_sampled` with the references already turned into ``keys``
        (:meth:`reference_keys`); ``source_maps``: the source's :meth:`matching_maps`, computed
        here where not given. Outputs as :meth:`forward_sampled`."""
        if source_maps is None and self.feature_extractor is not None:
            source_maps = self.matching_maps(source)
        skips, logits = self._encode(source, source_maps or {}, keys, sampling)
        features = self.unet(self.decoder(skips))  # [B, 256 (+1), H/4, W/4]
        depth_features = features[:, :DEPTH_FEATURES]
        coarse, weights, total = self.depth_regressor(depth_features, self.depth_anchors)
        outputs = {
            "depth": self.refine(coarse, depth_features),
            "depth_coarse": coarse,
            "confidence": upsample4(self._confidence(weights, total)),
        }
        if self.config.confidence_head:
            log_uncertainty = upsample4(features[:, DEPTH_FEATURES:])
            outputs["log_uncertainty"] = log_uncertainty
            outputs["uncertainty"] = log_uncertainty.exp()
        outputs |= {matching_logits_name(name): value for name, value in logits.items()}
        return outputs | {reference_keys_name(name): value for name, value in keys.items()}

    def _encode(
        self,
        source: torch.Tensor,
        source_maps: dict[str, torch.Tensor],
        keys: dict[str, torch.Tensor],
        sampling: list[torch.Tensor],
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """The depth encoder's skips (``stem``, ``layer1``..``layer4``), fused where configured
        with the source's matching maps and the references' keys, and the matching logits
        [B, N, D, h, w] of each attention stage."""
        x = self.depth_encoder.stem(source)
        skips, logits = {"stem": x}, {}
        stage_sampling = dict(
            zip(self.attention, zip(sampling[::2], sampling[1::2], strict=True), strict=True)
        )
        for name in STAGES:
            x = self.depth_encoder.stage(name, x)
            if name in self.attention:
                x, logits[name] = self.attention[name](
                    x, source_maps[name], keys[name], *stage_sampling[name]
                )
            skips[name] = x
        return skips, logits

    def _confidence(self, weights: torch.Tensor, total: torch.Tensor) -> torch.Tensor:
        """Probability mass [B, 1, h, w] within ``confidence_window`` anchors of the expectation.

        weights [B, A, h, w]: unnormalised anchor probabilities; total [B, 1, h, w]: their sum.
        """
        index = torch.arange(weights.shape[1], dtype=weights.dtype, device=weights.device)
        index = index.reshape(1, -1, 1, 1)
        expected = (weights * index).sum(1, keepdim=True) / total
        near = ((index - expected).abs() <= self.config.confidence_window).to(weights.dtype)
        return (weights * near).sum(1, keepdim=True) / total


def upsample4(x: torch.Tensor) -> torch.Tensor:
    """Nearest-neighbour x4 upsampling of [B, C, h, w]."""
    return torch.nn.functional.interpolate(x, scale_factor=4.0, mode="nearest")
