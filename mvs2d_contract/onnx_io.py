"""The ONNX model contract: input and output names, shapes, and the metadata every model carries.

This is the only description of what passes from training (``model_export.export`` writes it) to
serving (``service.engine`` reads it); both sides test against it.

Inputs (float32; B, N, H, W dynamic; H and W multiples of :data:`SIZE_MULTIPLE`):
``source`` [B, 3, H, W] RGB in [0, 1]; ``references`` [B, N, 3, H, W]; ``intrinsics``
[B, N+1, 3, 3] pixels at H x W, source first; ``ref_from_source`` [B, N, 4, 4] in the model's
depth unit. Outputs: ``depth`` [B, 1, H, W] in the depth unit; ``confidence`` [B, 1, H, W] in
[0, 1]; ``uncertainty`` [B, 1, H, W] (depth unit) where the model has the head. A model with no
attention layers (the ``mono`` ablation) ignores the cameras and references, and its graph has the
``source`` input only.
"""

import json
from dataclasses import asdict, dataclass

from mvs2d_contract.errors import ContractError

FORMAT_VERSION = "1"
SIZE_MULTIPLE = 32
INPUTS: dict[str, int] = {"source": 4, "references": 5, "intrinsics": 4, "ref_from_source": 4}
"""Input name -> rank."""
REQUIRED_OUTPUTS: tuple[str, ...] = ("depth", "confidence")
OPTIONAL_OUTPUTS: tuple[str, ...] = ("uncertainty",)
DEPTH_UNITS: dict[str, float] = {"m": 1.0, "mm": 1000.0}
"""Depth unit -> units per metre."""

OUTPUT_MEANINGS: dict[str, str] = {
    "depth": "z-depth of each source pixel along the camera's optical axis, in depth_unit",
    "confidence": (
        "in [0, 1]: probability mass of the network's depth distribution within +-16 of its "
        "512 anchors (uniform in inverse depth) around the expected one; not calibrated"
    ),
    "uncertainty": "scale b of a Laplacian error model (|d - gt| ~ b), in depth_unit",
}


def output_names(has_uncertainty: bool) -> tuple[str, ...]:
    """The graph's outputs in order: the required ones, then ``uncertainty`` for models with the
    confidence head."""
    return REQUIRED_OUTPUTS + (OPTIONAL_OUTPUTS if has_uncertainty else ())


@dataclass(frozen=True)
class ModelMetadata:
    """What a served model must say about itself (stored as ONNX ``metadata_props`` strings)."""

    variant: str
    attention_layers: tuple[str, ...]
    min_depth: float
    max_depth: float
    depth_unit: str
    num_hypotheses: int
    trained_views: int
    training_resolution: tuple[int, int]
    training_data: str
    weights: str
    outputs: tuple[str, ...]
    format_version: str = FORMAT_VERSION

    def to_props(self) -> dict[str, str]:
        """String key -> string value, as ONNX metadata_props hold them."""
        props = {k: str(v) for k, v in asdict(self).items()}
        props["training_resolution"] = "x".join(str(v) for v in self.training_resolution)
        props["outputs"] = ",".join(self.outputs)
        props["attention_layers"] = ",".join(self.attention_layers)
        props["output_meanings"] = json.dumps({k: OUTPUT_MEANINGS[k] for k in self.outputs})
        return props

    @classmethod
    def from_props(cls, props: dict[str, str]) -> "ModelMetadata":
        """Parse and validate metadata_props; raises :class:`ContractError` naming the key."""
        missing = [k for k in cls.__dataclass_fields__ if k not in props]
        if missing:
            raise ContractError(f"model metadata lacks {missing} (is it an mvs2d export?)")
        if props["format_version"] != FORMAT_VERSION:
            raise ContractError(
                f"model format_version is {props['format_version']!r}; "
                f"this build reads {FORMAT_VERSION!r}"
            )
        try:
            height, width = (int(v) for v in props["training_resolution"].split("x"))
            metadata = cls(
                variant=props["variant"],
                attention_layers=tuple(v for v in props["attention_layers"].split(",") if v),
                min_depth=float(props["min_depth"]),
                max_depth=float(props["max_depth"]),
                depth_unit=props["depth_unit"],
                num_hypotheses=int(props["num_hypotheses"]),
                trained_views=int(props["trained_views"]),
                training_resolution=(height, width),
                training_data=props["training_data"],
                weights=props["weights"],
                outputs=tuple(props["outputs"].split(",")),
            )
        except ValueError as err:
            raise ContractError(f"model metadata does not parse: {err}") from err
        if metadata.depth_unit not in DEPTH_UNITS:
            raise ContractError(
                f"model depth_unit {metadata.depth_unit!r} is not one of {list(DEPTH_UNITS)}"
            )
        if not 0 < metadata.min_depth < metadata.max_depth:
            raise ContractError(
                f"model depth range [{metadata.min_depth}, {metadata.max_depth}] is not valid"
            )
        unknown = set(metadata.outputs) - set(REQUIRED_OUTPUTS) - set(OPTIONAL_OUTPUTS)
        if unknown or not set(REQUIRED_OUTPUTS) <= set(metadata.outputs):
            raise ContractError(f"model outputs {list(metadata.outputs)} do not match the contract")
        return metadata


def check_signature(inputs: dict[str, int], outputs: list[str], metadata: ModelMetadata) -> None:
    """Refuse a graph whose input names and ranks or output names are not the contract's.

    Args:
        inputs: graph input name -> rank; outputs: graph output names.
    """
    expected = INPUTS if metadata.attention_layers else {"source": INPUTS["source"]}
    if inputs != expected:
        raise ContractError(f"model inputs {inputs} are not the contract's {expected}")
    if list(outputs) != list(metadata.outputs):
        raise ContractError(
            f"model outputs {outputs} are not those its metadata lists {metadata.outputs}"
        )
