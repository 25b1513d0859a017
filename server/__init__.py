"""UFG Studio: functional dexterous grasp annotation (the UniFucGrasp method).

Subpackages follow the one path data takes (see docs/architecture in README):
``human`` (K2J) -> ``retarget`` (JAM, RTJ) -> ``sim`` (MuJoCo) -> ``grasp`` (force closure) -> ``annotation_db``.
"""

__version__ = "0.1.0"
