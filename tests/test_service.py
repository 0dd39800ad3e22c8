"""The HTTP service against a real uvicorn on 127.0.0.1."""

import base64
import io
import json
import os
import signal
import socket
import struct
import threading
import time
import zlib
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from live_server import free_port, running_server

from mvs2d_contract.runtime import openvino_backend
from service.engine import DepthEngine, EngineOptions

from fixtures import example_query, example_views, with_exif


def jpeg_bytes() -> list[bytes]:
    return example_views()["jpegs"]


def metadata(**overrides) -> dict:
    f = example_views()
    base = {
        "intrinsics": f["K"].tolist(),
        "poses": f["poses"].tolist(),
        "pose_convention": "camera_to_world",
    }
    base.update(overrides)
    return base


def multipart(images: list[bytes], meta: dict | str):
    files = [("source", ("source.jpg", images[0], "image/jpeg"))]
    files += [
        ("references", (f"r{i}.jpg", data, "image/jpeg")) for i, data in enumerate(images[1:])
    ]
    text = meta if isinstance(meta, str) else json.dumps(meta)
    return {"files": files, "data": {"metadata": text}}


@pytest.fixture(scope="module")
def server(exported_models):
    with running_server(exported_models("scannet"), queue_size=8, max_batch=4) as (url, process):
        yield url, process


@pytest.fixture(scope="module")
def in_process(exported_models):
    engine = DepthEngine(exported_models("scannet"), EngineOptions(intra_op_threads=2))
    return engine.estimate(example_query(working_resolution=(96, 128)))


def test_depth_equals_the_engine_in_every_format(server, in_process) -> None:
    url, _ = server
    meta = metadata(working_resolution=[96, 128])
    as_json = httpx.post(f"{url}/depth", **multipart(jpeg_bytes(), meta), timeout=60)
    assert as_json.status_code == 200, as_json.text
    body = as_json.json()
    depth = np.frombuffer(base64.b64decode(body["depth"]["data"]), "<f4").reshape(
        body["depth"]["shape"]
    )
    assert depth.shape == (480, 640)
    np.testing.assert_allclose(depth, in_process.depth, atol=1e-5)
    assert body["units"]["depth"] == "m" and body["model"]["variant"] == "scannet"
    assert set(body["timings_ms"]) >= {"decode", "queue", "inference", "encode"}
    assert as_json.headers["x-request-id"] == body["request_id"]

    as_npz = httpx.post(f"{url}/depth?format=npz", **multipart(jpeg_bytes(), meta), timeout=60)
    assert as_npz.headers["content-type"] == "application/x-npz"
    arrays = np.load(io.BytesIO(as_npz.content))
    np.testing.assert_allclose(arrays["depth"], in_process.depth, atol=1e-5)
    np.testing.assert_allclose(arrays["confidence"], in_process.confidence, atol=1e-5)
    assert "inference;dur=" in as_npz.headers["server-timing"]

    as_png = httpx.post(
        f"{url}/depth", **multipart(jpeg_bytes(), dict(meta, format="png")), timeout=60
    )
    assert as_png.headers["content-type"] == "image/png"
    millimetres = cv2.imdecode(np.frombuffer(as_png.content, np.uint8), cv2.IMREAD_UNCHANGED)
    assert millimetres.dtype == np.uint16 and millimetres.shape == (480, 640)
    valid = (in_process.depth > 0) & (in_process.depth < 65.535)
    assert int(as_png.headers["x-depth-invalid-pixels"]) == int((~valid).sum())
    np.testing.assert_allclose(millimetres[valid], np.round(in_process.depth[valid] * 1000), atol=1)
    assert (millimetres[~valid] == 0).all()


def test_json_requests_with_base64_images(server, in_process) -> None:
    url, _ = server
    images = [base64.b64encode(b).decode() for b in jpeg_bytes()]
    payload = dict(metadata(working_resolution=[96, 128]), source=images[0], references=images[1:])
    response = httpx.post(
        f"{url}/depth", json=payload, headers={"accept": "application/x-npz"}, timeout=60
    )
    assert response.status_code == 200
    np.testing.assert_allclose(
        np.load(io.BytesIO(response.content))["depth"], in_process.depth, atol=1e-5
    )


def test_model_health_and_metrics(server) -> None:
    url, _ = server
    assert httpx.get(f"{url}/healthz").json() == {"status": "alive"}
    info = httpx.get(f"{url}/v1/model").json()
    assert (
        info["variant"] == "scannet"
        and info["depth_range"] == [0.3, 10.1]
        and info["trained_views"] == 3
        and info["sampling_offsets"] == {"layer2": [0.0]}
    )
    # no measured default: the training resolution
    assert info["default_working_resolution"] == info["training_resolution"]
    assert info["working_resolution_choice"] == {}
    assert info["matching_fold"] == {}  # the checkpoint's query and key channels
    # auto on a model with no recorded validation: fp32, on OpenVINO where it is installed.
    provider = "cpu" if openvino_backend()[0] is None else "openvino"
    execution = info["execution"]
    assert (execution["path"], execution["validated"], info["validation"]) == (
        f"{provider}/fp32",
        None,
        {},
    )
    assert execution["reason"].startswith("asked auto/auto")
    answer = httpx.post(f"{url}/depth", **multipart(jpeg_bytes(), metadata()), timeout=60)
    assert answer.status_code == 200  # one request of its own: the stage histograms fill
    text = httpx.get(f"{url}/metrics").text
    assert f'mvs2d_execution_path{{precision="fp32",provider="{provider}"}} 1.0' in text
    for name in (
        "mvs2d_requests_total",
        "mvs2d_stage_seconds_bucket",
        "mvs2d_batch_size_bucket",
        "mvs2d_queue_depth",
        "mvs2d_reference_cache_bytes",
    ):
        assert name in text
    reused = reference_keys_counts(text)["cache"]
    again = httpx.post(f"{url}/depth", **multipart(jpeg_bytes(), metadata()), timeout=60)
    assert again.status_code == 200  # the same references: their keys come from the cache
    assert reference_keys_counts(httpx.get(f"{url}/metrics").text)["cache"] == reused + 2

    assert 'stage="inference"' in text
    assert "/openapi.json" in httpx.get(f"{url}/docs").text


def test_a_reference_with_alpha_says_so_every_time(server) -> None:
    """A cached reference is not decoded again, but one that may carry alpha always is: every
    answer that drops its alpha says so, not only the first."""
    url, _ = server
    views = example_views()
    bgra = cv2.cvtColor(views["images"][1], cv2.COLOR_RGB2BGRA)
    images = [views["jpegs"][0], cv2.imencode(".png", bgra)[1].tobytes(), views["jpegs"][2]]
    meta = metadata(format="json", working_resolution=[96, 128])
    for _ in range(2):
        answer = httpx.post(f"{url}/depth", **multipart(images, meta), timeout=60)
        assert answer.status_code == 200
        assert answer.json()["warnings"] == ["references[0]: alpha channel ignored"]


def test_refined_rotations_are_reported(server) -> None:
    """``refine_rotations`` says how far each reference was turned (zero where no turn was worth
    a second pass) and the factor the depth was multiplied by (1 where none turned), in JSON and
    in a binary answer's headers; without it none of these appears."""
    url, _ = server
    meta = metadata(working_resolution=[96, 128], refine_rotations=True)
    body = httpx.post(f"{url}/depth", **multipart(jpeg_bytes(), meta), timeout=60).json()
    corrections = body["rotation_corrections_deg"]
    assert len(corrections) == 2 and all(0 <= a <= 2.0 for a in corrections)
    assert body["timings_ms"]["refine"] > 0
    scale = body["depth_scale_correction"]
    assert scale == 1.0 if max(corrections) == 0 else 0.8 < scale < 1.2
    png = httpx.post(f"{url}/depth?format=png", **multipart(jpeg_bytes(), meta), timeout=60)
    header = png.headers["x-rotation-corrections-deg"]
    assert [float(a) for a in header.split(",")] == pytest.approx(corrections, abs=1e-4)
    assert float(png.headers["x-depth-scale-correction"]) == pytest.approx(scale, abs=1e-4)
    plain = metadata(working_resolution=[96, 128])
    answer = httpx.post(f"{url}/depth", **multipart(jpeg_bytes(), plain), timeout=60)
    assert "rotation_corrections_deg" not in answer.json()
    assert "depth_scale_correction" not in answer.json()
    png = httpx.post(f"{url}/depth?format=png", **multipart(jpeg_bytes(), plain), timeout=60)
    assert "x-depth-scale-correction" not in png.headers


def test_an_exif_orientation_is_reported_every_time(server) -> None:
    """A JPEG's EXIF orientation is not applied; the answer says so, for the source and for a
    reference whose keys are cached on the second request (it is not decoded again)."""
    url, _ = server
    good = jpeg_bytes()
    images = [with_exif(good[0], 3, "<"), with_exif(good[1], 8, ">"), good[2]]
    meta = metadata(format="json", working_resolution=[96, 128])
    for _ in range(2):
        answer = httpx.post(f"{url}/depth", **multipart(images, meta), timeout=60)
        assert answer.status_code == 200
        assert [w.split(" (")[0] for w in answer.json()["warnings"]] == [
            "source: EXIF orientation 3",
            "references[0]: EXIF orientation 8",
        ]


def test_a_reference_that_cannot_help_is_reported(server) -> None:
    """The source sent again as a reference at its own pose (no baseline: every hypothesis lands
    on the same point) and a reference 1 km away (it sees none of the source) are named in the
    answer's warnings, in JSON and in a PNG answer's ``X-Warnings``; the good one is not."""
    url, _ = server
    views = example_views()
    poses = views["poses"]
    images = [views["jpegs"][0], views["jpegs"][0], views["jpegs"][1]]
    meta = metadata(poses=poses[[0, 0, 1]].tolist(), working_resolution=[96, 128])
    answer = httpx.post(f"{url}/depth", **multipart(images, meta), timeout=60)
    assert answer.status_code == 200
    (warning,) = answer.json()["warnings"]
    assert warning.startswith("references[0]: 0 from the source (the poses' unit)")
    assert "median 0.00 feature cells of layer2" in warning

    far = poses[2].copy()
    far[:3, 3] += 1000
    meta["poses"] = [poses[0].tolist(), poses[1].tolist(), far.tolist()]
    images = [views["jpegs"][0], views["jpegs"][1], views["jpegs"][2]]
    png = httpx.post(f"{url}/depth?format=png", **multipart(images, meta), timeout=60)
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.headers["x-warnings"].startswith("references[1]: sees 0.0% of the source")
    good = multipart(images, metadata(working_resolution=[96, 128]))
    assert "x-warnings" not in httpx.post(f"{url}/depth?format=png", **good, timeout=60).headers


def test_intrinsics_of_another_image_size_are_reported(server) -> None:
    """The sample's intrinsics doubled, as for 1280x960 images, sent with its 640x480 views:
    every view's principal point lies outside its image, and the answer says so per view."""
    url, _ = server
    doubled = example_views()["K"] * [[2], [2], [1]]
    meta = metadata(intrinsics=doubled.tolist(), working_resolution=[96, 128])
    answer = httpx.post(f"{url}/depth", **multipart(jpeg_bytes(), meta), timeout=60)
    assert answer.status_code == 200
    warnings = [w for w in answer.json()["warnings"] if w.startswith("intrinsics")]
    assert [w.split(":")[0] for w in warnings] == [f"intrinsics[{v}]" for v in range(3)]
    assert "outside the source image (640x480)" in warnings[0]


def png_header_only(width: int, height: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = (
        struct.pack(">I", len(ihdr))
        + b"IHDR"
        + ihdr
        + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    )
    return b"\x89PNG\r\n\x1a\n" + chunk


def reference_keys_counts(metrics: str) -> dict[str, float]:
    """``mvs2d_reference_keys_total`` by source, from a /metrics page."""
    counts = {}
    for line in metrics.splitlines():
        if line.startswith("mvs2d_reference_keys_total{"):
            source = line.split('source="')[1].split('"')[0]
            counts[source] = float(line.rsplit(" ", 1)[1])
    return counts


def bad_requests() -> list[tuple[str, dict, int, str]]:
    """(name, httpx.post kwargs, status, text the detail must contain)."""
    good = jpeg_bytes()
    tiny = cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))[1].tobytes()
    smallest = cv2.imencode(".png", np.zeros((32, 32, 3), np.uint8))[1].tobytes()
    meta = metadata()
    f = example_views()
    singular = f["poses"].copy()
    singular[1, :3, :3] = 0
    non_rigid = f["poses"].copy()
    non_rigid[2, 0, 1] += 0.5
    reflection = f["poses"].copy()
    reflection[0, :3, 0] *= -1
    bad_row = f["poses"].copy()
    bad_row[1, 3] = [0, 0, 1, 1]
    negative_focal = f["K"].copy()
    negative_focal[0, 0] = -500
    zero_focal = f["K"].copy()
    zero_focal[1, 1] = 0
    overflowing_focal = f["K"].copy()  # finite, but not once scaled up to the working size
    overflowing_focal[:2, :2] = np.diag([1e308, 1e308])
    far_poses = f["poses"].copy()  # finite, but not once multiplied by unit_scale
    far_poses[:, :3, 3] += 1e300
    cases = [
        (
            "corrupt jpeg",
            multipart([b"\xff\xd8\xff\xe0garbage\xff\xd9", *good[1:]], meta),
            400,
            "source",
        ),
        (
            "truncated jpeg",
            multipart([good[0][: len(good[0]) // 2], *good[1:]], meta),
            400,
            "truncated JPEG",
        ),
        (
            "undecodable reference",  # its header is sound: decoded (and refused) by the engine
            multipart(
                [good[0], good[1][: good[1].index(b"\xff\xda")] + b"\xff\xd9", good[2]], meta
            ),
            400,
            "references[0]: corrupt JPEG: could not be decoded",
        ),
        (
            "truncated reference",
            multipart([good[0], good[1], good[2][:300]], meta),
            400,
            "references[1]",
        ),
        (
            "bomb png header",
            multipart([png_header_only(30000, 30000), *good[1:]], meta),
            413,
            "900000000 pixels",
        ),
        ("gif", multipart([b"GIF89a" + b"\x00" * 20, *good[1:]], meta), 415, "not a JPEG or PNG"),
        ("empty source", multipart([b"", *good[1:]], meta), 400, "empty image"),
        (
            "8x8 reference",
            multipart([good[0], tiny, good[2]], meta),
            422,
            "references[0]: 8x8 image: each side must be at least 32 pixels",
        ),
        (
            "zero references",
            multipart(good[:1], metadata(poses=f["poses"][:1].tolist())),
            422,
            "at least one reference",
        ),
        (
            "50 references",
            multipart([good[0]] + [smallest] * 50, metadata(poses=[f["poses"][0].tolist()] * 51)),
            422,
            "50 given; at most 16",
        ),
        (
            "views mismatch",
            multipart(good, metadata(poses=f["poses"][:2].tolist())),
            422,
            "one 4x4 pose per view",
        ),
        (
            "intrinsics count",
            multipart(good, metadata(intrinsics=[f["K"].tolist()] * 2)),
            422,
            "2 matrices for 3 views",
        ),
        (
            "nan pose",
            multipart(good, json.dumps(metadata()).replace("1.0]]", "NaN]]", 1)),
            422,
            "NaN",
        ),
        ("singular pose", multipart(good, metadata(poses=singular.tolist())), 422, "poses[1]"),
        (
            "non-rigid pose",
            multipart(good, metadata(poses=non_rigid.tolist())),
            422,
            "poses[2]: rotation is not orthonormal",
        ),
        ("reflection", multipart(good, metadata(poses=reflection.tolist())), 422, "determinant"),
        ("bad last row", multipart(good, metadata(poses=bad_row.tolist())), 422, "last row"),
        (
            "negative focal",
            multipart(good, metadata(intrinsics=negative_focal.tolist())),
            422,
            "focal lengths must be > 0",
        ),
        ("zero focal", multipart(good, metadata(intrinsics=zero_focal.tolist())), 422, "fy=0"),
        (
            "overflowing focal",
            multipart(
                good,
                metadata(intrinsics=overflowing_focal.tolist(), working_resolution=[960, 1280]),
            ),
            422,
            "intrinsics[0]: overflows float64 once scaled to the 960x1280 input",
        ),
        (
            "overflowing poses",
            multipart(good, metadata(poses=far_poses.tolist(), unit_scale=1e10)),
            422,
            "poses[0]: overflows float64 once scaled by unit_scale",
        ),
        (
            "missing convention",
            multipart(good, {k: v for k, v in meta.items() if k != "pose_convention"}),
            422,
            "pose_convention",
        ),
        (
            "bad convention",
            multipart(good, metadata(pose_convention="extrinsic")),
            422,
            "pose_convention",
        ),
        ("bad axes", multipart(good, metadata(axes="unity")), 422, "axes"),
        ("zero unit scale", multipart(good, metadata(unit_scale=0)), 422, "unit_scale"),
        (
            "NaN unit scale",  # NaN > 0 is false: without the finite check it read "greater than 0"
            multipart(good, json.dumps(metadata())[:-1] + ', "unit_scale": NaN}'),
            422,
            "unit_scale: Input should be a finite number",
        ),
        (
            "unknown field",
            multipart(good, metadata(pose_conventon="world_to_camera")),
            422,
            "pose_conventon",
        ),
        (
            "unknown field, not a Python name",
            multipart(good, metadata(**{"working-resolution": [288, 384]})),
            422,
            "working-resolution: Extra inputs are not permitted",
        ),
        (
            "odd working resolution",
            multipart(good, metadata(working_resolution=[100, 128])),
            422,
            "multiple of 32",
        ),
        (
            "huge working resolution",
            multipart(good, metadata(working_resolution=[4096, 4096])),
            422,
            "working_resolution",
        ),
        (
            "boolean as a string",  # not converted, as "yes", "no" or 1 would be by default
            multipart(good, metadata(refine_rotations="no")),
            422,
            "refine_rotations: Input should be a valid boolean",
        ),
        (
            "working resolution as floats",
            multipart(good, metadata(working_resolution=[96.0, 128])),
            422,
            "working_resolution[0]: Input should be a valid integer",
        ),
        (
            "number as a string",
            multipart(good, metadata(unit_scale="0.05")),
            422,
            "unit_scale: Input should be a valid number",
        ),
        (
            "matrix entry as a boolean",
            multipart(good, json.dumps(metadata()).replace("1.0]]", "true]]", 1)),
            422,
            "intrinsics[2][2]: Input should be a valid number",
        ),
        ("poses not matrices", multipart(good, metadata(poses=[[1, 2, 3]])), 422, "poses"),
        (
            "ragged intrinsics",
            multipart(good, metadata(intrinsics=[[1, 0, 0], [0, 1]])),
            422,
            "intrinsics",
        ),
        ("junk metadata", multipart(good, "{not json"), 400, "metadata"),
        (
            "a key twice",  # json.loads would keep the last one
            multipart(good, json.dumps(meta)[:-1] + ', "unit_scale": 0.01, "unit_scale": 1}'),
            400,
            "metadata: key 'unit_scale' is given twice in one object",
        ),
        ("metadata missing", {"files": multipart(good, meta)["files"]}, 422, "metadata"),
        (
            "source missing",
            {"files": multipart(good, meta)["files"][1:], "data": {"metadata": json.dumps(meta)}},
            422,
            "source",
        ),
        (
            "two sources",
            {
                "files": multipart(good, meta)["files"]
                + [("source", ("again.jpg", good[0], "image/jpeg"))],
                "data": {"metadata": json.dumps(meta)},
            },
            422,
            "source: 2 parts; send one",
        ),
        (
            "two metadata parts",
            {
                "files": multipart(good, meta)["files"]
                + [("metadata", ("m.json", json.dumps(meta).encode(), "application/json"))],
                "data": {"metadata": json.dumps(meta)},
            },
            422,
            "metadata: 2 parts; send one",
        ),
        (
            "unknown part",
            {
                "files": multipart(good, meta)["files"] + [("extra", ("x", b"1", "text/plain"))],
                "data": {"metadata": json.dumps(meta)},
            },
            422,
            "unknown parts",
        ),
        (
            "junk json body",
            {"content": b"{junk", "headers": {"content-type": "application/json"}},
            400,
            "body",
        ),
        (
            "bad base64",
            {"json": dict(meta, source="@@@", references=["AAAA"])},
            400,
            "source: not valid base64",
        ),
        (
            "json missing references",
            {"json": dict(meta, source=base64.b64encode(good[0]).decode())},
            422,
            "references",
        ),
        (
            "text/plain",
            {"content": b"hello", "headers": {"content-type": "text/plain"}},
            415,
            "Content-Type text/plain",
        ),
        ("no content type", {"content": b"hello"}, 415, "Content-Type"),
        ("bad format", {**multipart(good, meta), "params": {"format": "tiff"}}, 422, "format"),
        (
            "option in the query",
            {**multipart(good, meta), "params": {"working_resolution": "96x128"}},
            422,
            "unknown parameters ['working_resolution']; /depth takes only format; "
            "working_resolution goes in the metadata",
        ),
        (
            "unknown query parameter",
            {**multipart(good, meta), "params": {"fromat": "png"}},
            422,
            "query: unknown parameters ['fromat']",
        ),
        (
            "formats that differ",  # the query's won silently
            {**multipart(good, dict(meta, format="json")), "params": {"format": "png"}},
            422,
            "format: ?format=png and the request's format 'json' differ; give one",
        ),
        (
            "format twice in the query",  # the last one was taken
            {**multipart(good, meta), "params": [("format", "png"), ("format", "npz")]},
            422,
            "query: format is given 2 times: ['png', 'npz']",
        ),
        (
            "oversized body",
            {"content": b"x" * (3 * 1024 * 1024), "headers": {"content-type": "application/json"}},
            413,
            "at most",
        ),
    ]
    return cases


def test_bad_requests_get_clear_4xx_and_the_server_stays_up(exported_models) -> None:
    with running_server(
        exported_models("scannet"), max_body_bytes=2 * 1024 * 1024, max_references=16
    ) as (url, _):
        cases = bad_requests()
        assert len(cases) >= 30
        for name, kwargs, status, text in cases:
            response = httpx.post(f"{url}/depth", timeout=60, **kwargs)
            assert response.status_code == status, (name, response.status_code, response.text)
            assert response.headers["content-type"].startswith("application/problem+json"), name
            problem = response.json()
            assert text in problem["detail"], (name, problem)
            assert problem["status"] == status and "Traceback" not in response.text
        ok = httpx.post(
            f"{url}/depth",
            **multipart(jpeg_bytes(), metadata(working_resolution=[96, 128])),
            timeout=60,
        )
        assert ok.status_code == 200


def test_bounded_load_with_eight_clients(exported_models) -> None:
    with running_server(exported_models("scannet"), queue_size=4, max_batch=4) as (url, _):
        request = multipart(jpeg_bytes(), metadata(working_resolution=[96, 128]))
        statuses: list[int] = []
        lock = threading.Lock()

        def client(count: int) -> None:
            with httpx.Client(timeout=120) as session:
                for _ in range(count):
                    response = session.post(f"{url}/depth?format=npz", **request)
                    with lock:
                        statuses.append(response.status_code)
                    if response.status_code == 503:
                        assert response.headers["retry-after"]
                        time.sleep(float(response.headers["retry-after"]) / 10)

        threads = [threading.Thread(target=client, args=(25,)) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert len(statuses) == 200
        assert set(statuses) <= {200, 503}
        assert statuses.count(200) >= 100
        text = httpx.get(f"{url}/metrics").text
        batches = [line for line in text.splitlines() if line.startswith("mvs2d_batch_size_count")]
        assert batches and float(batches[0].split()[-1]) < statuses.count(
            200
        )  # some requests were batched


def metric(url: str, name: str, labels: str = "") -> float:
    """One sample of the server's Prometheus text (0 where it has none yet)."""
    prefix = f"{name}{{{labels}}}" if labels else name
    for line in httpx.get(f"{url}/metrics").text.splitlines():
        if line.startswith(prefix + " "):
            return float(line.split()[-1])
    return 0.0


def wait_for(condition, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        time.sleep(0.02)


SLOW = [480, 640]
"""A working resolution whose inference takes about 0.34 s on the 2-core Intel Xeon with AMX (the
fixture model's auto path, openvino/fp32), so requests queue."""


def test_sigterm_lets_the_request_in_flight_finish(exported_models) -> None:
    with running_server(exported_models("scannet")) as (url, process):
        result = {}

        def slow_request() -> None:
            meta = metadata(working_resolution=SLOW)
            result["response"] = httpx.post(
                f"{url}/depth?format=npz", **multipart(jpeg_bytes(), meta), timeout=120
            )

        thread = threading.Thread(target=slow_request)
        thread.start()
        wait_for(lambda: metric(url, "mvs2d_batch_size_count") == 1)  # its inference started
        assert "response" not in result  # so SIGTERM arrives while it is in flight
        process.send_signal(signal.SIGTERM)
        thread.join(timeout=120)
        assert result["response"].status_code == 200
        # uvicorn drains, then re-raises the signal: the exit status says "ended by SIGTERM"
        assert process.wait(timeout=60) in (0, -signal.SIGTERM)
        assert '"status": 200' in process.log_path.read_text()


def raw_request(url: str, images: list[bytes], meta: dict) -> socket.socket:
    """Send a whole /depth request on a socket of its own and return the socket, unread."""
    request = httpx.Client().build_request("POST", f"{url}/depth", **multipart(images, meta))
    body = request.read()
    head = f"POST /depth HTTP/1.1\r\nHost: {request.url.netloc.decode()}\r\n"
    head += "".join(f"{k}: {v}\r\n" for k, v in request.headers.items() if k.lower() != "host")
    connection = socket.create_connection((request.url.host, request.url.port))
    connection.sendall(head.encode() + b"\r\n" + body)
    return connection


def timed_request(url: str, meta: dict) -> float:
    started = time.perf_counter()
    response = httpx.post(f"{url}/depth?format=npz", **multipart(jpeg_bytes(), meta), timeout=120)
    assert response.status_code == 200
    return time.perf_counter() - started


def test_requests_whose_clients_hung_up_are_never_inferred(exported_models) -> None:
    with running_server(exported_models("scannet"), queue_size=8) as (url, _):
        meta = metadata(working_resolution=SLOW)
        timed_request(url, meta)
        idle = timed_request(url, meta)
        inferred = metric(url, "mvs2d_batch_size_count")
        hung_up = [raw_request(url, jpeg_bytes(), meta) for _ in range(4)]
        # one request in inference, three waiting behind it
        wait_for(lambda: metric(url, "mvs2d_queue_depth") == 3)
        assert metric(url, "mvs2d_batch_size_count") == inferred + 1
        for connection in hung_up:
            connection.close()
        behind = timed_request(url, meta)
        print(f"idle {idle:.3f} s, after 4 hang-ups {behind:.3f} s ({behind / idle:.2f}x)")
        assert metric(url, "mvs2d_dropped_requests_total", 'reason="disconnected"') == 3
        # the one already running finished; the three queued were skipped; then ours ran
        assert metric(url, "mvs2d_batch_size_count") == inferred + 2


def test_requests_whose_callers_timed_out_are_never_inferred(exported_models) -> None:
    # 0.1 s: under a third of a SLOW inference (see SLOW), so a quicker machine still times out
    with running_server(exported_models("scannet"), request_timeout_s=0.1) as (url, _):
        statuses: list[int] = []

        def client() -> None:
            meta = metadata(working_resolution=SLOW)
            response = httpx.post(f"{url}/depth", **multipart(jpeg_bytes(), meta), timeout=120)
            statuses.append(response.status_code)
            assert "no result within 0.1 s" in response.json()["detail"]

        threads = [threading.Thread(target=client) for _ in range(3)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert statuses == [503, 503, 503]
        wait_for(lambda: metric(url, "mvs2d_dropped_requests_total", 'reason="timeout"') == 2)
        assert metric(url, "mvs2d_batch_size_count") == 1  # only the first was inferred


def test_overload_gets_200_or_503_with_retry_after_and_the_server_recovers(
    exported_models,
) -> None:
    with running_server(exported_models("scannet"), queue_size=2) as (url, _):
        # SLOW, so that 24 callers outnumber what one inference lets through on any machine
        request = multipart(jpeg_bytes(), metadata(working_resolution=SLOW))
        responses: list[httpx.Response] = []
        start = threading.Barrier(24)

        def client() -> None:
            start.wait()
            responses.append(httpx.post(f"{url}/depth?format=npz", **request, timeout=120))

        threads = [threading.Thread(target=client) for _ in range(24)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        statuses = sorted(r.status_code for r in responses)
        assert len(statuses) == 24 and set(statuses) == {200, 503}, statuses
        assert all(int(r.headers["retry-after"]) >= 1 for r in responses if r.status_code == 503)
        assert httpx.post(f"{url}/depth?format=npz", **request, timeout=120).status_code == 200


@pytest.mark.parametrize("content", [None, b"not an onnx file"])
def test_a_missing_or_corrupt_model_stops_startup(tmp_path: Path, content: bytes | None) -> None:
    import subprocess
    import sys

    path = tmp_path / "model.onnx"
    if content is not None:
        path.write_bytes(content)
    done = subprocess.run(
        [sys.executable, "-m", "service", "--model", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert done.returncode == 2
    assert f"cannot load model {path}" in done.stderr


def test_a_model_that_loads_but_cannot_run_stops_the_server(
    tmp_path: Path, exported_models
) -> None:
    """Its warm-up inference fails: the server exits 2 with the error, rather than staying alive
    and never ready."""
    import subprocess
    import sys

    import onnx
    from onnx import helper, numpy_helper

    model = onnx.load(exported_models("scannet"))
    depth = model.graph.output[0].name
    # depth now passes through a reshape to rows of 1001 values, which no H * W of multiples of 32
    # up to 2048 fills: two of 1001's factors 7, 11, 13 would have to divide H / 32 or W / 32 <= 64
    for node in model.graph.node:
        node.output[:] = [f"{o}_inner" if o == depth else o for o in node.output]
    model.graph.initializer.append(
        numpy_helper.from_array(np.array([-1, 1001], dtype=np.int64), "rows_of_1001")
    )
    model.graph.node.extend(
        [
            helper.make_node("Reshape", [f"{depth}_inner", "rows_of_1001"], ["rows"]),
            helper.make_node("Shape", [f"{depth}_inner"], ["depth_shape"]),
            helper.make_node("Reshape", ["rows", "depth_shape"], [depth]),
        ]
    )
    path = tmp_path / "cannot_run.onnx"
    onnx.save(model, path)
    done = subprocess.run(
        [sys.executable, "-m", "service", "--model", str(path), "--port", str(free_port())],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=Path(__file__).resolve().parents[1],
        env=dict(os.environ, MVS2D_PROVIDER="cpu", MVS2D_PRECISION="fp32"),
    )
    assert done.returncode == 2, done.stderr[-2000:]
    assert "the model's warm-up inference failed: " in done.stderr
    assert "Reshape" in done.stderr.strip().splitlines()[-1]  # the runtime's reason, last line


@pytest.mark.parametrize(
    ("flags", "environment", "message"),
    [
        (["--port", "70000"], {}, "port\n  Input should be less than or equal to 65535"),
        ([], {"MVS2D_MAX_WAIT_MS": "inf"}, "max_wait_ms\n  Input should be a finite number"),
        ([], {"MVS2D_REQUEST_TIMEOUT_S": "nan"}, "request_timeout_s\n  Input should be a finite"),
        (["--threads", "-1"], {}, "threads\n  Input should be greater than or equal to 0"),
    ],
)
def test_settings_out_of_range_stop_the_server(
    flags: list[str], environment: dict[str, str], message: str, capsys, monkeypatch
) -> None:
    """Exit 2 naming the setting before any model is loaded (an infinite batch wait or
    timeout was taken as it came: requests would wait forever)."""
    from service.cli import main as serve_main

    for name, value in environment.items():
        monkeypatch.setenv(name, value)
    assert serve_main([*flags, "--model", "never-read.onnx"]) == 2
    err = capsys.readouterr().err
    assert "mvs2d-serve: bad settings" in err and message in err
