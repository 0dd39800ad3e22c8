"""The ONNX model contract: input and output names, shapes, and the metadata every model carries.

This is the only description of what passes from training (``model_export.export`` writes it) to
serving (``service.engine`` reads it); both sides test against it.

Format 4. The epipolar geometry is not in the graph: the caller computes it in float64 with
``mvs2d_contract.sampling.epipolar_sampling`` from the metadata's ``hypotheses``,
``attention_strides`` and ``sampling_offsets``, so that a reduced-precision runtime (bf16, int8)
cannot lose it.

Inputs (B, N, H, W dynamic; H and W multiples of :data:`SIZE_MULTIPLE`):
``source`` [B, 3, H, W] float32 RGB in [0, 1]; ``references`` [B, N, 3, H, W] float32; then, for
each attention stage (``attention_layers`` order, stride s, K band offsets), ``grid_<stage>``
[B, N, D*K, H/s, W/s, 2] float32 and ``outside_<stage>`` [B, N, D, H/s, W/s] bool. Outputs:
``depth`` [B, 1, H, W] in the depth unit; ``confidence`` [B, 1, H, W] in [0, 1]; ``uncertainty``
[B, 1, H, W] (depth unit) where the model has the head; then ``matching_logits_<stage>``
[B, N, D, H/s, W/s] per attention stage; then ``reference_keys_<stage>`` [B, N, c, H/s, W/s] per
attention stage. A model with no attention layers (the ``mono`` ablation) has the ``source`` input
only.

The reference keys are all the network takes from the references, and each reference's depend on
that image alone. A runtime may therefore split the graph there (:func:`split_graph`): one part
from ``references`` to the keys, one from the keys (and the rest) to the maps; it then computes an
image's keys once and reuses them while the image serves as a reference again (format 3 adds
these outputs; format 2 had none).

Format 4 adds ``sampling_offsets``, the band each stage samples across its epipolar line (K = 1,
the line alone, at every stage of the original release's layouts). A format-3 file is read as a
format-4 one whose stages all sample the line alone; a format-3 reader refuses a format-4 file,
whose grids it would build too small.

The matching logits are outputs for the sake of the bf16 path: as an inner tensor, OpenVINO fuses
the attention's dot product into a bf16 subgraph whose 8-bit logits sharpen or flatten the softmax
over hypotheses (AbsRel +1.6% on the synthetic test split for the bundled model, +13% on one
scene); as a graph output it stays float32 (+0.3%), and the whole graph runs faster (0.13 s
instead of 0.17 s at 480x640). Callers need not fetch them.
"""

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import onnx
import onnx.utils
from google.protobuf.message import DecodeError

from mvs2d_contract.errors import ContractError
from mvs2d_contract.sampling import LINE, epipolar_sampling

FORMAT_VERSION = "4"
READABLE_FORMATS: tuple[str, ...] = ("3", FORMAT_VERSION)
CURRENT_OPTIONAL_PROPS = ("working_resolution", "matching_fold")
"""Metadata keys a file of this format may lack (absent: empty)."""
OPTIONAL_PROPS = (*CURRENT_OPTIONAL_PROPS, "sampling_offsets")
"""Metadata keys an older file may lack: those of this format and, in format 3,
``sampling_offsets`` (absent: the line alone at every stage)."""
SIZE_MULTIPLE = 32
MIN_SIDE = 64
"""Smallest working side: the 1/32 feature map must be at least 2 pixels wide."""
MAX_SIDE = 2048
"""The largest working-resolution side (pixels) a model is run at; the exporter sizes the
attention's layout for it (``model_export.attention.similarity_fits``)."""


def side_problem(name: str, value: int) -> str | None:
    """Why ``value`` pixels cannot be a working side (``name``: height or width), or None."""
    if value % SIZE_MULTIPLE or not MIN_SIDE <= value <= MAX_SIDE:
        return f"{name} {value} must be a multiple of {SIZE_MULTIPLE} in [{MIN_SIDE}, {MAX_SIDE}]"
    return None


def default_working_resolution(source_size: tuple[int, int], pixel_budget: int) -> tuple[int, int]:
    """(H, W), multiples of 32, with about ``pixel_budget`` pixels and the source's aspect.

    >>> default_working_resolution((480, 640), 192 * 256)
    (192, 256)
    >>> default_working_resolution((500, 741), 192 * 256)
    (192, 288)
    """
    height, width = source_size
    aspect = height / width
    h = max(MIN_SIDE, int(round(np.sqrt(pixel_budget * aspect) / SIZE_MULTIPLE)) * SIZE_MULTIPLE)
    w = max(MIN_SIDE, int(round(h / aspect / SIZE_MULTIPLE)) * SIZE_MULTIPLE)
    return min(h, MAX_SIDE), min(w, MAX_SIDE)


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """``"192x256,480x640"`` -> [(192, 256), (480, 640)] working sizes (H, W); raises ValueError
    naming the first that is not HxW or breaks :func:`side_problem`."""
    sizes = []
    for part in (item.strip() for item in text.split(",")):
        try:
            height, width = (int(v) for v in part.lower().split("x"))
        except ValueError:
            raise ValueError(f"{part!r} is not HxW") from None
        for problem in (side_problem("height", height), side_problem("width", width)):
            if problem:
                raise ValueError(f"{part}: {problem}")
        sizes.append((height, width))
    return sizes


IMAGE_INPUTS: dict[str, int] = {"source": 4, "references": 5}
"""Image input name -> rank."""
REQUIRED_OUTPUTS: tuple[str, ...] = ("depth", "confidence")
OPTIONAL_OUTPUTS: tuple[str, ...] = ("uncertainty",)
DEPTH_UNITS: dict[str, float] = {"m": 1.0, "mm": 1000.0}
"""Depth unit -> units per metre."""
REFERENCE_KEYS_PREFIX = "reference_keys_"
"""Outputs named so hold the references' keys, one per attention stage."""
QUANTIZATIONS: tuple[str, ...] = ("none", "int8")
"""How the file stores its arithmetic: ``none`` (float32 compute) or ``int8`` (QDQ)."""


def sampling_names(stage: str) -> tuple[str, str]:
    """The (grid, outside) input names of one attention stage."""
    return f"grid_{stage}", f"outside_{stage}"


def input_ranks(attention_layers: tuple[str, ...]) -> dict[str, int]:
    """The graph's inputs in order, name -> rank, for a model fused at ``attention_layers``."""
    if not attention_layers:
        return {"source": IMAGE_INPUTS["source"]}
    ranks = dict(IMAGE_INPUTS)
    for stage in attention_layers:
        grid, outside = sampling_names(stage)
        ranks[grid], ranks[outside] = 6, 5
    return ranks


OUTPUT_MEANINGS: dict[str, str] = {
    "depth": "z-depth of each source pixel along the camera's optical axis, in depth_unit",
    "confidence": (
        "in [0, 1]: probability mass of the network's depth distribution within +-16 of its "
        "512 anchors (uniform in inverse depth) around the expected one; not calibrated"
    ),
    "uncertainty": "scale b of a Laplacian error model (|d - gt| ~ b), in depth_unit",
}


def output_meaning(name: str) -> str:
    """What one graph output holds."""
    if name in OUTPUT_MEANINGS:
        return OUTPUT_MEANINGS[name]
    if name.startswith(REFERENCE_KEYS_PREFIX):
        return (
            "each reference's key map at one attention stage, from that image alone: "
            "[B, N, c, H/s, W/s]"
        )
    return (
        "scaled dot products of the source's queries with the reference keys sampled at each "
        "hypothesis (on a band, its samples joined by log-sum-exp), before the softmax over "
        "hypotheses: [B, N, D, H/s, W/s]"
    )


def matching_logits_name(stage: str) -> str:
    """The output holding one attention stage's scaled dot products."""
    return f"matching_logits_{stage}"


def reference_keys_name(stage: str) -> str:
    """The output holding one attention stage's reference keys."""
    return f"{REFERENCE_KEYS_PREFIX}{stage}"


def map_outputs(has_uncertainty: bool) -> tuple[str, ...]:
    """The per-pixel maps a model answers: the required ones, then ``uncertainty`` for models
    with the confidence head."""
    return REQUIRED_OUTPUTS + (OPTIONAL_OUTPUTS if has_uncertainty else ())


def output_names(has_uncertainty: bool, attention_layers: tuple[str, ...]) -> tuple[str, ...]:
    """The graph's outputs in order: the maps, then each attention stage's matching logits, then
    each attention stage's reference keys."""
    return (
        map_outputs(has_uncertainty)
        + tuple(matching_logits_name(s) for s in attention_layers)
        + tuple(reference_keys_name(s) for s in attention_layers)
    )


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
    attention_strides: tuple[int, ...]
    """Feature stride of each attention stage, ``attention_layers`` order."""
    hypotheses: tuple[float, ...]
    """The D depth hypotheses the graph's grids must be built from, far to near, exactly as the
    network holds them (float32 values; a checkpoint stored in fp16 rounds them)."""
    sampling_offsets: tuple[tuple[float, ...], ...]
    """Per attention stage, the band offsets (feature cells across the epipolar line, 0 among
    them) its grid is built with; ``(0.0,)``: the line alone."""
    quantization: str = "none"
    validation: dict = field(default_factory=dict)
    """Reduced-precision paths measured against fp32: ``"provider/precision"`` -> record
    (``model_export.validation``). Empty: none measured, so none is chosen automatically."""
    working_resolution: dict = field(default_factory=dict)
    """How the default working resolution was chosen, by measurement at export
    (``model_export.working_resolution``): ``chosen`` [H, W] and what each candidate scored.
    Empty (or absent, in files exported before it): the training resolution is the default."""
    matching_fold: dict = field(default_factory=dict)
    """Where the export folded the attention's queries and keys to fewer channels
    (``model_export.low_rank_matching``): ``ranks`` and ``channels`` per stage and the measured
    AbsRel change. Empty (or absent): the checkpoint's channels."""
    format_version: str = FORMAT_VERSION

    @property
    def default_resolution(self) -> tuple[int, int]:
        """(H, W) of the default working resolution for a 4:3 source; its pixel count is the
        budget for other aspects (:func:`default_working_resolution`)."""
        chosen = self.working_resolution.get("chosen")
        return (int(chosen[0]), int(chosen[1])) if chosen else self.training_resolution

    def to_props(self) -> dict[str, str]:
        """String key -> string value, as ONNX metadata_props hold them."""
        props = {k: str(v) for k, v in asdict(self).items()}
        props["training_resolution"] = "x".join(str(v) for v in self.training_resolution)
        props["outputs"] = ",".join(self.outputs)
        props["attention_layers"] = ",".join(self.attention_layers)
        props["attention_strides"] = ",".join(str(v) for v in self.attention_strides)
        props["hypotheses"] = json.dumps(list(self.hypotheses))
        props["sampling_offsets"] = json.dumps([list(v) for v in self.sampling_offsets])
        props["validation"] = json.dumps(self.validation, sort_keys=True)
        props["working_resolution"] = json.dumps(self.working_resolution, sort_keys=True)
        props["matching_fold"] = json.dumps(self.matching_fold, sort_keys=True)
        props["output_meanings"] = json.dumps({k: output_meaning(k) for k in self.outputs})
        return props

    @classmethod
    def from_props(cls, props: dict[str, str]) -> "ModelMetadata":
        """Parse and validate metadata_props; raises :class:`ContractError` naming the key."""
        version = props.get("format_version")
        if version is not None and version not in READABLE_FORMATS:
            raise ContractError(
                f"model format_version is {version!r}; this build reads {list(READABLE_FORMATS)} "
                "(re-export the checkpoint with this build's mvs2d-export)"
            )
        optional = OPTIONAL_PROPS if version != FORMAT_VERSION else CURRENT_OPTIONAL_PROPS
        missing = [k for k in cls.__dataclass_fields__ if k not in props and k not in optional]
        if missing:
            raise ContractError(f"model metadata lacks {missing} (is it an mvs2d export?)")
        try:
            height, width = (int(v) for v in props["training_resolution"].split("x"))
            layers = tuple(v for v in props["attention_layers"].split(",") if v)
            line_only = json.dumps([list(LINE)] * len(layers))
            metadata = cls(
                variant=props["variant"],
                attention_layers=layers,
                min_depth=float(props["min_depth"]),
                max_depth=float(props["max_depth"]),
                depth_unit=props["depth_unit"],
                num_hypotheses=int(props["num_hypotheses"]),
                trained_views=int(props["trained_views"]),
                training_resolution=(height, width),
                training_data=props["training_data"],
                weights=props["weights"],
                outputs=tuple(props["outputs"].split(",")),
                attention_strides=tuple(int(v) for v in props["attention_strides"].split(",") if v),
                hypotheses=tuple(float(v) for v in json.loads(props["hypotheses"])),
                sampling_offsets=tuple(
                    tuple(float(v) for v in stage)
                    for stage in json.loads(props.get("sampling_offsets", line_only))
                ),
                quantization=props["quantization"],
                validation=json.loads(props["validation"]),
                working_resolution=json.loads(props.get("working_resolution", "{}")),
                matching_fold=json.loads(props.get("matching_fold", "{}")),
            )
        except (ValueError, TypeError) as err:
            raise ContractError(f"model metadata does not parse: {err}") from err
        if metadata.depth_unit not in DEPTH_UNITS:
            raise ContractError(
                f"model depth_unit {metadata.depth_unit!r} is not one of {list(DEPTH_UNITS)}"
            )
        if not 0 < metadata.min_depth < metadata.max_depth:
            raise ContractError(
                f"model depth range [{metadata.min_depth}, {metadata.max_depth}] is not valid"
            )
        if len(metadata.attention_strides) != len(metadata.attention_layers):
            raise ContractError("model attention_strides do not match its attention_layers")
        if len(metadata.sampling_offsets) != len(metadata.attention_layers) or not all(
            0.0 in stage and len(set(stage)) == len(stage) for stage in metadata.sampling_offsets
        ):
            raise ContractError(
                f"model sampling_offsets {[list(v) for v in metadata.sampling_offsets]} are not "
                "one list per attention stage, each with 0 and no repeats"
            )
        if len(metadata.hypotheses) != metadata.num_hypotheses:
            raise ContractError(
                f"model lists {len(metadata.hypotheses)} hypotheses, not {metadata.num_hypotheses}"
            )
        if metadata.quantization not in QUANTIZATIONS:
            raise ContractError(
                f"model quantization {metadata.quantization!r} is not one of {list(QUANTIZATIONS)}"
            )
        chosen = metadata.working_resolution.get("chosen")
        if chosen is not None and not (
            isinstance(chosen, list)
            and len(chosen) == 2
            and all(isinstance(v, int) and v > 0 and v % SIZE_MULTIPLE == 0 for v in chosen)
        ):
            raise ContractError(
                f"model working_resolution.chosen {chosen!r} is not [H, W] multiples of "
                f"{SIZE_MULTIPLE}"
            )
        expected = output_names("uncertainty" in metadata.outputs, metadata.attention_layers)
        if metadata.outputs != expected:
            raise ContractError(f"model outputs {list(metadata.outputs)} do not match the contract")
        return metadata


def load_model(path: Path, data: bytes | None = None) -> tuple[onnx.ModelProto, ModelMetadata]:
    """A model file's graph and its contract metadata (``data``: the file's bytes, where the
    caller has read them already). Raises :class:`ContractError` where the file is not an ONNX
    model or its metadata breaks the contract."""
    try:
        model = onnx.load_model_from_string(Path(path).read_bytes() if data is None else data)
    except DecodeError as err:
        raise ContractError(f"model file {path} is not a loadable ONNX model: {err}") from err
    return model, ModelMetadata.from_props({p.key: p.value for p in model.metadata_props})


def read_metadata(path: Path) -> ModelMetadata:
    """The contract metadata of a model file (as :func:`load_model`; no session is built)."""
    return load_model(path)[1]


@dataclass(frozen=True)
class SplitGraph:
    """A model's graph cut at the reference keys (see the module docstring)."""

    keys: onnx.ModelProto
    """``references`` -> ``reference_keys_<stage>`` per attention stage."""
    head: onnx.ModelProto
    """``source``, ``reference_keys_<stage>`` and the sampling inputs -> the maps and the
    matching logits."""


def head_inputs(attention_layers: tuple[str, ...]) -> tuple[str, ...]:
    """The head's inputs in order: ``source``, each stage's reference keys, the sampling."""
    sampling = [name for stage in attention_layers for name in sampling_names(stage)]
    return ("source", *(reference_keys_name(s) for s in attention_layers), *sampling)


def split_graph(model: onnx.ModelProto, metadata: ModelMetadata) -> SplitGraph:
    """Cut a multi-view model at its reference keys; raises :class:`ContractError` for ``mono``
    (nothing to cut) or where the graph does not separate there."""
    if not metadata.attention_layers:
        raise ContractError(f"a {metadata.variant} model has no reference keys to split at")
    keys = [reference_keys_name(stage) for stage in metadata.attention_layers]
    maps = [o for o in metadata.outputs if not o.startswith(REFERENCE_KEYS_PREFIX)]
    extractor = onnx.utils.Extractor(model)
    split = SplitGraph(
        keys=extractor.extract_model(["references"], keys),
        head=extractor.extract_model(list(head_inputs(metadata.attention_layers)), maps),
    )
    for part, graph in (("keys", split.keys), ("head", split.head)):
        used = {name for node in graph.graph.node for name in node.input}
        unused = [i.name for i in graph.graph.input if i.name not in used]
        if unused:
            raise ContractError(f"the model's {part} part does not use its inputs {unused}")
    head_needs = {name for node in split.head.graph.node for name in node.input}
    if "references" in head_needs:
        raise ContractError("the model's head reads the reference images, not only their keys")
    return split


def check_signature(inputs: dict[str, int], outputs: list[str], metadata: ModelMetadata) -> None:
    """Refuse a graph whose input names and ranks or output names are not the contract's.

    Args:
        inputs: graph input name -> rank; outputs: graph output names.
    """
    expected = input_ranks(metadata.attention_layers)
    if inputs != expected:
        raise ContractError(f"model inputs {inputs} are not the contract's {expected}")
    if list(outputs) != list(metadata.outputs):
        raise ContractError(
            f"model outputs {outputs} are not those its metadata lists {metadata.outputs}"
        )


def sampling_feed(
    attention_layers: tuple[str, ...],
    attention_strides: tuple[int, ...],
    hypotheses: np.ndarray | tuple[float, ...],
    sampling_offsets: tuple[tuple[float, ...], ...],
    intrinsics: np.ndarray,
    ref_from_source: np.ndarray,
    image_size: tuple[int, int],
) -> dict[str, np.ndarray]:
    """The graph's grid and outside inputs for one batch of cameras, in graph order (empty for
    ``mono``). The first four arguments are the model's (its metadata's fields of those names).

    Args:
        hypotheses: [D] depths in the model's depth unit, far to near.
        sampling_offsets: per stage, its band offsets in feature cells.
        intrinsics: [B, N+1, 3, 3] pixels at ``image_size``, source first.
        ref_from_source: [B, N, 4, 4] in the model's depth unit (float64 preferred).
        image_size: (H, W) of the network's input images.
    """
    feed = {}
    stages = zip(attention_layers, attention_strides, sampling_offsets, strict=True)
    for stage, stride, offsets in stages:
        grid, outside = sampling_names(stage)
        feed[grid], feed[outside] = epipolar_sampling(
            intrinsics, ref_from_source, np.asarray(hypotheses), stride, image_size, offsets
        )
    return feed


def graph_feed(
    metadata: ModelMetadata,
    source: np.ndarray,
    references: np.ndarray,
    intrinsics: np.ndarray,
    ref_from_source: np.ndarray,
) -> dict[str, np.ndarray]:
    """The graph's inputs, in order, from what ``MVS2D.forward`` takes: the images as they are,
    the grids built from the cameras (:func:`sampling_feed`).

    Args:
        source: [B, 3, H, W] float32; references: [B, N, 3, H, W] float32;
        intrinsics: [B, N+1, 3, 3] pixels at H x W; ref_from_source: [B, N, 4, 4] depth unit.
    """
    feed = {"source": source, "references": references}
    feed |= sampling_feed(
        metadata.attention_layers,
        metadata.attention_strides,
        metadata.hypotheses,
        metadata.sampling_offsets,
        intrinsics,
        ref_from_source,
        source.shape[-2:],
    )
    return {name: feed[name] for name in input_ranks(metadata.attention_layers)}
