"""/metrics: Prometheus exposition (jobs by state, durations, upload bytes), behind a token or a key.

Who may scrape: with RECON_METRICS_TOKEN set, only ``Authorization: Bearer <that token>``;
else, with RECON_API_KEYS set, any API key; else anyone.
"""
from __future__ import annotations

import hmac

from fastapi import APIRouter, Depends, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response

from ..deps import StateDep, require_key
from ..errors import ApiError
from ..schemas import error_responses
from ..store import StoreError

router = APIRouter(tags=["metrics"])


async def require_metrics_access(request: Request) -> None:
    """401 with WWW-Authenticate unless the caller may read /metrics (see the module's text)."""
    settings = request.app.state.service.settings
    token = settings.metrics_token
    if not token:
        await require_key(request)  # open when RECON_API_KEYS is empty too
        return
    scheme, _, given = request.headers.get("authorization", "").partition(" ")
    given = given.strip()
    if scheme.lower() != "bearer" or not given:
        raise ApiError(401, "unauthorized", "/metrics needs 'Authorization: Bearer <RECON_METRICS_TOKEN>'",
                       headers={"WWW-Authenticate": 'Bearer realm="recon"'})
    if not hmac.compare_digest(given.encode(), token.encode()):
        raise ApiError(401, "unauthorized", "wrong metrics token (RECON_METRICS_TOKEN)",
                       headers={"WWW-Authenticate": 'Bearer realm="recon", error="invalid_token"'})


def _scrape(state, accept: str) -> tuple[bytes, str]:
    healthy, _ = state.store.health()
    try:
        counts = state.store.counts() if healthy else None
    except StoreError:
        counts, healthy = None, False
    return state.metrics.exposition(counts, len(state.supervisor.running()), accept=accept, store_healthy=healthy)


@router.get("/metrics", response_class=Response, summary="Prometheus metrics",
            dependencies=[Depends(require_metrics_access)],
            responses={200: {"content": {"text/plain": {}, "application/openmetrics-text": {}},
                             "description": "Prometheus text format 0.0.4 (OpenMetrics when the Accept header "
                                            "asks for it)"},
                       **error_responses(401)})
async def metrics(request: Request, state: StateDep):
    body, content_type = await run_in_threadpool(_scrape, state, request.headers.get("accept", ""))
    return Response(body, media_type=content_type)
