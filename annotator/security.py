"""What keeps the annotator's server to its own page, on loopback as much as beyond it.

Bound to 127.0.0.1 the server is out of reach of other machines but not of other web
pages: any site open in the annotator's browser can make that browser talk to it.

* **DNS rebinding.** A page on ``evil.example`` re-points its own name at 127.0.0.1; its
  scripts then read ``http://evil.example:8765/api/queue`` as *same-origin*, fetch the
  videos and post labels. The only thing that tells such a request apart is its
  ``Host`` header, so every request's host is checked against the names the server was
  bound under (Starlette's ``TrustedHostMiddleware``; unknown host: 400).
* **CSRF.** A cross-origin ``<form>`` or ``fetch(..., {mode: "no-cors"})`` can still send
  a ``text/plain`` POST without reading the answer. Labels feed ``pipeline calibrate``,
  so a forged label skews the threshold. Every state-changing request must therefore be
  ``application/json`` (which no cross-origin request can send without a CORS
  preflight this server never answers), carry an ``Origin`` equal to its own host when
  it has one, and carry the per-session token that only the served page knows
  (embedded in ``index.html``; another origin cannot read it). A cookie alone would not
  do: ``SameSite`` is per *site*, and another port on the same host is the same site.
* **Framing and embedding.** ``X-Frame-Options: DENY`` / ``frame-ancestors 'none'`` stop
  click-jacking the label buttons; ``Cross-Origin-Resource-Policy: same-origin`` stops a
  foreign page from embedding ``/video/...``; the CSP allows only this server's own
  scripts, styles and media, so an injected string can never run as script.
* **Robustness.** Bodies are capped (1 MB: a label is a few dozen bytes) and answered
  413; a token that is not ASCII is simply wrong (403) rather than a ``TypeError`` in
  ``compare_digest`` (500).

Beyond loopback, every request (GETs too) also needs the random access token printed
with the URL (``?token=``, then a ``SameSite=Strict`` HttpOnly cookie), as before.

The middlewares are plain ASGI (no ``BaseHTTPMiddleware``) so file and range responses
stream through untouched.
"""
from __future__ import annotations

import json
import secrets
from collections.abc import Iterable

from starlette.datastructures import Headers, QueryParams
from starlette.middleware import Middleware
from starlette.middleware.trustedhost import TrustedHostMiddleware
from starlette.requests import cookie_parser
from starlette.responses import PlainTextResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

LOOPBACK = {"127.0.0.1", "localhost", "::1"}
LOOPBACK_HOSTS = ["127.0.0.1", "localhost", "[::1]"]  # as they appear in a Host header
WILDCARD = {"0.0.0.0", "::", ""}
MAX_BODY = 1 << 20  # 1 MB
SAFE_METHODS = {"GET", "HEAD", "OPTIONS"}
CSRF_HEADER = "x-annotator-csrf"
ACCESS_COOKIE = "annotator_token"
CSRF_PLACEHOLDER = "__ANNOTATOR_CSRF__"  # in static/index.html, replaced per session

# script-src: only /static/app.js; no inline script, no eval, no other origin.
SCRIPT_SRC = "'self'"
CSP = (f"default-src 'self'; script-src {SCRIPT_SRC}; style-src 'self'; img-src 'self' data:; "
       "media-src 'self'; connect-src 'self'; object-src 'none'; base-uri 'none'; form-action 'none'; "
       "frame-ancestors 'none'")
SECURITY_HEADERS = [
    (b"x-frame-options", b"DENY"),
    (b"content-security-policy", CSP.encode()),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),  # the access token is in the URL beyond loopback
    (b"cross-origin-resource-policy", b"same-origin"),
    (b"cross-origin-opener-policy", b"same-origin"),
]


def allowed_hosts(host: str) -> list[str]:
    """The ``Host`` names a request may carry, from the address the server is bound to.

    Loopback: the three loopback spellings (a browser may use any of them, the port is
    the same). A specific address or name: that one (IPv6 in brackets, as in a Host
    header). A wildcard bind (``0.0.0.0``, ``::``): any name, because the machine's
    names and addresses cannot be listed reliably; there every request needs the
    printed access token, which a rebinding page never has (the token cookie belongs
    to the real host name, not to the attacker's), so the host check adds nothing.
    The port is not checked: a rebinding page has to use the same port anyway.
    """
    host = host.strip().lower()
    if host in LOOPBACK:
        return list(LOOPBACK_HOSTS)
    if host in WILDCARD:
        return ["*"]
    return [f"[{host}]" if ":" in host else host]


def new_token() -> str:
    return secrets.token_urlsafe(24)


def same_token(given: object, expected: str) -> bool:
    """Constant-time comparison that treats anything but a non-empty ASCII string as
    wrong: ``secrets.compare_digest`` raises ``TypeError`` on non-ASCII ``str``, which
    would turn ``?token=é`` into a 500."""
    if not isinstance(given, str) or not given or not given.isascii():
        return False
    return secrets.compare_digest(given.encode("ascii"), expected.encode("ascii"))


async def _reject(scope: Scope, receive: Receive, send: Send, status: int, text: str) -> None:
    await PlainTextResponse(text, status, headers={"cache-control": "no-store"})(scope, receive, send)


class SecurityHeaders:
    """Adds the headers above to every response, errors included (outermost layer)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                present = {k.lower() for k, _ in message.get("headers", [])}
                message["headers"] = list(message.get("headers", [])) + [
                    (k, v) for k, v in SECURITY_HEADERS if k not in present]
            await send(message)

        await self.app(scope, receive, send_with_headers)


class AccessToken:
    """Beyond loopback: every request needs the printed token (query ``token``, header
    ``X-Annotator-Token`` or the cookie this sets on the first good request). ``None``
    (loopback) lets everything through to the checks that follow."""

    def __init__(self, app: ASGIApp, token: str | None) -> None:
        self.app, self.token = app, token

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or self.token is None:
            return await self.app(scope, receive, send)
        headers = Headers(scope=scope)
        try:
            query = QueryParams(scope.get("query_string", b"").decode("latin-1"))
        except ValueError:
            query = QueryParams("")
        cookies = cookie_parser(headers.get("cookie", ""))
        given = query.get("token") or headers.get("x-annotator-token") or cookies.get(ACCESS_COOKIE)
        if not same_token(given, self.token):
            return await _reject(scope, receive, send, 403, "forbidden: this annotator needs its access token")
        cookie = f"{ACCESS_COOKIE}={self.token}; HttpOnly; Path=/; SameSite=Strict".encode()

        async def send_with_cookie(message: Message) -> None:
            if message["type"] == "http.response.start":
                message["headers"] = list(message.get("headers", [])) + [(b"set-cookie", cookie)]
            await send(message)

        await self.app(scope, receive, send_with_cookie)


class StateChangeGuard:
    """Every request that is not GET/HEAD/OPTIONS: body at most ``max_body`` bytes (413),
    ``Origin`` (when sent) the server's own ``http://<Host>`` (403), the session's CSRF
    token in ``X-Annotator-CSRF`` (403), ``Content-Type: application/json`` (415). The
    body is read here (up to the cap, chunked or not) and replayed to the route, so a
    route never sees more than the cap. GET bodies are refused by length only."""

    def __init__(self, app: ASGIApp, csrf_token: str, max_body: int = MAX_BODY) -> None:
        self.app, self.csrf_token, self.max_body = app, csrf_token, max_body

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = Headers(scope=scope)
        length = headers.get("content-length")
        if length is not None:
            if not length.strip().isdigit():
                return await _reject(scope, receive, send, 400, "bad request: malformed Content-Length")
            if int(length) > self.max_body:
                return await _reject(scope, receive, send, 413, f"request body over {self.max_body} bytes")
        if scope["method"] in SAFE_METHODS:
            return await self.app(scope, receive, send)

        origin = headers.get("origin")
        if origin is not None and origin.lower() != f"http://{headers.get('host', '')}".lower():
            return await _reject(scope, receive, send, 403, "forbidden: cross-origin request")
        if not same_token(headers.get(CSRF_HEADER), self.csrf_token):
            return await _reject(scope, receive, send, 403, "forbidden: missing or wrong session token")
        media_type = headers.get("content-type", "").split(";")[0].strip().lower()
        if media_type != "application/json":
            return await _reject(scope, receive, send, 415, "unsupported media type: send application/json")

        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_body:
                return await _reject(scope, receive, send, 413, f"request body over {self.max_body} bytes")
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body, replayed = b"".join(chunks), False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


def parse_json_object(body: bytes, fields: Iterable[str]) -> dict | str:
    """The body as a JSON object whose ``fields`` are all strings, or the reason it is
    not (for a 400): malformed JSON, a list, ``{"id": 3}``… must never reach the label
    store as a ``TypeError``."""
    try:
        data = json.loads(body)
    except (ValueError, UnicodeDecodeError):
        return "malformed JSON body"
    if not isinstance(data, dict):
        return "the body must be a JSON object"
    for name in fields:
        if not isinstance(data.get(name), str):
            return f"field {name!r} must be a string"
    return data


def middleware(host: str, access_token: str | None, csrf_token: str) -> list[Middleware]:
    """The stack for ``Starlette(middleware=...)``, outermost first: headers on every
    answer, then the host check, the access token (beyond loopback), the state-change
    guard."""
    return [Middleware(SecurityHeaders),
            Middleware(TrustedHostMiddleware, allowed_hosts=allowed_hosts(host), www_redirect=False),
            Middleware(AccessToken, token=access_token),
            Middleware(StateChangeGuard, csrf_token=csrf_token)]
