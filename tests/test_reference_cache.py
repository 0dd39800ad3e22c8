"""The graph split at the reference keys, and the cache that reuses a reference's keys."""

from dataclasses import replace

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import pytest

from model_export.export import random_inputs
from mvs2d_contract import ContractError
from mvs2d_contract.onnx_io import graph_feed, load_model, map_outputs, split_graph
from mvs2d_contract.runtime import ExecutionPath, create_sessions, session_options
from service import images
from service.engine import DepthEngine, DepthQuery, EngineOptions
from service.reference_cache import ReferenceKeyCache, image_digest

from fixtures import example_views

CPU = ExecutionPath("cpu", "fp32")
SIZE = (96, 128)


def test_the_split_graph_computes_what_the_whole_graph_does(exported_models) -> None:
    model, metadata = load_model(exported_models("scannet_robust"))
    split = split_graph(model, metadata)
    assert [i.name for i in split.keys.graph.input] == ["references"]
    assert "references" not in [i.name for i in split.head.graph.input]
    assert [o.name for o in split.keys.graph.output] == [
        f"reference_keys_{stage}" for stage in ("layer2", "layer3", "layer4")
    ]
    whole = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    sessions = create_sessions(model, metadata, CPU, session_options(CPU, 2))
    feed = graph_feed(metadata, *random_inputs(3, 64, 96, seed=5))
    names = list(map_outputs(False))
    for ours, theirs in zip(sessions.run(names, feed), whole.run(names, feed), strict=True):
        np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-6)


def test_a_mono_model_has_nothing_to_split(exported_models, views) -> None:
    model, metadata = load_model(exported_models("scannet"))
    with pytest.raises(ContractError, match="has no reference keys"):
        split_graph(model, replace(metadata, attention_layers=(), variant="mono"))
    engine = DepthEngine(exported_models("mono"), EngineOptions(intra_op_threads=2))
    assert engine.sessions.keys is None
    result = engine.estimate(query(views, 0, [1, 2]))
    assert np.isfinite(result.depth).all() and engine.reference_cache.computed == 0


def test_a_graph_whose_head_reads_the_images_is_refused(exported_models) -> None:
    model, metadata = load_model(exported_models("scannet"))
    # Feed the raw references into the head: a graph that cannot run from the keys alone.
    extra = onnx.helper.make_node("ReduceMax", ["references"], ["peek"], keepdims=0)
    model.graph.node.append(extra)
    depth = next(n for n in model.graph.node if "depth" in n.output)
    depth.input.append("peek")
    with pytest.raises(ContractError, match="reads the reference images"):
        split_graph(model, metadata)


@pytest.fixture(scope="module")
def views() -> dict:
    return example_views((0, 1, 2, 3))


def query(views: dict, source: int, references: list[int], size=SIZE) -> DepthQuery:
    images, poses = views["images"], views["poses"]
    order = [source, *references]
    return DepthQuery(
        images[source],
        [images[i] for i in references],
        views["K"],
        poses[order],
        "camera_to_world",
        working_resolution=size,
    )


def engine_with_cache(exported_models, cache_mb: float) -> DepthEngine:
    options = EngineOptions(intra_op_threads=2, reference_cache_mb=cache_mb, provider="cpu")
    return DepthEngine(exported_models("scannet_robust"), options)


def test_reused_keys_give_the_depth_computed_afresh(exported_models, views) -> None:
    cached = engine_with_cache(exported_models, 64)
    fresh = engine_with_cache(exported_models, 0)
    cached.estimate(query(views, 0, [1, 2]))
    assert (cached.reference_cache.hits, cached.reference_cache.computed) == (0, 2)
    second = cached.estimate(query(views, 1, [2, 3]))  # frame 2's keys are reused
    assert (cached.reference_cache.hits, cached.reference_cache.computed) == (1, 3)
    afresh = fresh.estimate(query(views, 1, [2, 3]))
    assert len(fresh.reference_cache) == 0 and fresh.reference_cache.computed == 2
    np.testing.assert_allclose(second.depth, afresh.depth, rtol=0, atol=1e-5)
    np.testing.assert_allclose(second.confidence, afresh.confidence, rtol=0, atol=1e-5)
    # The same frames as other references of another source: still the same depth
    other = cached.estimate(query(views, 3, [2, 1]))
    alone = fresh.estimate(query(views, 3, [2, 1]))
    np.testing.assert_allclose(other.depth, alone.depth, rtol=0, atol=1e-5)


def test_keys_are_not_reused_across_sizes_or_changed_pixels(exported_models, views) -> None:
    engine = engine_with_cache(exported_models, 64)
    engine.estimate(query(views, 0, [1]))
    engine.estimate(query(views, 0, [1], size=(128, 160)))
    assert (engine.reference_cache.hits, engine.reference_cache.computed) == (0, 2)
    touched = views["images"].copy()
    touched[1, 0, 0, 0] ^= 1
    engine.estimate(query({**views, "images": touched}, 0, [1]))
    assert (engine.reference_cache.hits, engine.reference_cache.computed) == (0, 3)


def test_one_batch_computes_a_shared_new_reference_once(exported_models, views) -> None:
    engine = engine_with_cache(exported_models, 64)
    batch = [engine.prepare(query(views, 0, [2])), engine.prepare(query(views, 1, [2]))]
    outputs = engine.infer(batch)
    assert engine.reference_cache.computed == 1 and len(outputs) == 2


def test_the_cache_keeps_the_most_recent_within_its_bound() -> None:
    keys = {"reference_keys_layer2": np.zeros((4, 8, 8), np.float32)}  # 1 KiB
    cache = ReferenceKeyCache(max_bytes=2 * 1024)
    for name in (b"a", b"b"):
        cache.put(name, keys)
    assert cache.get(b"a") is not None  # a is now the most recent
    cache.put(b"c", keys)
    assert cache.get(b"b") is None and cache.get(b"a") is not None and cache.get(b"c") is not None
    assert (len(cache), cache.bytes, cache.hits, cache.computed) == (2, 2048, 3, 3)
    big = {"reference_keys_layer2": np.zeros((4, 16, 16), np.float32)}  # 4 KiB: never stored
    cache.put(b"d", big)
    assert cache.get(b"d") is None and len(cache) == 2
    nothing = ReferenceKeyCache(0)
    nothing.put(b"a", keys)
    assert (len(nothing), nothing.computed) == (0, 1)
    with pytest.raises(ValueError, match="max_bytes must be >= 0"):
        ReferenceKeyCache(-1)


def test_the_digest_names_pixels_white_level_and_size() -> None:
    image = np.zeros((4, 6, 3), np.uint8)
    base = image_digest(image, 255.0, (32, 32))
    assert image_digest(image.copy(), 255.0, (32, 32)) == base
    assert image_digest(image, 65535.0, (32, 32)) != base
    assert image_digest(image, 255.0, (32, 64)) != base
    assert image_digest(image.astype(np.uint16), 255.0, (32, 32)) != base
    assert image_digest(image.reshape(6, 4, 3), 255.0, (32, 32)) != base


def test_without_a_cache_a_batch_keeps_its_references_apart(exported_models, views) -> None:
    engine = engine_with_cache(exported_models, 0)
    batch = [engine.prepare(query(views, 0, [1])), engine.prepare(query(views, 2, [3]))]
    batched = engine.finish(batch[1], engine.infer(batch)[1])
    alone = engine.estimate(query(views, 2, [3]))
    np.testing.assert_allclose(batched.depth, alone.depth, rtol=0, atol=1e-5)
    assert len(engine.reference_cache) == 0 and engine.reference_cache.computed == 3


def test_an_encoded_reference_is_decoded_only_when_its_keys_are_missing(
    exported_models, views, monkeypatch
) -> None:
    """References sent as JPEG bytes (what the HTTP layer hands over) give the depth of the
    decoded arrays, and a reference whose keys are cached is not decoded again."""
    decoded = []
    real_decode = images.cv2.imdecode
    monkeypatch.setattr(images.cv2, "imdecode", lambda *a: decoded.append(1) or real_decode(*a))
    engine = engine_with_cache(exported_models, 64)
    as_arrays = engine_with_cache(exported_models, 0)

    def encoded(source: int, references: list[int]) -> DepthQuery:
        jpegs = [
            images.read_header(views["jpegs"][i], "references", n, 10**7)
            for n, i in enumerate(references)
        ]
        return replace(query(views, source, references), references=jpegs)

    engine.estimate(encoded(0, [1, 2]))
    assert len(decoded) == 2
    second = engine.estimate(encoded(1, [2, 3]))  # frame 2's keys are cached: only 3 is decoded
    assert len(decoded) == 3 and engine.reference_cache.hits == 1
    afresh = as_arrays.estimate(query(views, 1, [2, 3]))
    np.testing.assert_allclose(second.depth, afresh.depth, rtol=0, atol=1e-5)
    assert second.working_resolution == afresh.working_resolution


def test_an_encoded_reference_that_does_not_decode_names_itself(exported_models, views) -> None:
    """Its header passed when the request was read; the error comes when the engine decodes it
    (a miss), naming the field and the view, and the engine goes on serving."""
    engine = engine_with_cache(exported_models, 64)
    jpeg = views["jpegs"][1]
    headers_only = jpeg[: jpeg.index(b"\xff\xda")] + b"\xff\xd9"  # no scan data
    reference = images.read_header(headers_only, "references", 0, 10**7)
    with pytest.raises(images.MalformedImage, match="could not be decoded") as raised:
        engine.estimate(replace(query(views, 0, [1]), references=[reference]))
    assert (raised.value.field, raised.value.view) == ("references", 0)
    assert np.isfinite(engine.estimate(query(views, 0, [1])).depth).all()


def test_the_header_says_whether_decoding_may_find_alpha() -> None:
    """``may_have_alpha`` decides whether a reference may stay encoded (decoded later with its
    warnings unread): true wherever OpenCV's decoder finds alpha, for every PNG colour type with
    and without transparency; false for plain RGB, grey, palette and JPEG. (Grey with a tRNS
    chunk decodes without alpha: such an image is decoded at once, which costs only time.)"""
    import io

    from PIL import Image

    def png(image: Image.Image, **options: object) -> bytes:
        out = io.BytesIO()
        image.save(out, format="PNG", **options)
        return out.getvalue()

    cases = {
        "RGB": (png(Image.new("RGB", (64, 32), (1, 2, 3))), False),
        "grey": (png(Image.new("L", (64, 32), 7)), False),
        "palette": (png(Image.new("P", (64, 32), 1)), False),
        "JPEG": (cv2.imencode(".jpg", np.zeros((32, 64, 3), np.uint8))[1].tobytes(), False),
        "RGBA": (png(Image.new("RGBA", (64, 32), (1, 2, 3, 4))), True),
        "grey+alpha": (png(Image.new("LA", (64, 32), (1, 2))), True),
        "palette+tRNS": (png(Image.new("P", (64, 32), 1), transparency=1), True),
        "RGB+tRNS": (png(Image.new("RGB", (64, 32), (1, 2, 3)), transparency=(1, 2, 3)), True),
        "grey+tRNS": (png(Image.new("L", (64, 32), 7), transparency=7), True),
    }
    for name, (data, expected) in cases.items():
        header = images.read_header(data, "references", 0, 64 * 32)
        _, warnings = images.decode(header)
        assert header.may_have_alpha == expected, name
        assert header.may_have_alpha or not warnings, name
