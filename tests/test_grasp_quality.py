"""Grasp quality on known cases: friction cones, wrenches, force closure, epsilon, invariances, bad input."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from server.errors import UserError
from server.grasp import (
    GraspInputError,
    contact_wrenches,
    evaluate,
    friction_cone_forces,
    hull_closure,
    hull_force_closure,
    lp_force_closure,
    plain_hull_closure,
    plain_hull_force_closure,
    tangent_basis,
)

RADIUS = 0.04  # a 4 cm sphere centred at the origin; torque length = its radius


def on_sphere(directions, radius=RADIUS, center=(0.0, 0.0, 0.0)):
    d = np.asarray(directions, dtype=float)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    return np.asarray(center) + radius * d, -d  # points, inward normals


TRIPOD = [[1, 0, 0], [-0.5, np.sqrt(3) / 2, 0], [-0.5, -np.sqrt(3) / 2, 0]]
TETRA = [[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


# ---------------------------------------------------------------- cones and wrenches


def test_cone_rays_have_the_friction_angle_and_unit_length():
    normals = np.array([[0.0, 0.0, -2.0], [1.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    for mu in (0.2, 0.5, 1.3):
        f = friction_cone_forces(normals, mu=mu, rays=8)
        assert f.shape == (3, 8, 3)
        assert np.allclose(np.linalg.norm(f, axis=2), 1.0)
        n = normals / np.linalg.norm(normals, axis=1, keepdims=True)
        cos_angle = np.einsum("ijk,ik->ij", f, n)
        assert np.allclose(cos_angle, np.cos(np.arctan(mu)))
        # the rays are spread evenly around the normal: their mean is the normal component alone
        assert np.allclose(f.mean(axis=1), np.cos(np.arctan(mu)) * n, atol=1e-12)


def test_tangent_basis_is_right_handed_and_follows_the_object_frame():
    rng = np.random.default_rng(3)
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    t1, t2 = tangent_basis(n)
    assert np.allclose(np.einsum("ij,ij->i", t1, n), 0.0, atol=1e-12)
    assert np.allclose(np.cross(t1, t2), n, atol=1e-12)
    R = random_rotation(rng)
    r1, r2 = tangent_basis(n @ R.T, R)  # rotate the object and its normals together
    assert np.allclose(r1, t1 @ R.T, atol=1e-12) and np.allclose(r2, t2 @ R.T, atol=1e-12)


def test_wrenches_are_force_and_normalised_torque_about_the_center():
    points, normals = on_sphere(TRIPOD)
    center = np.array([0.01, -0.02, 0.005])
    W = contact_wrenches(points, normals, center, torque_length=0.05, mu=0.5, rays=6)
    assert W.shape == (18, 6)
    f = friction_cone_forces(normals, 0.5, 6)
    assert np.allclose(W[6:12, :3], f[1])
    assert np.allclose(W[6:12, 3:], np.cross(points[1] - center, f[1]) / 0.05)


# ---------------------------------------------------------------- known force-closure cases


def test_two_antipodal_point_contacts_are_not_force_closure():
    points, normals = on_sphere([[1, 0, 0], [-1, 0, 0]])
    q = evaluate(points, normals, np.zeros(3), RADIUS)
    assert q.force_closure is False and q.epsilon == 0.0
    # torque about the line through both contacts is impossible: the weakest direction says so
    assert abs(q.weakest_direction[3]) == pytest.approx(1.0, abs=1e-9)
    W = contact_wrenches(points, normals, np.zeros(3), RADIUS)
    assert not lp_force_closure(W)
    assert not plain_hull_closure(W).force_closure


@pytest.mark.parametrize("directions", [TRIPOD, TETRA], ids=["3 on the equator", "4 tetrahedral"])
def test_well_spread_contacts_on_a_sphere_are_force_closure(directions):
    points, normals = on_sphere(directions)
    q = evaluate(points, normals, np.zeros(3), RADIUS)
    assert q.force_closure and q.epsilon > 0.05
    W = contact_wrenches(points, normals, np.zeros(3), RADIUS)
    assert lp_force_closure(W)
    ref = plain_hull_closure(W)
    assert ref.force_closure and q.epsilon == pytest.approx(ref.epsilon, abs=1e-12)
    # the weakest direction is the nearest facet's normal: the support along it is epsilon
    assert np.max(W @ q.weakest_direction) == pytest.approx(q.epsilon, abs=1e-12)


def test_contacts_all_on_one_side_are_not_force_closure():
    # five fingers pressing down on the top cap of the sphere: nothing pulls the sphere down
    directions = [[0, 0, 1], [0.3, 0, 1], [-0.3, 0.1, 1], [0, 0.35, 1], [0.1, -0.3, 1]]
    points, normals = on_sphere(directions)
    q = evaluate(points, normals, np.zeros(3), RADIUS)
    assert not q.force_closure and q.epsilon == 0.0
    W = contact_wrenches(points, normals, np.zeros(3), RADIUS)
    assert not lp_force_closure(W) and not plain_hull_closure(W).force_closure
    # no contact wrench has a positive component along the weakest direction
    assert np.max(W @ q.weakest_direction) <= 1e-9


def test_box_pinched_by_five_contacts():
    # a 6 x 4 x 10 cm box: thumb on -x, four fingers on +x face spread in y and z -> force closure
    points = np.array([[-0.03, 0.0, 0.0], [0.03, 0.015, 0.03], [0.03, -0.015, 0.03], [0.03, 0.015, -0.03],
                       [0.03, -0.015, -0.03]])  # fmt: skip
    normals = np.array([[1.0, 0, 0]] + [[-1.0, 0, 0]] * 4)
    q = evaluate(points, normals, np.zeros(3), 0.06)
    W = contact_wrenches(points, normals, np.zeros(3), 0.06)
    ref = plain_hull_closure(W)
    assert q.force_closure == ref.force_closure == lp_force_closure(W)
    assert q.epsilon == pytest.approx(ref.epsilon, abs=1e-12)
    assert q.force_closure
    # only the four fingers on one face: open
    assert not evaluate(points[1:], normals[1:], np.zeros(3), 0.06).force_closure


# ---------------------------------------------------------------- invariances


def test_epsilon_is_invariant_to_moving_the_object():
    rng = np.random.default_rng(11)
    directions = rng.normal(size=(5, 3))
    points, normals = on_sphere(directions)
    normals = normals + 0.2 * rng.normal(size=normals.shape)
    center = np.array([0.004, -0.003, 0.002])
    base = evaluate(points, normals, center, RADIUS)
    assert base.force_closure
    for _ in range(5):
        R, t = random_rotation(rng), rng.normal(size=3)
        moved = evaluate(points @ R.T + t, normals @ R.T, R @ center + t, RADIUS, object_rotation=R)
        assert moved.force_closure
        assert moved.epsilon == pytest.approx(base.epsilon, abs=1e-10)
        # the weakest wrench direction turns with the object (force and torque blocks alike)
        expected = np.concatenate([R @ base.weakest_direction[:3], R @ base.weakest_direction[3:]])
        assert np.allclose(moved.weakest_direction, expected, atol=1e-7)


def test_epsilon_is_invariant_to_the_order_of_contacts():
    rng = np.random.default_rng(5)
    points, normals = on_sphere(rng.normal(size=(6, 3)))
    normals = normals + 0.1 * rng.normal(size=normals.shape)
    base = evaluate(points, normals, np.zeros(3), RADIUS)
    for _ in range(5):
        order = rng.permutation(6)
        q = evaluate(points[order], normals[order], np.zeros(3), RADIUS)
        assert q.force_closure == base.force_closure
        assert q.epsilon == pytest.approx(base.epsilon, abs=1e-12)


@pytest.mark.parametrize("directions", [TRIPOD, TETRA], ids=["tripod", "tetra"])
def test_epsilon_grows_with_friction(directions):
    points, normals = on_sphere(directions)
    eps = [evaluate(points, normals, np.zeros(3), RADIUS, mu=mu).epsilon for mu in (0.2, 0.35, 0.5, 0.8, 1.2)]
    assert all(a < b for a, b in itertools.pairwise(eps)), eps


def test_epsilon_scales_with_the_torque_length_only_through_torques():
    points, normals = on_sphere(TETRA)
    small = evaluate(points, normals, np.zeros(3), RADIUS)
    # the same grasp with everything measured in millimetres: the same epsilon when L is scaled too
    mm = evaluate(points * 1000, normals, np.zeros(3), RADIUS * 1000)
    assert mm.epsilon == pytest.approx(small.epsilon, rel=1e-10)
    assert mm.torque_length == RADIUS * 1000


# ---------------------------------------------------------------- degenerate input: no closure, no exception


@pytest.mark.parametrize(
    "points, normals",
    [
        (np.zeros((0, 3)), np.zeros((0, 3))),
        ([[0.04, 0, 0]], [[-1.0, 0, 0]]),
        ([[0.04, 0, 0]] * 4, [[-1.0, 0, 0]] * 4),
        ([[0.04, 0, 0], [-0.04, 0, 0]] * 3, [[-1.0, 0, 0], [1.0, 0, 0]] * 3),
        # coplanar: four fingers on one face with the same normal
        ([[0, 0.01, 0.01], [0, -0.01, 0.01], [0, 0.01, -0.01], [0, -0.01, -0.01]], [[1.0, 0, 0]] * 4),
        # collinear contacts along x, normals all along x
        (
            [[0.01, 0, 0], [0.02, 0, 0], [-0.01, 0, 0], [-0.02, 0, 0]],
            [[1.0, 0, 0], [1.0, 0, 0], [-1.0, 0, 0], [-1.0, 0, 0]],
        ),
    ],
    ids=["0 contacts", "1 contact", "1 contact x4", "antipodal pair x3", "coplanar face", "collinear"],
)
def test_degenerate_contact_sets_are_not_force_closure(points, normals):
    q = evaluate(points, normals, np.zeros(3), RADIUS)
    assert q.force_closure is False and q.epsilon == 0.0
    assert q.n_contacts == len(points)
    W = contact_wrenches(points, normals, np.zeros(3), RADIUS)
    assert not lp_force_closure(W)
    assert not plain_hull_closure(W).force_closure
    assert not hull_closure(W).force_closure


def test_duplicated_contacts_do_not_change_a_closed_grasp():
    points, normals = on_sphere(TETRA)
    once = evaluate(points, normals, np.zeros(3), RADIUS)
    twice = evaluate(np.vstack([points, points]), np.vstack([normals, normals]), np.zeros(3), RADIUS)
    assert twice.force_closure and twice.epsilon == pytest.approx(once.epsilon, abs=1e-12)
    assert twice.n_contacts == 8


# ---------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "kwargs, code",
    [
        ({"points": [[np.nan, 0, 0]], "normals": [[1.0, 0, 0]]}, "nan"),
        ({"points": [[0.0, 0, 0]], "normals": [[np.inf, 0, 0]]}, "nan"),
        ({"points": [[0.0, 0, 0]], "normals": [[0.0, 0, 0]]}, "zero_normal"),
        ({"points": [[0.0, 0]], "normals": [[1.0, 0]]}, "shape"),
        ({"points": [[0.0, 0, 0], [1, 0, 0]], "normals": [[1.0, 0, 0]]}, "shape"),
        ({"center": [0.0, 0.0]}, "shape"),
        ({"center": [0.0, np.nan, 0.0]}, "nan"),
        ({"mu": 0.0}, "mu"),
        ({"mu": -0.5}, "mu"),
        ({"mu": float("nan")}, "mu"),
        ({"rays": 2}, "rays"),
        ({"rays": 4.5}, "rays"),
        ({"torque_length": 0.0}, "torque_length"),
        ({"torque_length": -1.0}, "torque_length"),
        ({"object_rotation": np.diag([1.0, 1.0, -1.0])}, "rotation"),
        ({"object_rotation": np.eye(4)}, "shape"),
    ],
)
def test_bad_input_raises_a_user_error(kwargs, code):
    args = {"points": on_sphere(TETRA)[0], "normals": on_sphere(TETRA)[1], "center": np.zeros(3),
            "torque_length": RADIUS}  # fmt: skip
    args.update(kwargs)
    with pytest.raises(GraspInputError) as info:
        evaluate(**args)
    assert isinstance(info.value, UserError)
    assert info.value.code == code


@pytest.mark.parametrize("bad", [np.zeros((5, 5)), np.full((8, 6), np.nan), np.zeros(6)])
def test_bad_wrench_matrices_raise(bad):
    for fn in (hull_closure, plain_hull_closure, lp_force_closure):
        with pytest.raises(GraspInputError):
            fn(bad)


def test_contract_pair_functions_agree_with_the_detailed_results():
    points, normals = on_sphere(TETRA)
    W = contact_wrenches(points, normals, np.zeros(3), RADIUS)
    closed, eps = hull_force_closure(W)
    ref_closed, ref_eps = plain_hull_force_closure(W)
    assert closed is True and ref_closed is True
    assert eps == pytest.approx(ref_eps, abs=1e-12) and eps == hull_closure(W).epsilon
    assert hull_force_closure(W[:6]) == (False, 0.0)


def test_warm_up_runs_a_force_closed_set_through_the_hull_loop():
    """The server's startup warm-up (first-use costs out of the first contact frame) evaluates a real closed grasp:
    four contacts at a regular tetrahedron's vertices, normals to its centre, mu 0.5."""
    from server.grasp.quality import warm_up

    q = warm_up()
    assert q.force_closure and q.n_contacts == 4
    assert 0.1 < q.epsilon < 1.0 and q.support is not None  # decided by the cutting-plane loop, not a probe
