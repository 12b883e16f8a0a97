"""Typed dependencies of the routers: settings, Redis, the share store, and bearer-token checks.

All `async def`: a sync dependency would be run in a thread pool, a thread hop per request each.

Everything lives on `app.state` (set up once in `api.app.lifespan`); the routers only ask for what
they need through these functions, so a test can build an app with its own `Settings`.
"""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from api.rate_limit import CavRateLimit
from services.ingest import ShareStore
from services.redis_client import AsyncClient
from services.settings import CavIds, Settings

_bearer = HTTPBearer(auto_error=False, description="CAV or subscriber bearer token")


async def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_redis(request: Request) -> AsyncClient:
    return request.app.state.redis


async def get_store(request: Request) -> ShareStore:
    return request.app.state.store


async def get_cav_rate(request: Request) -> CavRateLimit | None:
    return request.app.state.cav_rate  # None: HVWATCH_CAV_MAX_MESSAGES_PER_S is 0, no limit


def token_allowed(token: str | None, allowed: frozenset[str]) -> bool:
    """Constant-time membership so a token cannot be guessed from response times."""
    if not token:
        return False
    return any(hmac.compare_digest(token.encode(), candidate.encode()) for candidate in allowed)


def _check(credentials: HTTPAuthorizationCredentials | None, allowed: frozenset[str], role: str) -> str:
    if credentials is None or not credentials.credentials:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            detail=f"a {role} bearer token is required",
            headers={"WWW-Authenticate": "Bearer"},
        )
    if not token_allowed(credentials.credentials, allowed):
        raise HTTPException(status.HTTP_403_FORBIDDEN, detail=f"this token is not a {role} token")
    return credentials.credentials


async def require_cav(
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    settings: Annotated[Settings, Depends(get_app_settings)],
) -> CavIds | None:
    """The cav_ids the request's CAV token may post as (None: any), or 401/403. The routers check
    each message's cav_id against them once the body is parsed (`api.routers.shares`)."""
    token = _check(credentials, settings.cav_token_set, "CAV")
    return settings.cav_token_ids[token]  # a known token by now: the lookup leaks nothing


async def require_subscriber(
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    settings: Annotated[Settings, Depends(get_app_settings)],
) -> str:
    return _check(credentials, settings.subscriber_token_set, "subscriber")


SettingsDep = Annotated[Settings, Depends(get_app_settings)]
RedisDep = Annotated[AsyncClient, Depends(get_redis)]
StoreDep = Annotated[ShareStore, Depends(get_store)]
CavRateDep = Annotated[CavRateLimit | None, Depends(get_cav_rate)]
CavAuth = Annotated[CavIds | None, Depends(require_cav)]  # the cav_ids it may post as
SubscriberToken = Annotated[str, Depends(require_subscriber)]
