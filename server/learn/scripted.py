"""A small real training set from the studio's own scripted grasps (no torch, no database).

For each hand and object, :func:`server.sim.grasps.power_grasp` at the tabled pose for the hand and object, turned
about the object's axis (``azimuth_deg``) and nudged along the fingers (``axis_x``), is executed in MuJoCo and judged
(force closure + epsilon, lift test) like any capture; the records (``server.sim.capture.record_from_state``, object
frame) are what a database stores and an export writes. Grasps that hold are the training set's accepted ones; the
others are kept as rejected.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Any

__all__ = ["DEFAULT_AZIMUTHS", "scripted_records"]

DEFAULT_AZIMUTHS: tuple[float, ...] = (0.0, 30.0, 60.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0)


def scripted_records(
    hand: str,
    objects: Sequence[str],
    azimuths: Sequence[float] = DEFAULT_AZIMUTHS,
    axis_shifts: Sequence[float] = (0.0,),
    progress: Callable[[int], None] | None = None,
) -> Iterator[tuple[Any, bool]]:
    """``(GraspRecord, held)`` for every scripted variant of ``hand`` on each of ``objects`` (``held``: force
    closure and lift test passed). ``axis_shifts``: metres added to the tabled ``axis_x``; a variant the script
    cannot place (no section to grasp) is left out."""
    from server.sim.capture import record_from_state
    from server.sim.grasps import GraspScriptError, execute_grasp, judge, power_grasp, tabled_pose
    from server.sim.scene import build_scene

    done = 0
    for obj in objects:
        scene = build_scene(hand, obj)
        pose = tabled_pose(scene)
        for shift in axis_shifts:
            for az in azimuths:
                params = dict(pose)
                params["azimuth_deg"] = float(az)
                if shift and "axis_x" in params:
                    params["axis_x"] = float(params["axis_x"]) + float(shift)
                try:
                    grasp = power_grasp(scene, **params)
                except GraspScriptError:
                    continue
                run = execute_grasp(scene, grasp)
                quality, lift = judge(scene, run)
                rec = record_from_state(
                    scene,
                    run.state,
                    run.contacts,
                    quality,
                    lift,
                    source="scripted",
                    meta={"scripted_pose": grasp.params},
                )
                done += 1
                if progress is not None:
                    progress(done)
                yield rec, bool(quality.force_closure and lift.passed)
