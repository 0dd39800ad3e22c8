"""The depth engine: an ONNX MVS2D model run by onnxruntime (numpy only, no torch).

``DepthEngine.estimate`` takes decoded images (any size; each view may differ), intrinsics and
poses in either convention, and returns depth and confidence at the source image's size. The
steps are exposed separately (``prepare``, ``infer``, ``finish``) so that a server can batch the
inference of requests of the same shape.

A multi-view model runs as two sessions, split at the reference keys (``mvs2d_contract.onnx_io``):
each reference image's keys are computed once and kept in a bounded cache
(``service.reference_cache``), so an image that serves as a reference again costs only its
attention; one sent encoded (the HTTP layer's JPEG/PNG bytes) is not even decoded again.

A query may ask for its references' rotations to be refined (``refine_rotations``): the first
pass's depth feeds ``mvs2d_contract.rotation_refinement``, and :meth:`DepthEngine.second_pass`
prepares the head again with the refined poses (the references' keys do not depend on them). At
working resolutions of twice the model's default's pixels and more (480x640 for the bundled
model's 288x384), the first pass and the search run at the default's pixel count and the second
pass at the working resolution (``rotation_refinement.first_pass_resolution``). Where a reference
turned, :meth:`DepthEngine.finish` multiplies that pass's depth by its refined scale
(``rotation_refinement.refined_depth_scale``) and says by how much.
"""

import hashlib
import itertools
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np
import onnx
import onnxruntime as ort
from onnxruntime.capi.onnxruntime_pybind11_state import (
    Fail,
    InvalidGraph,
    InvalidProtobuf,
    RuntimeException,
)

from mvs2d_contract import (
    ContractError,
    InputError,
    as_per_view_intrinsics,
    principal_point_warnings,
    ref_from_source,
    scale_intrinsics,
    to_world_to_camera,
    validate_intrinsics,
)
from mvs2d_contract.onnx_io import (
    DEPTH_UNITS,
    check_signature,
    default_working_resolution,
    head_inputs,
    load_model,
    map_outputs,
    sampling_feed,
    sampling_names,
)
from mvs2d_contract.poses import Axes, PoseConvention
from mvs2d_contract.rotation_refinement import (
    first_pass_resolution,
    refined_depth_scale,
    refined_poses,
)
from mvs2d_contract.runtime import (
    ModelSessions,
    PathChoice,
    choose_path,
    create_sessions,
    session_options,
)
from service.images import EncodedImage, decode
from service.preprocess import (
    check_working_resolution,
    checked_image,
    resize_output,
    write_view,
)
from service.reference_cache import (
    ReferenceKeyCache,
    ReferenceKeys,
    encoded_digest,
    image_digest,
)
from service.reference_checks import reference_views, reference_warnings

GRAPH_OPTIMIZATION = {
    "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
}
EXECUTION_MODE = {
    "sequential": ort.ExecutionMode.ORT_SEQUENTIAL,
    "parallel": ort.ExecutionMode.ORT_PARALLEL,
}


@dataclass(frozen=True)
class EngineOptions:
    """onnxruntime session settings (see docs/engine.md for how the defaults were chosen)."""

    intra_op_threads: int = 0
    """Threads inside one operator; 0 = one per core."""
    inter_op_threads: int = 1
    graph_optimization: str = "all"
    execution_mode: str = "sequential"
    output_interpolation: str = "nearest"
    """How depth/confidence go back to the source size: ``nearest`` (no mixed depths at edges)
    or ``bilinear``."""
    max_references: int = 16
    warmup: bool = True
    provider: str = "auto"
    """``auto``, ``cpu`` or ``openvino`` (``mvs2d_contract.runtime``)."""
    precision: str = "auto"
    """``auto``, ``fp32``, ``bf16`` or ``int8``."""
    cache_dir: str | None = None
    """OpenVINO's compiled-model cache: a restart with the same model skips compilation."""
    reference_cache_mb: float = 256.0
    """Memory for reference keys kept between requests (``service.reference_cache``); 0: none
    kept, every reference is computed."""


@dataclass(frozen=True)
class DepthQuery:
    """One depth request as the engine takes it."""

    source: np.ndarray
    """[h, w, 3] RGB (or [h, w] grey), uint8, uint16 or float in [0, 1]."""
    references: list[np.ndarray | EncodedImage]
    """The other views, each of any size: arrays like ``source``, or JPEG/PNG bytes whose header
    was checked (``service.images.read_header``), decoded only where their keys are not cached."""
    intrinsics: np.ndarray
    """[3, 3] shared, or [V, 3, 3] one per view (source first), in pixels of each view's own
    image."""
    poses: np.ndarray
    """[V, 4, 4], source first, in ``pose_convention`` and ``axes``."""
    pose_convention: PoseConvention
    axes: Axes = "opencv"
    unit_scale: float = 1.0
    """Metres per caller unit (translations and the returned depth are in caller units)."""
    working_resolution: tuple[int, int] | None = None
    """(H, W) multiples of 32; default: the model's training pixel count at the source's
    aspect ratio."""
    refine_rotations: bool = False
    """Run twice: the references' rotations refined through the first pass's depth
    (``mvs2d_contract.rotation_refinement``), the depth then multiplied by its refined factor
    where a reference turned (``refined_depth_scale``). For poses off by about a degree; once
    where no correction is worth making, unless the first pass ran at a coarser size
    (``first_pass_resolution``)."""


@dataclass(frozen=True)
class Cameras:
    """What a refinement needs of one pass: every reference view at its resolution and the
    views' intrinsics there, and poses: for the rotations' search, the poses the first pass
    used (at the working resolution, or a coarser one: ``final``); for the depth's scale
    (``PreparedInput.scale_search``), the refined ones at the working resolution."""

    reference_views: list[np.ndarray]
    """N images [3, H, W] float32 in [0, 1]."""
    intrinsics: np.ndarray
    """[N+1, 3, 3] pixels at the views' resolution, source first."""
    ref_from_source: np.ndarray
    """[N, 4, 4] in the model's depth unit."""
    final: "FinalPass | None" = None
    """Where the first pass runs at a smaller size than the working resolution
    (``mvs2d_contract.rotation_refinement.first_pass_resolution``): the pass that follows."""


@dataclass
class PreparedInput:
    """One request at the working resolution, batch axis of 1, plus what ``finish`` needs."""

    feed: dict[str, np.ndarray]
    """The head's inputs but the reference keys: ``source`` and the sampling grids and masks."""
    references: list[ReferenceKeys | np.ndarray]
    """Per reference: its keys where the cache held them when the request was prepared, else
    its image [3, H, W] float32 at the working resolution (its keys are computed in ``infer``)."""
    reference_digests: list[bytes]
    """One per reference (``service.reference_cache.image_digest``)."""
    source_size: tuple[int, int]
    working_resolution: tuple[int, int]
    depth_scale: float
    """Caller units per model depth unit."""
    timings: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    """What limits the answer: principal points outside their images, references that cannot
    help (``service.reference_checks``)."""
    cameras: Cameras | None = None
    """Set where the query asks for refined rotations and this is a pass not yet refined: the
    first pass, and where that runs at a smaller size, the working-resolution pass it holds
    (``Cameras.final``), whose views the depth's scale search uses."""
    rotation_corrections_deg: list[float] | None = None
    """Per reference, the angle its rotation was turned by (a refined second pass)."""
    scale_search: Cameras | None = None
    """Set on a refined pass whose references were turned: its views and intrinsics and the
    refined poses, for :func:`~mvs2d_contract.rotation_refinement.refined_depth_scale`."""

    @property
    def shape_key(self) -> tuple[tuple[int, ...], ...]:
        """Requests with equal keys can share one batched inference."""
        return tuple(v.shape for v in self.feed.values())


class FinalPass(NamedTuple):
    """The pass at the working resolution after a first pass at a smaller size: its inputs
    (with the poses as given) and its views' intrinsics [N+1, 3, 3] there, to build its
    sampling again from the refined poses."""

    item: PreparedInput
    intrinsics: np.ndarray


@dataclass(frozen=True)
class _CheckedViews:
    """A request's views and cameras once checked, before any resizing."""

    source_image: np.ndarray
    source_white: float
    references: list["CheckedReference"]
    intrinsics: np.ndarray
    """[N+1, 3, 3] in pixels of each view's own image."""
    image_sizes: list[tuple[int, int]]
    """(h, w) of each view's own image, source first."""
    relative: np.ndarray | None
    """[N, 4, 4] ref_from_source in the model's unit (None: a model without references)."""


@dataclass
class DepthMaps:
    """What the engine answers for one request: depth (caller units), confidence in [0, 1]
    and, where the model has it, uncertainty (caller units), each [h, w] float32 at the source
    image's size."""

    depth: np.ndarray
    confidence: np.ndarray
    uncertainty: np.ndarray | None
    working_resolution: tuple[int, int]
    timings: dict[str, float]
    warnings: list[str] = field(default_factory=list)
    """What limits the answer: principal points outside their images, references that cannot
    help (``service.reference_checks``)."""
    rotation_corrections_deg: list[float] | None = None
    """Per reference, the angle its rotation was turned by, where the query asked to refine."""
    depth_scale_correction: float | None = None
    """Where the query asked to refine: the factor the depth was multiplied by
    (``mvs2d_contract.rotation_refinement.refined_depth_scale``; 1 where no reference turned)."""


def _batched(name: str, batch: list[PreparedInput], keys: dict[bytes, ReferenceKeys]) -> np.ndarray:
    """The head's input ``name`` for ``batch``, each request's values copied once: from its
    feed (batch axis of 1), or its references' keys stacked [len(batch), N, c, h, w]. A batch of
    one request takes its feed as it is."""
    if name in batch[0].feed:
        parts = [item.feed[name] for item in batch]
        return parts[0] if len(parts) == 1 else np.concatenate(parts)
    first = keys[batch[0].reference_digests[0]][name]
    joined = np.empty((len(batch), len(batch[0].reference_digests), *first.shape), first.dtype)
    for i, item in enumerate(batch):
        for j, digest in enumerate(item.reference_digests):
            joined[i, j] = keys[digest][name]
    return joined


class DepthEngine:
    """Loads an mvs2d ONNX model, checks it against the contract, and warms it up once."""

    def __init__(self, model_path: str | Path, options: EngineOptions | None = None) -> None:
        self.options = options or EngineOptions()
        self.path = Path(model_path)
        if not self.path.is_file():
            raise ContractError(f"model file {self.path} does not exist")
        data = self.path.read_bytes()  # read once: parsed here, hashed for the model id
        model, self.metadata = load_model(self.path, data)
        graph = model.graph
        ranks = {i.name: len(i.type.tensor_type.shape.dim) for i in graph.input}
        check_signature(ranks, [o.name for o in graph.output], self.metadata)
        self.choice: PathChoice = choose_path(
            self.metadata, self.options.provider, self.options.precision
        )
        try:
            self.sessions: ModelSessions = self._sessions(model)
        except (Fail, InvalidGraph, InvalidProtobuf, RuntimeException) as err:
            raise ContractError(
                f"model file {self.path} does not load on {self.choice.path}: {err}"
            ) from err
        del model
        self.output_names = list(map_outputs("uncertainty" in self.metadata.outputs))
        """The outputs fetched: the maps (not the matching logits)."""
        self.input_names = (
            list(head_inputs(self.metadata.attention_layers)) if self.multi_view else ["source"]
        )
        """The head session's inputs, in order."""
        self.model_id = f"{self.metadata.variant}-{hashlib.sha256(data).hexdigest()[:12]}"
        del data
        self.reference_cache = ReferenceKeyCache(int(self.options.reference_cache_mb * 2**20))
        self._unnamed = itertools.count()
        """Names of references while the cache keeps nothing (unique, so a batch never merges
        two)."""
        if self.options.warmup:
            self.warm_up()
            self.reference_cache.clear()

    @property
    def path_name(self) -> str:
        """The execution path serving, ``provider/precision`` (e.g. ``openvino/bf16``)."""
        return str(self.choice.path)

    @property
    def default_resolution_caveat(self) -> str | None:
        """Why the model's recorded default working resolution may miss its latency rule here:
        it was measured on another execution path (None where it was measured on this one, or
        not measured)."""
        choice = self.metadata.working_resolution
        if not choice or choice["path"] == self.path_name:
            return None
        height, width = choice["chosen"]
        seconds = choice["candidates"][f"{height}x{width}"]["seconds"]
        return (
            f"the default working resolution {height}x{width} was chosen on {choice['path']} "
            f"({seconds:.3f} s for a 640x480, 2-reference request, {choice['cpu']}); this server "
            f"runs {self.path_name}, which may be slower: requests that need speed can ask for "
            "a smaller working_resolution"
        )

    @property
    def multi_view(self) -> bool:
        return bool(self.metadata.attention_layers)

    def _sessions(self, model: onnx.ModelProto) -> ModelSessions:
        o = self.options
        if o.graph_optimization not in GRAPH_OPTIMIZATION:
            raise ValueError(f"graph_optimization must be one of {list(GRAPH_OPTIMIZATION)}")
        if o.execution_mode not in EXECUTION_MODE:
            raise ValueError(f"execution_mode must be one of {list(EXECUTION_MODE)}")
        if o.output_interpolation not in ("nearest", "bilinear"):
            raise ValueError("output_interpolation must be 'nearest' or 'bilinear'")
        threads = o.intra_op_threads or (os.cpu_count() or 1)
        settings = session_options(self.choice.path, threads, o.cache_dir)
        settings.inter_op_num_threads = o.inter_op_threads
        settings.graph_optimization_level = GRAPH_OPTIMIZATION[o.graph_optimization]
        settings.execution_mode = EXECUTION_MODE[o.execution_mode]
        return create_sessions(model, self.metadata, self.choice.path, settings)

    def warm_up(self) -> None:
        """One inference at the default working size, so the first request pays no start-up
        cost."""
        height, width = self.metadata.default_resolution
        views = max(2, self.metadata.trained_views) if self.multi_view else 1
        image = np.full((height, width, 3), 0.5, dtype=np.float32)
        k = np.array([[0.9 * width, 0, width / 2], [0, 0.9 * width, height / 2], [0, 0, 1]])
        poses = np.repeat(np.eye(4)[None], views, 0)
        poses[1:, 0, 3] = 0.1
        self.estimate(DepthQuery(image, [image] * (views - 1), k, poses, "world_to_camera"))

    def prepare(self, query: DepthQuery) -> PreparedInput:
        """Validate and convert one request to network inputs at the working resolution. Where
        the query refines rotations at a working resolution far above the first pass's
        (``mvs2d_contract.rotation_refinement.first_pass_resolution``), the item is that first
        pass, at the smaller size, and :meth:`second_pass` gives the one at the working
        resolution."""
        started = time.perf_counter()
        source, references, poses = query.source, query.references, query.poses
        if self.multi_view and not references:
            raise InputError("references", "this model needs at least one reference image")
        if query.refine_rotations and not self.multi_view:
            raise InputError("refine_rotations", "this model takes no references to refine")
        if len(references) > self.options.max_references:
            raise InputError(
                "references", f"{len(references)} given; at most {self.options.max_references}"
            )
        source_image, source_white = checked_image(source, "source", None)
        # An encoded reference (from the HTTP layer) is decoded only if its keys are not cached.
        checked = [
            r if isinstance(r, EncodedImage) else checked_image(r, "references", i)
            for i, r in enumerate(references)
        ]
        views = len(checked) + 1
        source_size = source_image.shape[:2]
        k = as_per_view_intrinsics(query.intrinsics, views)
        validate_intrinsics(k)
        p = np.asarray(poses, dtype=np.float64)
        if p.ndim != 3 or p.shape[0] != views:
            raise InputError(
                "poses",
                f"expected one 4x4 pose per view ({views}, source first), got {list(p.shape)}",
            )
        world_to_camera = to_world_to_camera(p, query.pose_convention, query.axes, query.unit_scale)
        per_metre = DEPTH_UNITS[self.metadata.depth_unit]
        world_to_camera[:, :3, 3] *= per_metre
        _require_finite(world_to_camera, "poses", "scaled by unit_scale to the model's unit")
        relative = None
        if self.multi_view:
            relative = ref_from_source(world_to_camera)
            _require_finite(relative, "poses", "made relative to the source", first_view=1)
        default_pixels = int(np.prod(self.metadata.default_resolution))
        size = (
            check_working_resolution(query.working_resolution)
            if query.working_resolution is not None
            else default_working_resolution(source_size, default_pixels)
        )
        request = _CheckedViews(
            source_image,
            source_white,
            checked,
            k,
            # before any image is resized: a camera that overflows needs none
            [source_size] + [_image_size(r) for r in checked],
            relative,
        )
        checked_at = time.perf_counter()
        first_size = first_pass_resolution(size, default_pixels) if query.refine_rotations else size
        depth_scale = 1.0 / (per_metre * query.unit_scale)
        item, intrinsics = self._inputs_at(request, size, depth_scale, query.refine_rotations)
        item.timings["preprocess"] += checked_at - started
        item.warnings = principal_point_warnings(k, request.image_sizes)
        if self.multi_view:
            item.warnings += self._reference_warnings(item.feed, relative, item.depth_scale)
        if first_size == size:
            return item
        first, _ = self._inputs_at(request, first_size, depth_scale, True)
        first.cameras = replace(first.cameras, final=FinalPass(item, intrinsics))
        first.timings = {name: item.timings[name] + first.timings[name] for name in item.timings}
        item.timings = {}
        return first

    def _inputs_at(
        self, request: _CheckedViews, size: tuple[int, int], depth_scale: float, refine: bool
    ) -> tuple[PreparedInput, np.ndarray]:
        """The network inputs of a checked request at working ``size`` (H, W), and the views'
        intrinsics there [N+1, 3, 3]; ``depth_scale``: caller units per model depth unit;
        ``refine``: keep what a rotation search needs (``cameras``). Timings: ``preprocess``
        (the images) and ``geometry``; no warnings (:meth:`prepare` adds those of the working
        resolution)."""
        started = time.perf_counter()
        k_resized = np.stack(
            [
                scale_intrinsics(kv, hw, size)
                for hw, kv in zip(request.image_sizes, request.intrinsics, strict=True)
            ]
        )
        _require_finite(k_resized, "intrinsics", f"scaled to the {size[0]}x{size[1]} input")
        source_view = np.empty((1, 3, *size), dtype=np.float32)
        write_view(request.source_image, request.source_white, source_view[0])
        digests, reference_inputs = [], []
        keeps = self.reference_cache.keeps
        views_kept = []  # every reference's view, where a search will refine its rotation
        for reference in request.references if self.multi_view else ():
            # Without a cache a reference needs no digest, only a name no other one has.
            name = reference_digest(reference, size) if keeps else next(self._unnamed).to_bytes(8)
            digests.append(name)
            held = self.reference_cache.get(name) if keeps else None
            if held is None or refine:
                view = np.empty((3, *size), dtype=np.float32)
                write_view(*_decoded(reference), view)
                views_kept.append(view)
                held = view if held is None else held
            reference_inputs.append(held)
        images_done = time.perf_counter()
        feed = {"source": source_view}
        if self.multi_view:
            feed |= self._sampling_feed(k_resized, request.relative, size)
        item = PreparedInput(
            feed=feed,
            references=reference_inputs,
            reference_digests=digests,
            source_size=request.source_image.shape[:2],
            working_resolution=size,
            depth_scale=depth_scale,
            timings={
                "preprocess": images_done - started,
                "geometry": time.perf_counter() - images_done,
            },
            cameras=Cameras(views_kept, k_resized, request.relative) if refine else None,
        )
        return item, k_resized

    def second_pass(
        self, item: PreparedInput, outputs: dict[str, np.ndarray]
    ) -> tuple[PreparedInput, bool]:
        """The pass after ``item``, with each reference's rotation refined through ``item``'s
        depth (``outputs``), and whether it must go through :meth:`infer`: at the working
        resolution where ``item`` ran at a smaller one (always), else ``item`` again where a
        reference was turned (where none was, the first pass's outputs stand). A pass at the
        same size reuses the first one's reference keys."""
        started = time.perf_counter()
        cameras = item.cameras
        if cameras is None:
            raise ValueError("second_pass needs a first pass prepared with refine_rotations")
        poses, angles = refined_poses(
            item.feed["source"][0],
            cameras.reference_views,
            cameras.intrinsics,
            cameras.ref_from_source,
            outputs["depth"],
        )
        final = cameras.final
        target, intrinsics = (item, cameras.intrinsics) if final is None else final
        turned = bool(np.any(angles > 0))
        feed = target.feed
        if turned:
            feed = {"source": feed["source"]} | self._sampling_feed(
                intrinsics, poses, target.working_resolution
            )
        again = final is not None or turned
        timings = dict(item.timings, refine=time.perf_counter() - started)
        if again:
            timings["first_inference"] = timings.pop("inference")
        views = target.cameras.reference_views  # a target is always prepared to be refined
        refined = replace(
            target,
            feed=feed,
            cameras=None,
            timings=timings,
            rotation_corrections_deg=angles.tolist(),
            scale_search=Cameras(views, intrinsics, poses) if turned else None,
        )
        return refined, again

    def _sampling_feed(
        self, intrinsics: np.ndarray, relative: np.ndarray, size: tuple[int, int]
    ) -> dict[str, np.ndarray]:
        """The head's grids and masks for one request: ``intrinsics`` [N+1, 3, 3] at ``size``,
        ``relative`` [N, 4, 4] ref_from_source in model units."""
        meta = self.metadata
        return sampling_feed(
            meta.attention_layers,
            meta.attention_strides,
            meta.hypotheses,
            meta.sampling_offsets,
            intrinsics[None],
            relative[None],
            size,
        )

    def _reference_warnings(
        self, feed: dict[str, np.ndarray], relative: np.ndarray, depth_scale: float
    ) -> list[str]:
        """The references that cannot help, read from the finest attention stage's sampling
        in ``feed``; ``relative`` [N, 4, 4] ref_from_source in model units."""
        meta = self.metadata
        finest = int(np.argmin(meta.attention_strides))
        stage = meta.attention_layers[finest]
        grid, outside = sampling_names(stage)
        views = reference_views(
            feed[grid][0], feed[outside][0], meta.sampling_offsets[finest].index(0.0)
        )
        baselines = np.linalg.norm(relative[:, :3, 3], axis=1) * depth_scale
        depth_range = f"{meta.min_depth:g}-{meta.max_depth:g} {meta.depth_unit}"
        return reference_warnings(views, stage, baselines, depth_range)

    def infer(self, batch: list[PreparedInput]) -> list[dict[str, np.ndarray]]:
        """Run one head session call over requests with the same ``shape_key`` (after the keys
        of the references not in the cache); per-request outputs."""
        shapes = {item.shape_key for item in batch}
        if len(shapes) != 1:
            raise ValueError(f"a batch must share one input shape, got {sorted(shapes)}")
        started = time.perf_counter()
        keys = self._reference_keys(batch)
        keys_done = time.perf_counter()
        feed = {name: _batched(name, batch, keys) for name in self.input_names}
        outputs = self.sessions.head.run(self.output_names, feed)
        done = time.perf_counter()
        for item in batch:
            if self.multi_view:
                spent = item.timings.get("reference_keys", 0.0)  # a second pass adds its own
                item.timings["reference_keys"] = spent + keys_done - started
                item.references = [keys[d] for d in item.reference_digests]  # for a second pass
            item.timings["inference"] = done - keys_done
        return [
            {name: out[i, 0] for name, out in zip(self.output_names, outputs, strict=True)}
            for i in range(len(batch))
        ]

    def _reference_keys(self, batch: list[PreparedInput]) -> dict[bytes, ReferenceKeys]:
        """The keys of every reference in ``batch`` by digest: those found when the requests
        were prepared, the others computed in one keys session call (and cached)."""
        found: dict[bytes, ReferenceKeys] = {}
        missing: dict[bytes, np.ndarray] = {}
        for item in batch:
            for digest, held in zip(item.reference_digests, item.references, strict=True):
                if isinstance(held, dict):
                    found[digest] = held
                else:
                    missing[digest] = held
        for digest in found:
            missing.pop(digest, None)
        if missing:
            computed = self.sessions.reference_keys(np.stack(list(missing.values()))[None])
            for index, digest in enumerate(missing):
                found[digest] = {name: value[0, index].copy() for name, value in computed.items()}
                self.reference_cache.put(digest, found[digest])
        return found

    def finish(self, item: PreparedInput, outputs: dict[str, np.ndarray]) -> DepthMaps:
        """Back to the source size and the caller's units, the depth first multiplied by its
        refined scale where a refined pass turned a reference (``scale_search``)."""
        started = time.perf_counter()
        timings = dict(item.timings)
        scale = 1.0
        if item.scale_search is not None:
            cameras = item.scale_search
            scale = refined_depth_scale(
                item.feed["source"][0],
                cameras.reference_views,
                cameras.intrinsics,
                cameras.ref_from_source,
                outputs["depth"],
            )
            timings["refine"] += time.perf_counter() - started
            started = time.perf_counter()
        to_caller = item.depth_scale * scale
        mode = self.options.output_interpolation
        resize = lambda name: resize_output(outputs[name], item.source_size, mode)  # noqa: E731
        uncertainty = resize("uncertainty") * to_caller if "uncertainty" in outputs else None
        result = DepthMaps(
            depth=(resize("depth") * to_caller).astype(np.float32),
            confidence=resize("confidence").astype(np.float32),
            uncertainty=None if uncertainty is None else uncertainty.astype(np.float32),
            working_resolution=item.working_resolution,
            timings=timings,
            warnings=list(item.warnings),
            rotation_corrections_deg=item.rotation_corrections_deg,
            depth_scale_correction=None if item.rotation_corrections_deg is None else scale,
        )
        if "first_inference" in result.timings:
            result.timings["inference"] += result.timings.pop("first_inference")
        result.timings["postprocess"] = time.perf_counter() - started
        return result

    def estimate(self, query: DepthQuery) -> DepthMaps:
        """Depth of one request: :meth:`prepare`, :meth:`infer` (again after
        :meth:`second_pass` where the query refines rotations and a reference turned),
        :meth:`finish`."""
        item = self.prepare(query)
        outputs = self.infer([item])[0]
        if item.cameras is not None:
            item, again = self.second_pass(item, outputs)
            if again:
                outputs = self.infer([item])[0]
        return self.finish(item, outputs)


CheckedReference = EncodedImage | tuple[np.ndarray, float]
"""A reference as :meth:`DepthEngine.prepare` holds it: still encoded, or a checked image and
its white level (``service.preprocess.checked_image``)."""


def reference_digest(reference: CheckedReference, size: tuple[int, int]) -> bytes:
    """The cache key of a reference's keys at working ``size``: of its encoded bytes, or of its
    decoded pixels."""
    if isinstance(reference, EncodedImage):
        return encoded_digest(reference.data, size)
    return image_digest(*reference, size)


def _decoded(reference: CheckedReference) -> tuple[np.ndarray, float]:
    """(image, white) of a reference, decoding an encoded one. ``service.parsing.read_views``
    leaves encoded only the images whose decoding has nothing to report, so no warning is lost."""
    if isinstance(reference, EncodedImage):
        image, _ = decode(reference)
        return checked_image(image, reference.field, reference.view)
    return reference


def _require_finite(values: np.ndarray, field: str, step: str, first_view: int = 0) -> None:
    """An :class:`InputError` naming ``field`` where finite input overflowed on the way to the
    network (a focal length near 1e308 doubled to a larger working size, say).

    Args:
        values: [V, ...] per view, the first being view ``first_view`` of the request (0, the
            source; 1 for transforms relative to the source, the references alone).
    """
    bad = ~np.isfinite(values.reshape(len(values), -1)).all(1)
    if bad.any():
        raise InputError(
            field,
            f"overflows float64 once {step}: its values are too large to be a camera's",
            int(np.argmax(bad)) + first_view,
        )


def _image_size(reference: CheckedReference) -> tuple[int, int]:
    """(h, w) of a reference's own image."""
    if isinstance(reference, EncodedImage):
        return reference.height, reference.width
    return reference[0].shape[:2]
