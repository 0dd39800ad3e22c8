"""What the OpenAPI document says of ``/depth`` beyond what FastAPI infers: both request bodies
(multipart and JSON) and every answer's media types."""

from service.problems import PROBLEM_MEDIA_TYPE
from service.responses import NPZ_MEDIA_TYPE
from service.schemas import DepthJSONRequest, DepthJSONResponse, DepthOptions, Problem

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
