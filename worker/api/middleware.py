"""The ASGI layers around the API: request body limits, security headers, ``HEAD`` on ``GET``.

They sit outside FastAPI's routing (:func:`worker.api.app.create_app` adds them), so they
apply to every response, also the 404 of an unknown path and the 500 of a crash.
"""

from __future__ import annotations

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from worker.api.problems import problem_response
from worker.api.uploads import UPLOAD_PATH, upload_limit_text
from worker.issues import issue

JSON_BODY_LIMIT = 1024 * 1024
"""Largest JSON request body (a job request with inline overrides is a few KiB)."""
MULTIPART_SLACK = 64 * 1024
"""Room for the multipart boundaries and form fields around an upload of the maximum size."""


class _TooLarge(Exception):
    """Raised into the app when the streamed body crossed the limit."""


class BodyLimit:
    """Refuse request bodies over a limit with 413 while they stream in, not after.

    A declared ``Content-Length`` over the limit is refused before reading anything; a body
    that turns out longer is cut off as soon as it crosses the limit. Whatever response the
    app had started to produce for the cut-off body is replaced by the 413 problem.
    """

    def __init__(self, app: ASGIApp, upload_limit: int) -> None:
        self.app = app
        self.upload_limit = upload_limit

    def _limit_for(self, path: str) -> int:
        return self.upload_limit + MULTIPART_SLACK if path == UPLOAD_PATH else JSON_BODY_LIMIT

    def _limit_text(self, path: str) -> str:
        """The limit as the message states it: the setting's value, not the value plus the
        room for the multipart framing that the body check allows."""
        if path == UPLOAD_PATH:
            return upload_limit_text(self.upload_limit)
        return f"{JSON_BODY_LIMIT} (a JSON request body)"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("method") in ("GET", "HEAD", "DELETE"):
            await self.app(scope, receive, send)
            return
        limit = self._limit_for(scope.get("path", ""))
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            await self._send_413(send, int(declared), self._limit_text(scope.get("path", "")))
            return
        seen = 0
        exceeded = False
        replaced = False

        async def counted() -> Message:
            nonlocal seen, exceeded
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    exceeded = True
                    raise _TooLarge
            return message

        async def guarded_send(message: Message) -> None:
            nonlocal replaced
            if exceeded:
                if not replaced:
                    replaced = True
                    await self._send_413(send, seen, self._limit_text(scope.get("path", "")))
                return
            await send(message)

        try:
            await self.app(scope, counted, guarded_send)
        except _TooLarge:
            if not replaced:
                await self._send_413(send, seen, self._limit_text(scope.get("path", "")))

    async def _send_413(self, send: Send, size: int, limit: str) -> None:
        response = problem_response(issue("JOB_UPLOAD_TOO_LARGE", size=f"at least {size}"
                                          if size else "more", limit=limit))
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(k.encode("latin-1"), v.encode("latin-1"))
                                for k, v in response.headers.items()]})
        await send({"type": "http.response.body", "body": response.body})


def security_headers(script_hashes: tuple[str, ...] = ()) -> dict[str, str]:
    """The headers every response carries (issue 12, item 9).

    The Content-Security-Policy lets a page run only the server's own scripts (and the inline
    scripts whose sha256 is in ``script_hashes``: the dashboard's import map), load styles,
    images and data from the server only, post forms nowhere else, and be framed by no one.
    """
    scripts = " ".join(["'self'", *(f"'sha256-{h}'" for h in script_hashes)])
    policy = ("default-src 'none'; "
              f"script-src {scripts}; "
              "style-src 'self'; "
              "img-src 'self' data: blob:; "  # the 3D view's textures, if a GLB has any
              "connect-src 'self'; "
              "font-src 'self'; "
              "manifest-src 'self'; "
              "base-uri 'none'; "
              "form-action 'self'; "
              "frame-ancestors 'none'")
    return {"Content-Security-Policy": policy,
            "X-Content-Type-Options": "nosniff",
            "X-Frame-Options": "DENY",  # frame-ancestors for browsers that predate CSP 2
            "Referrer-Policy": "no-referrer",
            "Cross-Origin-Opener-Policy": "same-origin",
            "Cross-Origin-Resource-Policy": "same-origin"}


class SecurityHeaders:
    """Add :func:`security_headers` to every response that does not set them itself."""

    def __init__(self, app: ASGIApp, headers: dict[str, str]) -> None:
        self.app = app
        self.headers = [(k.lower().encode("latin-1"), v.encode("latin-1"))
                        for k, v in headers.items()]

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                present = {k.lower() for k, _ in message.get("headers", [])}
                extra = [(k, v) for k, v in self.headers if k not in present]
                message = {**message, "headers": [*message.get("headers", []), *extra]}
            await send(message)

        await self.app(scope, receive, with_headers)


class HeadAsGet:
    """Answer ``HEAD`` on every ``GET`` route (FastAPI's routes answer only the methods they
    declare): the request runs as ``GET`` and its body is dropped, headers kept."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("method") != "HEAD":
            await self.app(scope, receive, send)
            return
        ended = False

        async def headers_only(message: Message) -> None:
            nonlocal ended
            kind = message["type"]
            if kind == "http.response.pathsend" or (  # a file sent by path: its end too
                    kind == "http.response.body" and not message.get("more_body", False)):
                if not ended:
                    ended = True
                    await send({"type": "http.response.body", "body": b"", "more_body": False})
            elif kind != "http.response.body":
                await send(message)

        await self.app({**scope, "method": "GET"}, receive, headers_only)
