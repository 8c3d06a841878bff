"""/metrics: Prometheus text exposition (jobs by state, durations, upload bytes)."""
from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import PlainTextResponse

from ..deps import StateDep
from ..metrics import CONTENT_TYPE

router = APIRouter(tags=["metrics"])


@router.get("/metrics", response_class=PlainTextResponse, summary="Prometheus metrics",
            responses={200: {"content": {"text/plain": {}}, "description": "Prometheus text format 0.0.4"}})
def metrics(state: StateDep):
    text = state.metrics.render(state.store.counts(), len(state.supervisor.running()))
    return PlainTextResponse(text, media_type=CONTENT_TYPE)
