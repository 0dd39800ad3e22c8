"""The Open Inference Protocol (KServe v2) for depth: request tensors to a depth request, maps to
response tensors, in the JSON form and with the binary tensor extension.

Inputs: ``source`` BYTES [1] and ``references`` BYTES [N] (encoded JPEG or PNG; in JSON, base64
strings), ``intrinsics`` FP32/FP64 [3, 3] or [N+1, 3, 3], ``poses`` FP32/FP64 [N+1, 4, 4].
Request parameters: ``pose_convention`` (required), ``axes``, ``unit_scale``,
``refine_rotations`` (bool), ``working_resolution`` ("HxW"), ``binary_data_output``. Outputs:
``depth``, ``confidence`` and, where the model has it, ``uncertainty``, FP32 [H, W].
"""

import base64
import binascii
import json
import math
import struct
from dataclasses import dataclass

import numpy as np

from service.engine import DepthMaps
from service.json_text import loads_strict
from service.problems import HTTPProblem

HEADER_LENGTH = "Inference-Header-Content-Length"
IMAGE_INPUTS = ("source", "references")
CAMERA_INPUTS = ("intrinsics", "poses")
NUMERIC = {"FP32": "<f4", "FP64": "<f8"}
PARAMETERS = (
    "pose_convention",
    "axes",
    "unit_scale",
    "refine_rotations",
    "working_resolution",
    "binary_data_output",
)


@dataclass
class InferRequest:
    """A parsed infer request: images, camera arrays, the depth options' fields, and which
    outputs to send (name -> binary)."""

    id: str | None
    source: bytes
    references: list[bytes]
    options: dict
    outputs: dict[str, bool] | None = None
    binary_outputs: bool = False


def _bad(detail: str, field_name: str | None = None, status: int = 400) -> HTTPProblem:
    return HTTPProblem(
        status, "Malformed input" if status == 400 else "Invalid input", detail, field_name
    )


def split_body(body: bytes, header_length: str | None) -> tuple[dict, bytes]:
    """(JSON header, binary tail) of a body; without the header length it is all JSON."""
    length = len(body)
    if header_length is not None:
        try:
            length = int(header_length)
        except ValueError:
            raise _bad(f"{HEADER_LENGTH}: not an integer: {header_length!r}") from None
        if not 0 <= length <= len(body):
            raise _bad(f"{HEADER_LENGTH}: {length} is outside the body's {len(body)} bytes")
    try:
        header = loads_strict(body[:length])
    except ValueError as err:  # not JSON, not UTF-8, or a key given twice
        raise _bad(f"body: the JSON header is not valid JSON: {err}") from None
    if not isinstance(header, dict):
        raise _bad("body: the JSON header must be an object")
    return header, body[length:]


def parse_infer_request(header: dict, binary: bytes) -> InferRequest:
    """The depth request a v2 infer body carries; :class:`HTTPProblem` naming the tensor or
    parameter otherwise (400 malformed, 422 invalid)."""
    inputs = header.get("inputs")
    if not isinstance(inputs, list) or not inputs:
        raise _bad("inputs: a non-empty list of tensors is required", "inputs")
    tensors: dict[str, object] = {}
    offset = 0
    for index, tensor in enumerate(inputs):
        if not isinstance(tensor, dict):
            raise _bad(f"inputs[{index}]: must be an object", "inputs")
        name = tensor.get("name")
        if name not in IMAGE_INPUTS + CAMERA_INPUTS:
            expected = ", ".join(IMAGE_INPUTS + CAMERA_INPUTS)
            raise _bad(f"inputs[{index}]: unknown tensor {name!r}; expected {expected}", "inputs")
        if name in tensors:
            raise _bad(f"{name}: given twice", name)
        values, used = _tensor(tensor, binary, offset)
        tensors[name] = values
        offset += used
    if offset != len(binary):
        raise _bad(f"body: {len(binary) - offset} bytes of binary data belong to no input")
    missing = [name for name in IMAGE_INPUTS + CAMERA_INPUTS if name not in tensors]
    if missing:
        raise _bad(f"{missing[0]}: this input is required", missing[0], 422)
    source = tensors["source"]
    if len(source) != 1:
        raise _bad(f"source: shape must be [1], got {len(source)} elements", "source", 422)
    parameters = header.get("parameters") or {}
    if not isinstance(parameters, dict):
        raise _bad("parameters: must be an object", "parameters")
    unknown = sorted(set(parameters) - set(PARAMETERS))
    if unknown:
        raise _bad(f"parameters: unknown {unknown}; expected {list(PARAMETERS)}", "parameters", 422)
    options = {key: parameters[key] for key in PARAMETERS[:4] if key in parameters}
    if "working_resolution" in parameters:
        options["working_resolution"] = _resolution(parameters["working_resolution"])
    options["intrinsics"] = tensors["intrinsics"].tolist()
    options["poses"] = tensors["poses"].tolist()
    request_id = header.get("id")
    if request_id is not None and not isinstance(request_id, str):
        raise _bad(f"id: must be a string, got {type(request_id).__name__}", "id")
    binary_outputs = parameters.get("binary_data_output", False)
    if not isinstance(binary_outputs, bool):
        raise _bad(
            f"binary_data_output: must be true or false, got {binary_outputs!r}",
            "binary_data_output",
            422,
        )
    return InferRequest(
        request_id,
        source[0],
        list(tensors["references"]),
        options,
        _requested_outputs(header.get("outputs")),
        binary_outputs,
    )


def _tensor(tensor: dict, binary: bytes, offset: int) -> tuple[object, int]:
    """A tensor's values (list of bytes for BYTES, an ndarray otherwise) and the binary bytes
    it took."""
    name, datatype, shape = tensor["name"], tensor.get("datatype"), tensor.get("shape")
    if not isinstance(shape, list) or not all(
        isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape
    ):
        raise _bad(f"{name}: shape must be a list of non-negative integers", name)
    wanted = "BYTES" if name in IMAGE_INPUTS else "FP32 or FP64"
    if (name in IMAGE_INPUTS) != (datatype == "BYTES") or (
        name in CAMERA_INPUTS and datatype not in NUMERIC
    ):
        raise _bad(f"{name}: datatype must be {wanted}, got {datatype!r}", name)
    count = math.prod(shape)
    size = _object(tensor.get("parameters"), f"{name}: parameters", name).get("binary_data_size")
    if size is not None:
        if not isinstance(size, int) or size < 0 or offset + size > len(binary):
            raise _bad(f"{name}: binary_data_size {size!r} is beyond the body", name)
        chunk = binary[offset : offset + size]
        if datatype == "BYTES":
            return _unpack_bytes(chunk, count, name), size
        itemsize = np.dtype(NUMERIC[datatype]).itemsize
        if size != count * itemsize:
            raise _bad(f"{name}: {size} bytes for shape {shape} of {datatype}", name)
        return np.frombuffer(chunk, NUMERIC[datatype]).astype(np.float64).reshape(shape), size
    if "data" not in tensor:
        raise _bad(f"{name}: give data, or binary_data_size with the binary extension", name)
    if datatype == "BYTES":
        items = tensor["data"]
        if not isinstance(items, list) or len(items) != count:
            raise _bad(f"{name}: data must be a list of {count} base64 strings", name)
        return [_base64(item, name, i) for i, item in enumerate(items)], 0
    try:
        values = np.asarray(tensor["data"], dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise _bad(f"{name}: data must be numbers", name) from None
    if values.size != count:
        raise _bad(f"{name}: {values.size} values for shape {shape}", name)
    return values.reshape(shape), 0


def _unpack_bytes(chunk: bytes, count: int, name: str) -> list[bytes]:
    """BYTES elements of the binary extension: each a little-endian uint32 length, then bytes."""
    items, position = [], 0
    while position < len(chunk):
        if position + 4 > len(chunk):
            raise _bad(f"{name}: truncated BYTES element length", name)
        (length,) = struct.unpack_from("<I", chunk, position)
        items.append(chunk[position + 4 : position + 4 + length])
        position += 4 + length
        if position > len(chunk):
            raise _bad(f"{name}: a BYTES element runs past its binary data", name)
    if len(items) != count:
        raise _bad(f"{name}: {len(items)} BYTES elements for {count} in its shape", name)
    return items


def _base64(item: object, name: str, index: int) -> bytes:
    if not isinstance(item, str):
        raise _bad(f"{name}[{index}]: must be a base64 string", name)
    try:
        return base64.b64decode(item, validate=True)
    except (binascii.Error, ValueError):
        raise _bad(f"{name}[{index}]: not valid base64", name) from None


def _resolution(value: object) -> list[int]:
    try:
        height, width = (int(v) for v in str(value).lower().split("x"))
    except ValueError:
        raise _bad(
            f"working_resolution: expected 'HxW' (e.g. '192x256'), got {value!r}",
            "working_resolution",
            422,
        ) from None
    return [height, width]


def _object(value: object, where: str, field_name: str) -> dict:
    """``value`` when it is a JSON object, ``{}`` when absent; a 400 naming ``where`` otherwise."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise _bad(f"{where}: must be an object, got {type(value).__name__}", field_name)
    return value


def _requested_outputs(outputs: object) -> dict[str, bool] | None:
    """Requested output name -> whether it goes as binary data; None: all outputs."""
    if outputs is None:
        return None
    if not isinstance(outputs, list):
        raise _bad("outputs: must be a list of objects with a name", "outputs")
    wanted = {}
    for index, output in enumerate(outputs):
        if not isinstance(output, dict) or not isinstance(output.get("name"), str):
            raise _bad(f"outputs[{index}]: must be an object with a string name", "outputs")
        parameters = _object(output.get("parameters"), f"outputs[{index}].parameters", "outputs")
        binary = parameters.get("binary_data", False)
        if not isinstance(binary, bool):
            raise _bad(
                f"outputs[{index}].parameters.binary_data: must be true or false, got {binary!r}",
                "outputs",
            )
        wanted[output["name"]] = binary
    return wanted


def check_outputs(request: InferRequest, available: list[str]) -> None:
    """A 422 naming the requested outputs the model does not give (checked before inference)."""
    unknown = sorted(set(request.outputs or {}) - set(available))
    if unknown:
        raise _bad(f"outputs: unknown {unknown}; this model gives {available}", "outputs", 422)


def output_arrays(maps: DepthMaps) -> dict[str, np.ndarray]:
    """The response tensors the maps give, by name."""
    arrays = {"depth": maps.depth, "confidence": maps.confidence}
    if maps.uncertainty is not None:
        arrays["uncertainty"] = maps.uncertainty
    return arrays


def infer_response(
    request: InferRequest, maps: DepthMaps, header: dict
) -> tuple[bytes, int | None]:
    """The response body and, with binary outputs, the JSON header's length. ``header`` holds
    model_name, model_version and parameters; the requested outputs were checked against the
    model's by :func:`check_outputs` before it ran."""
    arrays = output_arrays(maps)
    wanted = request.outputs or dict.fromkeys(arrays, request.binary_outputs)
    outputs, chunks = [], []
    for name, binary in wanted.items():
        array = np.ascontiguousarray(arrays[name], np.float32)
        tensor = {"name": name, "datatype": "FP32", "shape": list(array.shape)}
        if binary or request.binary_outputs:
            data = array.astype("<f4").tobytes()
            tensor["parameters"] = {"binary_data_size": len(data)}
            chunks.append(data)
        else:
            tensor["data"] = array.ravel().tolist()
        outputs.append(tensor)
    body = dict(header, outputs=outputs)
    if request.id is not None:
        body["id"] = request.id
    text = json.dumps(body).encode()
    if not chunks:
        return text, None
    return text + b"".join(chunks), len(text)
