"""What the OpenAPI document says of ``/depth`` beyond what FastAPI infers: both request bodies
(multipart and JSON) and every answer's media types."""

from service.problems import PROBLEM_MEDIA_TYPE
from service.responses import NPZ_MEDIA_TYPE
from service.schemas import (
    DepthJSONRequest,
    DepthJSONResponse,
    DepthOptions,
    Problem,
    ProtocolError,
)

_IMAGE = {"type": "string", "format": "binary", "description": "JPEG or PNG, 8- or 16-bit"}
DEPTH_REQUEST = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["source", "references", "metadata"],
                    "properties": {
                        "source": _IMAGE,
                        "references": {"type": "array", "items": _IMAGE},
                        "metadata": DepthOptions.model_json_schema(),
                    },
                },
                "encoding": {"metadata": {"contentType": "application/json"}},
            },
            "application/json": {
                "schema": DepthJSONRequest.model_json_schema(
                    ref_template="#/components/schemas/{model}"
                )
            },
        },
    }
}
PROBLEM = {"model": Problem, "content": {PROBLEM_MEDIA_TYPE: {}}}
PROTOCOL_ERROR = {"model": ProtocolError}
V2_INFER_REQUEST = {
    "requestBody": {
        "required": True,
        "description": "An Open Inference Protocol request: inputs source and references (BYTES: "
        "base64 strings in JSON, raw with the binary extension), intrinsics and poses (FP32 or "
        "FP64); parameters pose_convention (required), axes, unit_scale, working_resolution "
        "('HxW'), binary_data_output.",
        "content": {"application/json": {"schema": {"type": "object"}}},
    }
}
V2_INFER_RESPONSES = {
    200: {
        "content": {"application/octet-stream": {}},
        "description": "the output tensors as JSON, or a JSON header and binary tensors "
        "(Inference-Header-Content-Length)",
    },
    400: PROTOCOL_ERROR,
    413: PROTOCOL_ERROR,
    415: PROTOCOL_ERROR,
    422: PROTOCOL_ERROR,
    503: PROTOCOL_ERROR,
}
DEPTH_RESPONSES = {
    200: {
        "model": DepthJSONResponse,
        "content": {NPZ_MEDIA_TYPE: {}, "image/png": {}},
        "description": "depth and confidence at the source image's size",
    },
    400: PROBLEM,
    413: PROBLEM,
    415: PROBLEM,
    422: PROBLEM,
    503: PROBLEM,
}
