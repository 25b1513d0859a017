"""One planned grasp executed and judged in MuJoCo: the half of ``server.learn.sample.validate`` that needs no torch.

:func:`execute_and_judge` runs a :class:`server.sim.grasps.ScriptedGrasp` (planned from a model's proposal by
:func:`server.learn.sample.plan_grasp`) in a scene: it closes and squeezes, then judges force closure + epsilon,
penetration, the functional parts touched and the lift test, and returns a :class:`Verdict`. The same function runs
in the serving process (``UFG_LIFT_WORKERS=0``) and in a lift worker (``server.sim.lift_jobs.judge_proposal``), so
a proposal gets the same verdict either way (MuJoCo is deterministic on one thread; a fresh
:class:`~server.sim.session.SimSession` per grasp).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from server.sim.capture import record_from_state
from server.sim.contacts import max_penetration
from server.sim.grasps import execute_grasp, judge
from server.sim.session import SimSession

__all__ = ["Verdict", "execute_and_judge"]


@dataclass
class Verdict:
    """One grasp judged in MuJoCo."""

    force_closure: bool
    epsilon: float
    penetration_m: float
    lift_passed: bool
    lift_translation_m: float
    lift_rotation_deg: float
    contacts: int
    fingers: list[str]
    parts: list[str]
    record: Any
    #: a grasp started at its joints (``ScriptedGrasp.start_q``): the hand-object interpenetration it starts with
    start_penetration_m: float = 0.0

    def to_dict(self) -> dict:
        return {
            "force_closure": self.force_closure,
            "epsilon": self.epsilon,
            "penetration_m": self.penetration_m,
            "lift_passed": self.lift_passed,
            "lift_translation_m": self.lift_translation_m,
            "lift_rotation_deg": self.lift_rotation_deg,
            "contacts": self.contacts,
            "fingers": self.fingers,
            "parts": self.parts,
            "start_penetration_m": self.start_penetration_m,
        }


def execute_and_judge(scene: Any, grasp: Any, lift_params: Any = None) -> Verdict:
    """Execute ``grasp`` (a ``ScriptedGrasp``) in ``scene`` from a fresh session and judge it."""
    run = execute_grasp(scene, grasp, session=SimSession(scene))
    quality, lift = judge(scene, run, lift_params)
    rec = record_from_state(scene, run.state, run.contacts, quality, lift, source="learned")
    return Verdict(
        bool(quality.force_closure),
        float(quality.epsilon),
        float(max_penetration(run.contacts)),
        bool(lift.passed),
        float(lift.translation_m),
        float(lift.rotation_deg),
        len(run.contacts),
        run.fingers,
        sorted({c.part for c in run.contacts if c.part}),
        rec,
        float(run.start_penetration),
    )
