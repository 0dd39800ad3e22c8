"""Liveness, readiness, the served model's description and Prometheus metrics."""

from typing import Annotated

from fastapi import APIRouter, Depends
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from mvs2d_contract.onnx_io import OUTPUT_MEANINGS
from service.openapi import PROBLEM
from service.schemas import ExecutionInfo, ModelInfo
from service.state import ServiceState, service_state

router = APIRouter()
State = Annotated[ServiceState, Depends(service_state)]


@router.get("/healthz", summary="The process is alive")
async def healthz() -> dict[str, str]:
    return {"status": "alive"}


@router.get("/readyz", summary="The model is loaded and warmed up", responses={503: PROBLEM})
async def readyz(state: State) -> dict[str, str]:
    state.require_ready()
    return {"status": "ready"}


@router.get("/v1/model", response_model=ModelInfo, summary="What the served model is")
async def model_info(state: State) -> ModelInfo:
    engine = state.engine
    m, choice = engine.metadata, engine.choice
    return ModelInfo(
        id=engine.model_id,
        variant=m.variant,
        attention_layers=list(m.attention_layers),
        depth_range=[m.min_depth, m.max_depth],
        depth_unit=m.depth_unit,
        num_hypotheses=m.num_hypotheses,
        sampling_offsets={
            stage: list(offsets)
            for stage, offsets in zip(m.attention_layers, m.sampling_offsets, strict=True)
        },
        trained_views=m.trained_views,
        training_resolution=list(m.training_resolution),
        default_working_resolution=list(m.default_resolution),
        working_resolution_choice=m.working_resolution,
        training_data=m.training_data,
        weights=m.weights,
        outputs={k: OUTPUT_MEANINGS[k] for k in engine.output_names},
        execution=ExecutionInfo(
            path=str(choice.path),
            provider=choice.path.provider,
            precision=choice.path.precision,
            reason=choice.reason,
            validated=choice.validation,
        ),
        validation=m.validation,
        matching_fold=m.matching_fold,
    )


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
async def prometheus(state: State) -> Response:
    state.metrics.queue_depth.set(state.queue.depth if state.queue is not None else 0)
    return Response(generate_latest(state.metrics.registry), media_type=CONTENT_TYPE_LATEST)
