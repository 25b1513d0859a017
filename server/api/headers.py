"""Security headers on every HTTP reply of the studio (API and the pages in ``web/``).

Every reply: ``X-Content-Type-Options: nosniff`` (a served mesh or export file is never run as a script),
``Referrer-Policy: no-referrer``, ``X-Frame-Options: DENY``. HTML pages of ``web/`` also get a
``Content-Security-Policy`` (:data:`PAGE_CSP`): scripts, styles, fonts, images and connections from the studio's own
origin only (MediaPipe's wasm needs ``'wasm-unsafe-eval'``; the pages' ``style=`` attributes need inline styles),
no plugins, no framing. The OpenAPI page ``/docs`` (Swagger UI from a CDN) is left without one. The studio sets no
cookies (the pages keep the token in ``localStorage`` and send it as a bearer header). The viser viewer is its own
server on its own port and sends its own headers.
"""

from __future__ import annotations

from urllib.parse import urlsplit

_DIRECTIVES = (
    "default-src 'self'",
    "script-src 'self' 'wasm-unsafe-eval'",
    "style-src 'self' 'unsafe-inline'",
    "img-src 'self' data: blob:",
    "media-src 'self' blob: mediastream:",
    "connect-src 'self'",
    "worker-src 'self' blob:",
    "object-src 'none'",
    "base-uri 'self'",
    "form-action 'self'",
    "frame-ancestors 'none'",
)
PAGE_CSP = "; ".join(_DIRECTIVES)
"""The Content-Security-Policy of the studio's own pages."""


def page_csp(viewer_port: int | None = None, viewer_public_url: str | None = None) -> str:
    """:data:`PAGE_CSP`, plus ``frame-src`` for the 3-D viewer when its port is given: the one-screen page
    (``web/studio.html``) embeds it, at this page's host name and the viewer's port (any host: a LAN or a docker
    host reaches the studio by another name), or at the public URL the admin configured."""
    if not viewer_port:
        return PAGE_CSP
    sources = ["'self'", f"http://*:{int(viewer_port)}", f"https://*:{int(viewer_port)}"]
    if viewer_public_url:
        u = urlsplit(viewer_public_url)
        if u.scheme in ("http", "https") and u.netloc and all(c not in u.netloc for c in " ;,'\""):
            sources.append(f"{u.scheme}://{u.netloc}")
    return PAGE_CSP + "; frame-src " + " ".join(sources)

COMMON = [
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"x-frame-options", b"DENY"),
]
NO_CSP_PREFIXES = ("/docs", "/redoc")


class SecurityHeadersMiddleware:
    """Adds :data:`COMMON` to every HTTP reply and ``csp`` (:func:`page_csp`) to HTML ones (outside ``/docs``)."""

    def __init__(self, app, csp: str = PAGE_CSP) -> None:
        self.app = app
        self.csp = csp.encode()

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        page = not str(scope.get("path", "")).startswith(NO_CSP_PREFIXES)

        async def with_headers(message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers") or [])
                present = {k.lower() for k, _ in headers}
                headers += [(k, v) for k, v in COMMON if k not in present]
                ctype = next((v for k, v in headers if k.lower() == b"content-type"), b"")
                if page and ctype.startswith(b"text/html") and b"content-security-policy" not in present:
                    headers.append((b"content-security-policy", self.csp))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, with_headers)
