"""GET /operator: the operators' live alarm page (static HTML + one ES module, no data inside).

The page holds nothing but code: it asks for a subscriber token and reads `WS /v1/alarms` like any
other subscriber, so it needs no auth of its own. Its Content-Security-Policy lets it run only its
own script (connect-src also allows `ws:`/`wss:`, for browsers whose 'self' does not cover
WebSockets; the only code that runs opens this origin's socket); alarm fields are written as text,
never as HTML.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse

STATIC = Path(__file__).resolve().parent.parent / "static"
CSP = ("default-src 'none'; script-src 'self'; style-src 'unsafe-inline'; connect-src 'self' ws: wss:; "
       "base-uri 'none'; form-action 'none'; frame-ancestors 'none'")

router = APIRouter(tags=["operator"])


def _static(name: str, media_type: str) -> FileResponse:
    return FileResponse(STATIC / name, media_type=media_type,
                        headers={"Content-Security-Policy": CSP, "X-Content-Type-Options": "nosniff",
                                 "Cache-Control": "no-cache"})


# HEAD too: uptime checks and link checkers ask with it
@router.api_route("/operator", methods=["GET", "HEAD"], include_in_schema=False)
async def operator_page() -> FileResponse:
    return _static("operator.html", "text/html; charset=utf-8")


@router.api_route("/operator/operator.js", methods=["GET", "HEAD"], include_in_schema=False)
async def operator_script() -> FileResponse:
    return _static("operator.js", "text/javascript; charset=utf-8")
