"""``GET /docs``: the API reference as one plain HTML page, generated from the OpenAPI schema.

FastAPI's own ``/docs`` and ``/redoc`` load Swagger UI or ReDoc from a CDN, blank on a gateway
without internet; they are off (``create_app``), and this page lists every path and method of
``app.openapi()`` with its summary, parameters, whether it needs the token and its documented
answers, with no script, no style sheet and nothing from elsewhere. ``/openapi.json`` stays the
machine-readable schema.
"""

from __future__ import annotations

from html import escape
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse

from service.api.routes.dashboard import SECURITY_HEADERS

router = APIRouter(tags=["dashboard"])

METHODS = ("get", "post", "put", "patch", "delete")


def render_reference(schema: dict[str, Any]) -> str:
    """The HTML page of an OpenAPI ``schema`` (a dict as ``FastAPI.openapi()`` returns it)."""
    info = schema.get("info", {})
    title = escape(str(info.get("title", "API")))
    rows: list[str] = []
    for path, item in sorted(schema.get("paths", {}).items()):
        for method in METHODS:
            operation = item.get(method)
            if operation is None:
                continue
            rows.append(_operation(path, method, operation))
    return (
        "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\">"
        f"<title>{title}: API reference</title></head><body>"
        f"<h1>{title} {escape(str(info.get('version', '')))}: API reference</h1>"
        f"<p>{escape(str(info.get('description', '')))}</p>"
        "<p>Changes of state need <code>Authorization: Bearer &lt;token&gt;</code>. The schema "
        "itself: <a href=\"/openapi.json\">/openapi.json</a>. The dashboard: "
        "<a href=\"/\">/</a>.</p>" + "".join(rows) + "</body></html>")


def _operation(path: str, method: str, operation: dict[str, Any]) -> str:
    summary = escape(str(operation.get("summary", "")))
    description = escape(str(operation.get("description", "")))
    needs_token = any(
        p.get("in") == "header" and str(p.get("name", "")).lower() == "authorization"
        for p in operation.get("parameters", [])) or "401" in operation.get("responses", {})
    parameters = "".join(
        f"<li><code>{escape(str(p.get('name')))}</code> ({escape(str(p.get('in')))}"
        f"{', required' if p.get('required') else ''}): "
        f"{escape(str(p.get('description', '')))}</li>"
        for p in operation.get("parameters", []))
    body = operation.get("requestBody", {}).get("content", {}).get("application/json", {})
    body_ref = str(body.get("schema", {}).get("$ref", "")).rsplit("/", 1)[-1]
    answers = ", ".join(
        f"{escape(code)} {escape(str(answer.get('description', '')))}"
        for code, answer in sorted(operation.get("responses", {}).items()))
    return (
        f"<section><h2><code>{method.upper()} {escape(path)}</code></h2>"
        f"<p><strong>{summary}</strong>{' (needs the token)' if needs_token else ''}</p>"
        + (f"<p>{description}</p>" if description else "")
        + (f"<ul>{parameters}</ul>" if parameters else "")
        + (f"<p>Body: <code>{escape(body_ref)}</code> (JSON)</p>" if body_ref else "")
        + f"<p>Answers: {answers}</p></section>")


@router.get("/docs", response_class=HTMLResponse, include_in_schema=False)
def reference(request: Request) -> HTMLResponse:
    """The API reference page, served by this service alone."""
    return HTMLResponse(render_reference(request.app.openapi()), headers=SECURITY_HEADERS)
