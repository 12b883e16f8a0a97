"""The API in this process, no server or port: its lifespan run and an httpx client on it."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import httpx
from fastapi import FastAPI

from api.app import create_app
from services.settings import Settings


@asynccontextmanager
async def api_client(settings: Settings, token: str | None = None
                     ) -> AsyncIterator[tuple[FastAPI, httpx.AsyncClient]]:
    """(app, client) for `settings`; `token` as every request's bearer token."""
    app = create_app(settings)
    headers = {"authorization": f"Bearer {token}"} if token else {}
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://api", headers=headers) as http:
            yield app, http
