"""Request and response models: their field descriptions are the reference manual at ``/docs``."""

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictFloat, StrictInt

from mvs2d_contract.poses import Axes, PoseConvention

Matrix3 = list[list[StrictFloat]]
Matrix4 = list[list[StrictFloat]]
OutputFormat = Literal["npz", "json", "png"]


class DepthOptions(BaseModel):
    """The cameras and options of a depth request (the ``metadata`` part of a multipart request,
    or the top-level fields of a JSON one). Unknown fields are refused, not ignored, and values
    are taken as JSON types only: a number given as a string, a boolean as ``"yes"`` or ``1``, or
    a working resolution of ``288.0`` is refused, not converted."""

    model_config = ConfigDict(extra="forbid")

    intrinsics: Matrix3 | list[Matrix3] = Field(
        description="One 3x3 pinhole matrix for all views, or one per view (source first), in "
        "pixels of each image as sent; origin at the centre of the top-left pixel."
    )
    poses: list[Matrix4] = Field(description="One 4x4 rigid transform per view, source first.")
    pose_convention: PoseConvention = Field(
        description="Which transform the poses are: extrinsics (COLMAP) or camera-to-world "
        "(ScanNet, TUM, most SLAM). Required: nothing guesses it."
    )
    axes: Axes = Field(
        "opencv",
        description="Camera axes: opencv (x right, y down, z forward) or opengl (y up, z back).",
    )
    unit_scale: StrictFloat = Field(
        1.0,
        gt=0,
        allow_inf_nan=False,
        description="Metres per unit of the poses' translations; depth comes back in that unit.",
    )
    working_resolution: tuple[StrictInt, StrictInt] | None = Field(
        None,
        description="[height, width] the network runs at (multiples of 32); default: the model's "
        "(GET /v1/model: default_working_resolution).",
    )
    refine_rotations: StrictBool = Field(
        False,
        description="Refine each reference's rotation by aligning it with the source through "
        "the first pass's depth, then run again (translations kept; a correction only where it "
        "removes 4% of the photometric difference, 10% for a turn under half a degree, and no "
        "second pass where none does; from twice the default working resolution's pixels up "
        "the first pass and the search run at the default's size; where a reference turned, "
        "the depth is then multiplied by the factor, 0.89 to 1.13, under which the references "
        "match best). For poses off by about a degree (SLAM, phone AR): with the bundled model "
        "on the synthetic test split at 288x384 it takes AbsRel under 1 degree / 2 cm of error "
        "from 0.157 to 0.136, and that of correct poses from 0.112 to 0.110. The answer gives "
        "each correction's angle and the depth's factor.",
    )
    format: OutputFormat | None = Field(
        None, description="Answer format (also as ?format= or via Accept): npz, json or png."
    )
    png_output: Literal["depth", "confidence"] = Field(
        "depth",
        description="With format=png: depth (16-bit, millimetres, 0 = no depth) or confidence "
        "(16-bit, 0..65535 for 0..1).",
    )


class DepthJSONRequest(DepthOptions):
    """A depth request as JSON: images base64-encoded (JPEG or PNG, 8- or 16-bit)."""

    source: str = Field(description="The source image (whose depth is estimated), base64.")
    references: list[str] = Field(description="The reference images, base64.")


class EncodedArray(BaseModel):
    data: str = Field(description="base64 of the raw little-endian values, C order")
    shape: list[int]
    dtype: Literal["float32"] = "float32"


class ModelIdentity(BaseModel):
    id: str = Field(description="variant and the first 12 hex digits of the model file's SHA-256")
    variant: str
    weights: str
    training_data: str


class DepthJSONResponse(BaseModel):
    depth: EncodedArray = Field(description="z-depth per source pixel, in `units.depth`")
    confidence: EncodedArray = Field(description="in [0, 1], from the network's depth distribution")
    uncertainty: EncodedArray | None = Field(
        None,
        description="Laplacian scale of the depth error, in `units.depth` (models with the head)",
    )
    units: dict[str, str]
    model: ModelIdentity
    working_resolution: list[int]
    rotation_corrections_deg: list[float] | None = Field(
        None,
        description="with refine_rotations: per reference, the angle in degrees its rotation "
        "was turned by (also the X-Rotation-Corrections-Deg header)",
    )
    depth_scale_correction: float | None = Field(
        None,
        description="with refine_rotations: the factor the depth was multiplied by after the "
        "pass through the refined poses, the one under which the references best match the "
        "source (0.89 to 1.13; 1 where no reference was turned; also the "
        "X-Depth-Scale-Correction header)",
    )
    timings_ms: dict[str, float] = Field(
        description="milliseconds per stage: decode, preprocess (which includes decoding the "
        "references whose keys were not cached), geometry, queue, reference_keys (the keys of "
        "references not in the cache, for the whole batch), inference (both passes where "
        "refine_rotations ran a second), refine (the rotations' and the depth scale's searches), "
        "postprocess, encode"
    )
    warnings: list[str] = Field(
        description="anything the service changed or ignored in the request, each view whose "
        "principal point lies outside its image (intrinsics of another image size?), and each "
        "reference that cannot help (it sees under 1% of the source, or its epipolar lines are "
        "under a feature cell long: no baseline); binary answers carry them in X-Warnings, "
        "joined by '; '"
    )
    request_id: str


class Problem(BaseModel):
    """RFC 9457 problem details."""

    type: str = "about:blank"
    title: str
    status: int
    detail: str
    field: str | None = None
    view: int | None = None
    request_id: str | None = None


class ExecutionInfo(BaseModel):
    """How the model runs here (``--provider``, ``--precision``; ``auto`` resolved)."""

    path: str = Field(description="provider/precision, e.g. openvino/bf16")
    provider: str
    precision: str
    reason: str = Field(description="what was asked, and what was passed over and why")
    validated: dict | None = Field(
        description="the model's recorded validation of this path (null: fp32, or unmeasured)"
    )


class ModelInfo(BaseModel):
    id: str
    variant: str
    attention_layers: list[str]
    depth_range: list[float]
    depth_unit: str
    num_hypotheses: int
    sampling_offsets: dict[str, list[float]] = Field(
        description="per attention stage, where its epipolar sampling reads each hypothesis: "
        "feature cells across the line ([0]: the line alone; more: a band)"
    )
    trained_views: int
    training_resolution: list[int]
    default_working_resolution: list[int] = Field(
        description="[H, W] a 4:3 request runs at when it names none (other aspects: the same "
        "pixel count)"
    )
    working_resolution_choice: dict = Field(
        description="how that default was chosen at export: the candidates' AbsRel and "
        "latency (empty: the training resolution, unmeasured)"
    )
    training_data: str
    weights: str
    outputs: dict[str, str]
    execution: ExecutionInfo
    validation: dict[str, dict] = Field(
        description="reduced-precision paths measured against fp32 at export, by provider/precision"
    )
    matching_fold: dict = Field(
        description="where the export folded the attention's queries and keys to fewer channels "
        "(mvs2d-export --matching-ranks): ranks and channels per stage and the AbsRel change it "
        "measured (empty: the checkpoint's channels)"
    )


class ProtocolError(BaseModel):
    """An Open Inference Protocol error: the message names the tensor or parameter."""

    error: str
