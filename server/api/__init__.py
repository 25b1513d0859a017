"""The studio server: REST API, roles, the live keypoint stream, review and exports (FastAPI).

    from server.api import create_app, SessionRegistry
    app = create_app()            # uvicorn server.api.app:app_factory --factory

Routes and the stream protocol: ``docs/api.md``; deployment: ``docs/deployment.md``.
"""

from server.api.app import create_app
from server.api.sessions import FrameUpdate, KeypointFrame, LiveSession, SessionRegistry

__all__ = ["FrameUpdate", "KeypointFrame", "LiveSession", "SessionRegistry", "create_app"]
