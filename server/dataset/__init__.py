"""Seed dataset: functional grasp templates given to every hand through its JAM + RTJ, judged in simulation, stored
as ``source = "generated"`` grasps (``ufg dataset generate``).

Public API::

    TEMPLATES, templates_for(category), get_template(name)       # server.dataset.templates
    run_candidate(task) -> verdict dict                           # server.dataset.judge (the unit of batch work)
    make_engine("local" | "ray", workers=2) -> Engine             # server.dataset.engine
    generate(hands, objects, per_object, seed, ...) -> Summary    # server.dataset.generate
"""

from server.dataset.templates import TEMPLATES, GraspTemplate, get_template, templates_for

__all__ = ["TEMPLATES", "GraspTemplate", "get_template", "templates_for"]
