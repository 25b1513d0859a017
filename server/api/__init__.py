"""The studio's HTTP and WebSocket adapter (FastAPI) on the application layer ``server.studio``: REST routes, roles,
the live keypoint stream, uploads, error replies.

    from server.api import create_app
    app = create_app()            # uvicorn --factory server.api:create_app  (`ufg serve` runs it)

Routes and the stream protocol: ``docs/api.md``; the layers: ``docs/architecture.md``; deployment:
``docs/deployment.md``.
"""

from server.api.app import create_app

__all__ = ["create_app"]
