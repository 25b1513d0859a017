"""Functional-part edits made outside the server reach its live sessions: a watcher of the objects' ``object.toml``.

``PUT /api/objects/{name}/parts/{part}`` tells the live sessions at once. ``ufg objects part NAME --set ...`` runs in
another process and rewrites ``object.toml`` on disk; without this watcher, sessions already open on that object
labelled their contacts with the old parts until they were restarted. Every ``period_s`` seconds (``UFG_PARTS_WATCH_S``,
2 by default, 0 = off) the watcher stats the ``object.toml`` of each imported object a live session uses (one
``stat`` per object: nothing is read while nothing changed) and, when the file changed, re-reads it and hands the
sessions its parts (:meth:`server.studio.sessions.SessionRegistry.refresh_object_parts`: labels, not physics; the
viewer redraws the boxes; cached review scenes are dropped). A file whose object ``version`` differs from the one
the sessions compiled (the object was re-imported: other meshes) is not applied to them: its parts may not fit the
old geometry; those sessions keep theirs until they restart. Bundled objects are generated, never edited in place.

Public: :class:`PartsWatcher`.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

from server.studio.periodic import Periodic

if TYPE_CHECKING:
    from server.objects.description import ObjectDescription
    from server.studio.sessions import SessionRegistry

log = logging.getLogger("ufg.parts")

Stamp = tuple[int, int]  # (st_mtime_ns, st_size) of an object.toml


def parts_key(description: ObjectDescription) -> dict[str, dict]:
    """An object description's functional parts, comparable (``FunctionalRegion.to_dict`` by name)."""
    return {name: r.to_dict() for name, r in (getattr(description, "functional_parts", None) or {}).items()}


def _stamp(path: Path) -> Stamp | None:
    try:
        st = path.stat()
    except OSError:
        return None  # removed (ufg objects remove --force): the sessions keep what they have
    return st.st_mtime_ns, st.st_size


class PartsWatcher(Periodic):
    """Poll the ``object.toml`` of the objects ``sessions`` (a ``SessionRegistry``) use; ``start()`` / ``stop()``;
    :meth:`check` runs one pass now (what the thread does each period) and returns the objects it refreshed."""

    thread_name = "ufg-parts-watch"
    failure = "checking the objects' functional parts failed"

    def __init__(self, sessions: SessionRegistry, period_s: float = 2.0) -> None:
        super().__init__(period_s)
        self.sessions = sessions
        self._seen: dict[str, Stamp | None] = {}  # object name -> stamp of the file last compared

    def check(self) -> list[str]:
        """Compare each used imported object's ``object.toml`` with its live sessions' parts; refresh those that
        differ. Returns the names of the objects whose sessions got new parts."""
        in_use: dict[str, ObjectDescription] = {}
        for live in self.sessions.list():
            desc = live.pipeline.scene.object_description
            if desc is not None and not getattr(desc, "bundled", False) and getattr(desc, "root", None):
                in_use.setdefault(live.object, desc)
        for name in list(self._seen):
            if name not in in_use:
                del self._seen[name]  # no session on it any more: compare afresh when one opens
        refreshed = []
        for name, desc in in_use.items():
            stamp = _stamp(Path(desc.root) / "object.toml")
            if stamp is None or self._seen.get(name) == stamp:
                continue
            self._seen[name] = stamp
            try:
                # lazy: importing server.objects loads MuJoCo (its mjcf module), which only a changed object needs
                from server.objects import load_object

                fresh = load_object(name)
            except Exception as exc:  # noqa: BLE001 (half-written or broken by hand: keep the parts in use)
                log.warning("object %s: object.toml not re-read (%s); its sessions keep their parts", name, exc)
                continue
            if parts_key(fresh) == parts_key(desc):
                continue
            if int(fresh.version) != int(desc.version):
                log.warning("object %s was re-imported (version %s -> %s): its live sessions keep their parts "
                            "until they restart", name, desc.version, fresh.version)
                continue
            told = self.sessions.refresh_object_parts(fresh)
            refreshed.append(name)
            log.info("object %s: new functional parts %s given to %d live session(s)", name,
                     sorted(fresh.functional_parts), told)
        return refreshed
