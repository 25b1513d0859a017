"""Faster lift tests without changing a verdict: the thread pool (``lift_tests``, one MjData per worker), the
rollout chunks (the same trajectory as one mj_step a step), the early stop once the object has provably fallen out of
the hand, and the hand-reach bound that proof rests on; checked
against the full-length single-thread test on every tabled scripted grasp and on the same grasps opened."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from server.sim import LiftParams, build_scene, hand_reach, lift_test, lift_tests
from server.sim.grasps import GRASP_TABLE, execute_grasp, power_grasp
from server.sim.lift import LiftParamsError

FULL = LiftParams(stop_when_fallen=False)


@pytest.fixture(scope="module")
def tabled():
    """Every tabled grasp, executed: ``[(hand, obj, scene, held state, opened state)]``; the opened state is the
    captured one with the hand's actuator targets set back to the open posture (the object drops)."""
    out = []
    for hand, table in GRASP_TABLE.items():
        for obj, params in table.items():
            scene = build_scene(hand, obj)
            grasp = power_grasp(scene, **params)
            state = execute_grasp(scene, grasp).state
            ctrl = state.ctrl.copy()
            ctrl[scene.hand_actuator_ids] = grasp.u_open
            out.append((hand, obj, scene, state, dataclasses.replace(state, ctrl=ctrl)))
    return out


def _same(a, b) -> bool:
    return (
        a.passed == b.passed
        and a.translation_m == b.translation_m
        and a.rotation_deg == b.rotation_deg
        and a.sim_time_s == b.sim_time_s
    )


def test_verdicts_equal_the_full_length_test_on_every_tabled_grasp(tabled):
    assert len(tabled) >= 20
    early_stops = 0
    for hand, obj, scene, held, opened in tabled:
        full_held, fast_held = lift_test(scene, held, FULL), lift_test(scene, held)
        # a holding grasp runs to the end: bit for bit the full-length test
        assert full_held.passed and _same(full_held, fast_held), (hand, obj)
        assert not fast_held.stopped_early and fast_held.sim_time_s == pytest.approx(2.0)
        full_drop, fast_drop = lift_test(scene, opened, FULL), lift_test(scene, opened)
        assert not full_drop.passed and not fast_drop.passed, (hand, obj)
        if fast_drop.stopped_early:
            early_stops += 1
            assert fast_drop.sim_time_s < full_drop.sim_time_s
            assert "fell out of the hand" in fast_drop.reason
            # at the stop it is already past the limit, and the full test ends farther still
            assert fast_drop.translation_m >= FULL.max_translation_m
            assert full_drop.translation_m >= fast_drop.translation_m
        else:
            assert _same(full_drop, fast_drop)
    assert early_stops >= len(tabled) // 2  # the shortcut does happen for dropped objects


def test_thread_pool_gives_the_single_thread_results_in_order(tabled):
    for _, _, scene, held, opened in tabled[::7]:
        states = [held, opened, held, opened, held]
        serial = [lift_test(scene, s) for s in states]
        for workers in (1, 2, 3):
            pooled = lift_tests(scene, states, workers=workers)
            assert len(pooled) == len(states)
            assert all(_same(a, b) for a, b in zip(serial, pooled, strict=True))
    assert lift_tests(scene, []) == []


def test_lift_tests_refuses_bad_input_before_any_work(tabled):
    _, _, scene, held, _ = tabled[0]
    with pytest.raises(LiftParamsError, match="workers"):
        lift_tests(scene, [held], workers=0)
    other = build_scene("shadow", "mug_small")
    with pytest.raises(LiftParamsError, match="not of this scene"):
        lift_tests(other, [held, held])


@pytest.mark.parametrize("hand", ["inspire", "shadow", "hnu"])
def test_hand_reach_bounds_every_hand_geom_in_random_postures(hand):
    scene = build_scene(hand, "bottle_small")
    m = scene.model
    d = mujoco.MjData(m)
    reach = hand_reach(scene)
    assert 0.05 < reach < 1.0
    rng = np.random.default_rng(1)
    geoms = np.flatnonzero(scene.hand_geom_mask)
    lo, hi = m.jnt_range[:, 0], m.jnt_range[:, 1]
    worst = 0.0
    for _ in range(200):
        for j in range(m.njnt):
            if int(m.jnt_bodyid[j]) in set(scene.hand_body_ids.tolist()) and m.jnt_limited[j]:
                d.qpos[m.jnt_qposadr[j]] = rng.uniform(lo[j], hi[j])
        d.qpos[scene.base_qpos_adr] = rng.uniform(-1, 1, 6)
        mujoco.mj_kinematics(m, d)
        _, palm = scene.palm_pose(d)
        far = np.linalg.norm(d.geom_xpos[geoms] - palm, axis=1) + m.geom_rbound[geoms]
        worst = max(worst, float(far.max()))
    assert worst <= reach
    assert worst > 0.3 * reach  # a bound, not a wild one


def test_rollout_chunks_follow_the_step_by_step_trajectory_exactly(tabled):
    """The lift's steps run in ``mujoco.rollout`` chunks; the object's end pose equals, bit for bit, that of calling
    ``mj_step`` once a step with the same controls (the chunks hand the solver's warm start on; the lift model has
    the hold weld off by default because rollout's state does not carry ``eq_active``). So does the recorded
    trajectory (``record_every``): row k is the ``qpos`` after k x 50 steps."""
    from server.sim.lift import _model_for, _schedule
    from server.sim.scene import set_object_hold

    for hand, obj, scene, held, opened in tabled[:: max(1, len(tabled) // 4)]:
        for state in (held, opened):
            params = LiftParams(stop_when_fallen=False)
            result = lift_test(scene, state, params, record_every=50)
            model = _model_for(scene, None)
            data = mujoco.MjData(model)
            data.qpos[:] = state.qpos
            data.qvel[:] = state.qvel
            data.ctrl[:] = state.ctrl
            set_object_hold(scene, data, False)
            mujoco.mj_forward(model, data)
            delta = np.zeros(6)
            delta[:3] = np.linalg.solve(scene._kin.slide_axes, np.array([0.0, 0.0, params.height_m]))
            n = round(params.lift_duration_s / model.opt.timestep)
            m = round(params.hold_duration_s / model.opt.timestep)
            ctrl, _ = _schedule(data.ctrl, scene.base_actuator_ids, state.base_target, delta, n, m, 1)
            path = [data.qpos.copy()]
            for i, row in enumerate(ctrl):
                data.ctrl[:] = row
                mujoco.mj_step(model, data)
                if (i + 1) % 50 == 0:
                    path.append(data.qpos.copy())
            assert np.array_equal(result.trajectory, np.array(path)), (hand, obj)
            assert result.trajectory_dt_s == pytest.approx(50 * model.opt.timestep)
            pos, quat = scene.object_pose(data)
            assert np.array_equal(result.final_object_pose[0], pos), (hand, obj)
            assert np.array_equal(result.final_object_pose[1], quat), (hand, obj)
            assert result.sim_time_s == pytest.approx((n + m) * model.opt.timestep)


def test_a_recorded_lift_judges_the_same_and_stops_where_it_stops(tabled):
    """Recording the trajectory changes no result; a dropped object's early stop ends the recording there."""
    _, _, scene, held, opened = tabled[0]
    for state in (held, opened):
        plain, recorded = lift_test(scene, state), lift_test(scene, state, record_every=20)
        assert _same(plain, recorded) and plain.trajectory is None
        steps = round(recorded.sim_time_s / scene.model.opt.timestep)
        assert recorded.trajectory.shape == (1 + steps // 20, scene.model.nq)
        assert np.array_equal(recorded.trajectory[0], state.qpos)  # row 0: the start
    assert recorded.stopped_early and recorded.trajectory.shape[0] < 51  # the opened hand drops it early
    for bad in (-1, 1.5, True):
        with pytest.raises(LiftParamsError, match="record_every"):
            lift_test(scene, held, record_every=bad)


def test_a_failed_limit_says_when_it_was_passed(tabled):
    """A failing measure's reason says from when it was beyond its limit and in which phase: a dropped object at
    once while rising; a held one against a limit it reaches only late, while held still."""
    import re

    _, _, scene, held, opened = next(t for t in tabled if t[:2] == ("inspire", "bottle_small"))
    dropped = lift_test(scene, opened, FULL)
    assert re.search(r"moved .* \(limit 5\.0 cm\), beyond it from 0\.\d\d s \(rising\)", dropped.reason), dropped.reason
    plain = lift_test(scene, held)
    assert plain.passed and "beyond" not in plain.reason
    strict = lift_test(scene, held, LiftParams(max_translation_m=0.6 * plain.translation_m))
    when = re.search(r"beyond it from (\d\.\d\d) s \((rising|held still)\)", strict.reason)
    assert not strict.passed and when and 0.0 < float(when.group(1)) <= strict.sim_time_s, strict.reason
    turned = lift_test(scene, held, LiftParams(max_rotation_deg=0.5 * plain.rotation_deg))
    assert "turned" in turned.reason and "beyond it from" in turned.reason
    assert (strict.translation_m, turned.rotation_deg) == (plain.translation_m, plain.rotation_deg)


def test_islands_off_judges_every_grasp_as_the_island_split_does(tabled):
    """The scene solves one constraint problem per step (MuJoCo's island split off, for speed). On the tabled grasps
    the lift test of a held grasp (one island: hand and object joined by contacts) is the split solve's bit for bit;
    of a dropped one (hand and object apart: two islands) it differs in rounding only."""
    from server.sim.lift import _model_for

    island = int(mujoco.mjtDisableBit.mjDSBL_ISLAND)
    for hand, obj, scene, held, opened in tabled[:: max(1, len(tabled) // 6)]:
        model = _model_for(scene, None)
        assert model.opt.disableflags & island and scene.model.opt.disableflags & island
        for state in (held, opened):
            one = lift_test(scene, state, FULL)
            model.opt.disableflags &= ~island
            try:
                split = lift_test(scene, state, FULL)
            finally:
                model.opt.disableflags |= island
            if state is held:
                assert _same(one, split), (hand, obj)
                assert np.array_equal(one.final_object_pose[0], split.final_object_pose[0]), (hand, obj)
            else:
                assert one.passed == split.passed, (hand, obj)
                assert one.translation_m == pytest.approx(split.translation_m, rel=1e-9, abs=1e-12), (hand, obj)
                assert one.rotation_deg == pytest.approx(split.rotation_deg, rel=1e-9, abs=1e-9), (hand, obj)
