"""Repository functions (moved into a package; split by concern next)."""

from annotation_db.queries.grasps import *  # noqa: F403
from annotation_db.queries.grasps import ConflictError, NotFoundError, UserError  # noqa: F401
