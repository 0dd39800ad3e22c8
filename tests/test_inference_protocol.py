"""The Open Inference Protocol (KServe v2) with the real ``tritonclient[http]`` against a live
server: the same depth as ``/depth``, metadata, health, and the protocol's errors."""

import base64
import io
import json

import httpx
import numpy as np
import pytest
import tritonclient.http as triton
from live_server import running_server
from tritonclient.utils import InferenceServerException

from fixtures import example_views

WORKING = "96x128"


@pytest.fixture(scope="module")
def server(exported_models):
    with running_server(exported_models("scannet"), provider="cpu", precision="fp32") as (url, _):
        yield url


def v2_inputs(binary: bool, poses: np.ndarray | None = None, datatype: str = "FP64") -> list:
    """The sample's three views as infer inputs: raw JPEG bytes with the binary extension,
    base64 strings in the JSON form."""
    views = example_views()
    jpegs = views["jpegs"] if binary else [base64.b64encode(j) for j in views["jpegs"]]
    arrays = {
        "source": np.array(jpegs[:1], dtype=np.object_),
        "references": np.array(jpegs[1:], dtype=np.object_),
        "intrinsics": views["K"].astype(np.float64 if datatype == "FP64" else np.float32),
        "poses": (views["poses"] if poses is None else poses).astype(np.float64),
    }
    inputs = []
    for name, array in arrays.items():
        kind = (
            "BYTES"
            if array.dtype == np.object_
            else ("FP64" if array.dtype == np.float64 else "FP32")
        )
        tensor = triton.InferInput(name, list(array.shape), kind)
        tensor.set_data_from_numpy(array, binary_data=binary)
        inputs.append(tensor)
    return inputs


def depth_endpoint(url: str) -> np.ndarray:
    views = example_views()
    meta = {"intrinsics": views["K"].tolist(), "poses": views["poses"].tolist()}
    meta |= {"pose_convention": "camera_to_world", "working_resolution": [96, 128]}
    files = [("source", ("s.jpg", views["jpegs"][0], "image/jpeg"))]
    files += [
        ("references", (f"r{i}.jpg", j, "image/jpeg")) for i, j in enumerate(views["jpegs"][1:])
    ]
    answer = httpx.post(
        f"{url}/depth?format=npz", files=files, data={"metadata": json.dumps(meta)}, timeout=60
    )
    assert answer.status_code == 200, answer.text
    return np.load(io.BytesIO(answer.content))["depth"]


PARAMETERS = {"pose_convention": "camera_to_world", "working_resolution": WORKING}


@pytest.mark.parametrize("binary", [True, False], ids=["binary extension", "JSON tensors"])
def test_v2_depth_equals_depth(server, binary: bool) -> None:
    client = triton.InferenceServerClient(server.removeprefix("http://"), network_timeout=120)
    outputs = [
        triton.InferRequestedOutput(name, binary_data=binary) for name in ("depth", "confidence")
    ]
    result = client.infer("mvs2d", v2_inputs(binary), outputs=outputs, parameters=PARAMETERS)
    depth = result.as_numpy("depth")
    assert depth.dtype == np.float32 and depth.shape == (480, 640)
    np.testing.assert_allclose(depth, depth_endpoint(server), rtol=1e-3)
    confidence = result.as_numpy("confidence")
    assert confidence.shape == (480, 640) and 0 <= confidence.min() <= confidence.max() <= 1
    response = result.get_response()
    assert (
        response["model_name"] == "mvs2d"
        and response["parameters"]["working_resolution"] == WORKING
    )


def test_refined_rotations_are_a_response_parameter(server) -> None:
    client = triton.InferenceServerClient(server.removeprefix("http://"), network_timeout=120)
    result = client.infer(
        "mvs2d", v2_inputs(True), parameters={**PARAMETERS, "refine_rotations": True}
    )
    corrections = result.get_response()["parameters"]["rotation_corrections_deg"].split(",")
    assert len(corrections) == 2 and all(0 <= float(a) <= 2.0 for a in corrections)
    scale = result.get_response()["parameters"]["depth_scale_correction"]
    assert scale == 1.0 if max(map(float, corrections)) == 0 else 0.8 < scale < 1.2
    plain = client.infer("mvs2d", v2_inputs(True), parameters=PARAMETERS).get_response()
    assert "rotation_corrections_deg" not in plain["parameters"]
    assert "depth_scale_correction" not in plain["parameters"]


def test_metadata_and_health(server) -> None:
    client = triton.InferenceServerClient(server.removeprefix("http://"))
    assert client.is_server_live() and client.is_server_ready() and client.is_model_ready("mvs2d")
    assert "binary_tensor_data" in client.get_server_metadata()["extensions"]
    metadata = client.get_model_metadata("mvs2d")
    inputs = {t["name"]: (t["datatype"], t["shape"]) for t in metadata["inputs"]}
    assert inputs == {
        "source": ("BYTES", [1]),
        "references": ("BYTES", [-1]),
        "intrinsics": ("FP64", [-1, 3, 3]),
        "poses": ("FP64", [-1, 4, 4]),
    }
    assert [t["name"] for t in metadata["outputs"]] == ["depth", "confidence"]
    assert metadata["versions"][0].startswith("scannet-")


def test_errors_are_the_protocols_with_the_depth_status(server) -> None:
    client = triton.InferenceServerClient(server.removeprefix("http://"))
    with pytest.raises(InferenceServerException, match="pose_convention") as missing:
        client.infer("mvs2d", v2_inputs(True), parameters={"working_resolution": WORKING})
    assert missing.value.status() == "422"
    views = example_views()
    with pytest.raises(InferenceServerException, match="poses") as short:
        client.infer("mvs2d", v2_inputs(True, poses=views["poses"][:2]), parameters=PARAMETERS)
    assert short.value.status() == "422"
    with pytest.raises(InferenceServerException, match="intrinsics: datatype must be FP32 or FP64"):
        tensor = triton.InferInput("intrinsics", [3, 3], "INT32")
        tensor.set_data_from_numpy(np.eye(3, dtype=np.int32))
        client.infer(
            "mvs2d", [*v2_inputs(True)[:2], tensor, v2_inputs(True)[3]], parameters=PARAMETERS
        )
    # the body is the protocol's, and the status that of /depth for the same fault
    body = {"inputs": [{"name": "source", "datatype": "BYTES", "shape": [1], "data": ["!!"]}]}
    answer = httpx.post(f"{server}/v2/models/mvs2d/infer", json=body, timeout=30)
    assert answer.status_code == 400 and answer.json() == {"error": "source[0]: not valid base64"}
    broken = httpx.post(f"{server}/v2/models/mvs2d/infer", content=b"{", timeout=30)
    assert broken.status_code == 400 and "not valid JSON" in broken.json()["error"]
    twice = b'{"inputs": [], "inputs": []}'  # json.loads would keep the last one
    doubled = httpx.post(f"{server}/v2/models/mvs2d/infer", content=twice, timeout=30)
    assert doubled.status_code == 400
    assert "key 'inputs' is given twice in one object" in doubled.json()["error"]
    assert httpx.get(f"{server}/healthz").status_code == 200  # still serving


def json_body(**changes: object) -> dict:
    """The sample as a valid JSON-form infer body, with top-level keys replaced by ``changes``
    and, for ``tensor_parameters``, the intrinsics tensor's parameters."""
    views = example_views()
    images = [base64.b64encode(j).decode() for j in views["jpegs"]]
    inputs = [
        {"name": "source", "datatype": "BYTES", "shape": [1], "data": images[:1]},
        {"name": "references", "datatype": "BYTES", "shape": [2], "data": images[1:]},
        {"name": "intrinsics", "datatype": "FP64", "shape": [3, 3], "data": views["K"].tolist()},
        {"name": "poses", "datatype": "FP64", "shape": [3, 4, 4], "data": views["poses"].tolist()},
    ]
    if "tensor_parameters" in changes:
        inputs[2]["parameters"] = changes.pop("tensor_parameters")
    return {"inputs": inputs, "parameters": PARAMETERS} | changes


@pytest.mark.parametrize(
    ("changes", "status", "message"),
    [
        ({"tensor_parameters": "binary"}, 400, "intrinsics: parameters: must be an object"),
        ({"outputs": [{"name": "depth", "parameters": 3}]}, 400, "outputs[0].parameters: must"),
        ({"outputs": [{"name": ["depth"]}]}, 400, "outputs[0]: must be an object with a string"),
        (
            {"outputs": [{"name": "depth", "parameters": {"binary_data": "yes"}}]},
            400,
            "outputs[0].parameters.binary_data: must be true or false",
        ),
        (
            {"parameters": PARAMETERS | {"binary_data_output": "true"}},
            422,
            "binary_data_output: must be true or false, got 'true'",
        ),
        ({"id": {"run": 1}}, 400, "id: must be a string, got dict"),
        ({"outputs": [{"name": "normals"}]}, 422, "outputs: unknown ['normals']"),
    ],
    ids=[
        "tensor parameters",
        "output parameters",
        "output name",
        "binary_data",
        "binary_data_output",
        "id",
        "unknown output",
    ],
)
def test_malformed_fields_are_named_and_never_inferred(server, changes, status, message) -> None:
    def inferences() -> float:
        text = httpx.get(f"{server}/metrics").text
        return sum(
            float(line.split()[-1])
            for line in text.splitlines()
            if line.startswith('mvs2d_stage_seconds_count{stage="inference"}')
        )

    assert (
        httpx.post(f"{server}/v2/models/mvs2d/infer", json=json_body(), timeout=60).status_code
        == 200
    )
    before = inferences()
    answer = httpx.post(f"{server}/v2/models/mvs2d/infer", json=json_body(**changes), timeout=60)
    assert answer.status_code == status, answer.text
    assert message in answer.json()["error"]
    assert inferences() == before > 0
