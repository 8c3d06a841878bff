"""FastAPI dependencies as `Annotated` aliases: settings, the app's state, the caller's identity."""
from __future__ import annotations

import hashlib
import hmac
from typing import Annotated

from fastapi import Depends, Request

from .errors import ApiError
from .settings import Settings, get_settings
from .state import ServiceState

__all__ = ["SettingsDep", "StateDep", "OwnerDep", "owner_of_key", "resolve_settings"]


def resolve_settings(app) -> Settings:
    """The settings an app uses: an override of get_settings (tests) wins over the cached default."""
    return app.dependency_overrides.get(get_settings, get_settings)()


async def get_state(request: Request) -> ServiceState:
    # async: a trivial dependency must not cost a threadpool hop on every request
    return request.app.state.service


def owner_of_key(key: str) -> str:
    """The owner id stored with a job: a hash of the key (the key itself is never stored)."""
    return hashlib.sha256(key.encode()).hexdigest()[:24]


async def require_key(request: Request) -> str:
    """The caller's owner id; '' when the service is open. 401 with WWW-Authenticate otherwise.

    The keys are those of the app's settings (`resolve_settings`: an override of
    `get_settings` included). async: it only compares strings, no threadpool hop needed.
    """
    settings = request.app.state.service.settings
    if not settings.api_keys:
        return ""
    auth = request.headers.get("authorization", "")
    scheme, _, key = auth.partition(" ")
    key = key.strip()
    if scheme.lower() != "bearer" or not key:
        raise ApiError(401, "unauthorized", "this service needs 'Authorization: Bearer <key>'",
                       headers={"WWW-Authenticate": 'Bearer realm="recon"'})
    if not any(hmac.compare_digest(key.encode(), k.encode()) for k in settings.api_keys):
        raise ApiError(401, "unauthorized", "unknown API key",
                       headers={"WWW-Authenticate": 'Bearer realm="recon", error="invalid_token"'})
    return owner_of_key(key)


SettingsDep = Annotated[Settings, Depends(get_settings)]
StateDep = Annotated[ServiceState, Depends(get_state)]
OwnerDep = Annotated[str, Depends(require_key)]
