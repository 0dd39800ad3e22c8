"""Network configuration: the knobs that shape MVS2D, and the variants of the original release."""

from dataclasses import dataclass, replace

from mvs2d_contract.onnx_io import DEPTH_UNITS
from mvs2d_contract.sampling import LINE

DEPTH_CODES: tuple[str, ...] = ("learned", "cosine", "linear", "uniform")
ATTENTION_CANDIDATES: tuple[str, ...] = ("layer2", "layer3", "layer4")
REFERENCE_TRUNKS: tuple[str, ...] = ("shared", "slim")
"""What computes the references' keys: ``shared``, the feature extractor that also runs on the
source (the original design); ``slim``, a trunk of their own
(``model_export.reference_trunk``)."""


@dataclass(frozen=True)
class MVS2DConfig:
    """What shapes an MVS2D network.

    Depths (``min_depth``, ``max_depth``, the poses' translations) are in ``depth_unit``, that
    of the training data: metres for ScanNet and DeMoN, millimetres for DTU.
    """

    variant: str
    attention_layers: tuple[str, ...]
    """ResNet-18 stages whose depth-encoder output is fused with epipolar attention."""
    num_hypotheses: int
    """D, the depth hypotheses sampled along each epipolar line (uniform in inverse depth)."""
    min_depth: float
    max_depth: float
    trained_views: int
    """Views per sample in training, source included (the original ``num_frame``)."""
    confidence_head: bool
    """Whether the network also predicts a log Laplacian scale (the original ``pred_conf``)."""
    depth_code: str = "learned"
    """How hypotheses are encoded as attention values: one of :data:`DEPTH_CODES`."""
    num_anchors: int = 512
    """Depth anchors of the output softmax (uniform in inverse depth)."""
    attention_reduction: int = 4
    """Channel reduction of queries and keys (the original ``att_rate``)."""
    confidence_window: int = 16
    """Half-width, in anchors, of the window whose probability mass is the confidence."""
    training_resolution: tuple[int, int] = (480, 640)
    """(height, width) the variant was trained at."""
    depth_unit: str = "m"
    """Unit of depths and translations: a key of ``mvs2d_contract.onnx_io.DEPTH_UNITS``."""
    band_layers: tuple[str, ...] = ()
    """Attention stages that sample a band across the epipolar line rather than the line alone
    (``mvs2d_contract.sampling``): a reference pose that is off by a degree moves the line by
    more than a stride-8 feature cell at 480x640. None in the original release."""
    band_offsets: tuple[float, ...] = (-1.0, 0.0, 1.0)
    """Where a band stage samples each hypothesis: feature cells along the line's normal, 0 (the
    line) among them. Its attention joins a hypothesis' samples as one softmax joins extra
    hypotheses (``model_export.attention.join_band``)."""
    reference_trunk: str = "shared"
    """What turns each reference into its keys: one of :data:`REFERENCE_TRUNKS`."""

    def __post_init__(self) -> None:
        if self.depth_code not in DEPTH_CODES:
            raise ValueError(f"depth_code must be one of {DEPTH_CODES}, got {self.depth_code!r}")
        bad = [layer for layer in self.attention_layers if layer not in ATTENTION_CANDIDATES]
        if bad:
            raise ValueError(f"attention_layers must be among {ATTENTION_CANDIDATES}, got {bad}")
        if not 0 < self.min_depth < self.max_depth:
            raise ValueError(
                f"need 0 < min_depth < max_depth, got {self.min_depth}, {self.max_depth}"
            )
        if self.depth_unit not in DEPTH_UNITS:
            raise ValueError(
                f"depth_unit must be one of {list(DEPTH_UNITS)}, got {self.depth_unit!r}"
            )
        if self.trained_views < 2 and self.attention_layers:
            raise ValueError("a multi-view variant needs trained_views >= 2")
        stray = [layer for layer in self.band_layers if layer not in self.attention_layers]
        if stray:
            raise ValueError(f"band_layers must be among attention_layers, got {stray}")
        if self.reference_trunk not in REFERENCE_TRUNKS:
            raise ValueError(
                f"reference_trunk must be one of {REFERENCE_TRUNKS}, got {self.reference_trunk!r}"
            )
        if self.reference_trunk != "shared" and not self.attention_layers:
            raise ValueError("a variant without attention layers has no reference trunk")
        if 0.0 not in self.band_offsets or len(set(self.band_offsets)) != len(self.band_offsets):
            raise ValueError(f"band_offsets must hold 0 and no repeats, got {self.band_offsets}")

    def sampling_offsets(self, stage: str) -> tuple[float, ...]:
        """The band offsets (feature cells) one attention stage samples: (0,) off the band."""
        return self.band_offsets if stage in self.band_layers else LINE


_SCANNET = MVS2DConfig(
    variant="scannet",
    attention_layers=("layer2",),
    num_hypotheses=32,
    min_depth=0.3,
    max_depth=10.1,
    trained_views=3,
    confidence_head=False,
)

_ROBUST = replace(
    _SCANNET, variant="scannet_robust", attention_layers=("layer2", "layer3", "layer4")
)

RELEASE_VARIANTS: dict[str, MVS2DConfig] = {
    "scannet": _SCANNET,
    "scannet_robust": _ROBUST,
    "demon": replace(_SCANNET, variant="demon", min_depth=0.5, max_depth=32.0, trained_views=2),
    "dtu": replace(
        _SCANNET,
        variant="dtu",
        num_hypotheses=96,
        min_depth=425.0,
        max_depth=935.0,
        trained_views=5,
        confidence_head=True,
        training_resolution=(1152, 1536),
        depth_unit="mm",
    ),
    "mono": replace(_SCANNET, variant="mono", attention_layers=()),
}
"""The variants of the original release, whose checkpoints ``model_export.official`` reads."""

VARIANTS: dict[str, MVS2DConfig] = RELEASE_VARIANTS | {
    "scannet_robust_band": replace(_ROBUST, variant="scannet_robust_band", band_layers=("layer2",)),
    "scannet_robust_half_band": replace(
        _ROBUST,
        variant="scannet_robust_half_band",
        band_layers=("layer2",),
        band_offsets=(-0.5, 0.0, 0.5),
    ),
}
"""Every variant: the release's, and ``scannet_robust_band``, ``scannet_robust`` with a band of
+-1 cell at layer2 for references whose poses are off (docs/training.md, "A band across the
epipolar line"), and ``scannet_robust_half_band``, the same with a band of +-0.5 cell
(docs/training.md, "A narrower band, trained")."""


def get_config(variant: str, **overrides: object) -> MVS2DConfig:
    """The release configuration of ``variant``, with optional field overrides (e.g. depth_code)."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; known: {sorted(VARIANTS)}")
    return replace(VARIANTS[variant], **overrides)
