"""The simulator node's skeleton side without DDS: which env is a skeleton
(stack.skeleton_source), SkeletonSim against the in-process ArmEnv, the layout facts the agent
scales by, the path polylines of the markers, the SkeletonModel message, the bringup's check."""
import shutil

import numpy as np
import pytest
import yaml

from muscle_naf import stack
from muscle_sim_node.skeleton.env import ArmEnv
from muscle_sim_node.skeleton.model import ModelError, load_model, resolve_model_path
from muscle_sim_node.skeleton.sim import SkeletonSim, arc_points, path_polylines
from muscle_sim_node.skeleton.task import workspace_hands

MODEL = 'arm2d_6'


@pytest.fixture(scope='module')
def sim():
    s = SkeletonSim(MODEL, seed=0)
    yield s
    s.close()


def test_skeleton_source_tells_models_from_layouts(tmp_path):
    model_file = resolve_model_path(MODEL)
    assert stack.skeleton_source(MODEL) == str(model_file)
    assert stack.skeleton_source(str(model_file)) == str(model_file)
    assert stack.skeleton_source('point2d_6') is None
    assert stack.skeleton_source('point2d_6_track') is None
    from muscle_sim_node.layout import resolve_layout_path
    assert stack.skeleton_source(str(resolve_layout_path('point2d_6'))) is None
    copy = tmp_path / 'my_arm.yaml'
    shutil.copy(model_file, copy)
    assert stack.skeleton_source(str(copy)) == str(copy)
    broken = tmp_path / 'broken.yaml'
    broken.write_text('bodies: [\n')
    assert stack.skeleton_source(str(broken)) is None       # the layout loader reports it
    assert stack.skeleton_source(str(tmp_path / 'missing.yaml')) is None
    assert stack.skeleton_source('no_such_env_anywhere') is None


def test_layout_box_is_the_envs_observation_box_and_anchors_the_origins(sim):
    model = load_model(MODEL)
    lay = sim.layout
    env = ArmEnv(MODEL)
    try:
        low, high = sim.box            # what MuscleLayout.observation_min/max carry
        assert np.array_equal(low, env.observation_space.low)
        assert np.array_equal(high, env.observation_space.high)
    finally:
        env.close()
    fresh = SkeletonSim(MODEL)          # at the start posture
    try:
        assert np.allclose(lay.anchors, [line[0] for line in fresh.path_polylines()], atol=1e-12)
    finally:
        fresh.close()
    assert lay.name == model.name and lay.dimension == model.dimension == 2
    assert lay.muscle_names == tuple(model.muscle_names) and len(lay.anchors) == model.num_muscles
    assert np.array_equal(lay.max_forces, model.max_forces)
    assert lay.success_threshold == model.success_threshold
    assert lay.control_period == model.control_period
    assert lay.max_episode_steps == model.max_episode_steps
    assert lay.mass == pytest.approx(sum(b.mass for b in model.bodies))
    hands = workspace_hands(model, sim.arm.world)
    lo, hi = sim.domain.bounds
    assert np.all(hands >= lo) and np.all(hands <= hi)
    assert np.allclose([lo, hi], [hands.min(axis=0), hands.max(axis=0)])


def test_steps_equal_the_in_process_env_and_carry_the_joint_state(sim):
    rng = np.random.default_rng(4)
    sim.reset()
    for _ in range(5):                      # some history first: it must not matter
        sim.step(rng.uniform(0, 1, sim.num_muscles))
    env = ArmEnv(MODEL)
    try:
        env.reset(seed=11)
        target = env.unwrapped.task.target
        _, info = env.reset(options={'target': target})
        r = sim.reset(target)
        assert r.step == 0 and np.array_equal(r.joint_positions, info['joint_angles'])
        assert np.array_equal(r.joint_positions, sim.start_posture)
        paths, kin = sim.arm.world.paths, sim.arm.world.kin
        moved = 0.0
        for a in rng.uniform(0, 1, (30, sim.num_muscles)):
            r = sim.step(a)
            _, reward, terminal, truncated, info = env.step(a)
            assert np.array_equal(r.joint_positions, info['joint_angles'])
            assert np.array_equal(r.point_mass, info['hand']) and r.reward == reward
            q, qd = r.joint_positions, r.joint_velocities
            assert np.allclose(sim.joint_torques(), paths.moment_arms(q).T @ r.muscle_force,
                               rtol=1e-12, atol=1e-9)
            h = 1e-7
            assert np.allclose(r.velocity, (kin.hand(q + h * qd) - kin.hand(q - h * qd)) / (2 * h),
                               atol=1e-6)
            moved = max(moved, float(np.abs(qd).max()))
            if terminal or truncated:
                break
        assert moved > 0.01          # the arm did move
    finally:
        env.close()


def test_path_polylines_follow_the_paths(sim):
    model = sim.model
    paths, kin = sim.arm.world.paths, sim.arm.world.kin
    rng = np.random.default_rng(2)
    for q in [sim.start_posture, *rng.uniform(model.limits[:, 0], model.limits[:, 1], (5, 2))]:
        fr = kin.frames(q)
        lines = path_polylines(paths, fr)
        assert len(lines) == model.num_muscles
        lengths = [np.linalg.norm(np.diff(line, axis=0), axis=1).sum() for line in lines]
        # chords of <= 0.1 rad on the arcs: shorter by at most (0.1^2 / 24) of the arc
        assert np.allclose(lengths, paths.lengths(q), rtol=5e-4, atol=0)
        assert np.all(np.array(lengths) <= paths.lengths(q) + 1e-12)
        for line, path in zip(lines, model.paths):
            first, last = kin.world_points(fr, [path.bodies[0], path.bodies[-1]],
                                           [path.positions[0], path.positions[-1]])
            assert np.allclose(line[0], first, atol=1e-12)
            assert np.allclose(line[-1], last, atol=1e-12)
            assert np.all(line[:, 1] == 0.0)        # planar


def test_arc_points_go_round_the_given_side():
    c = np.array([0.1, 0.0, -0.2])
    start, end = c + [0.0, 0, 0.05], c + [0.05, 0, 0.0]   # phi 0 -> pi/2
    left = arc_points(c, 0.05, 1, start, end)
    right = arc_points(c, 0.05, -1, start, end)
    assert np.allclose(np.linalg.norm(left - c, axis=1), 0.05)
    assert len(left) == 15 and len(right) == 47        # ceil(pi/2 / 0.1) - 1, ceil(3pi/2 / 0.1) - 1
    assert np.all(left[:, 0] > c[0]) and np.all(left[:, 2] > c[2])     # the short way
    assert np.any(right[:, 0] < c[0]) and np.any(right[:, 2] < c[2])   # the long way round


def test_skeleton_model_message_describes_the_model(sim):
    from muscle_naf.sim_skeleton import skeleton_model_message
    model = sim.model
    msg = skeleton_model_message(model, sim.start_posture)
    assert msg.name == model.name and msg.dimension == model.dimension
    assert [b.name for b in msg.bodies] == [b.name for b in model.bodies]
    assert [b.mass for b in msg.bodies] == [b.mass for b in model.bodies]
    assert [j.name for j in msg.joints] == list(model.joint_names)
    assert [(j.parent, j.child, j.lower, j.upper) for j in msg.joints] == \
        [(j.parent, j.child, j.lower, j.upper) for j in model.joints]
    assert [m.name for m in msg.muscles] == list(model.muscle_names)
    assert [m.max_force for m in msg.muscles] == list(model.max_forces)
    for m, path in zip(msg.muscles, model.paths):
        assert [p.body for p in m.path] == list(path.bodies)
        assert np.array_equal([[p.position.x, p.position.y, p.position.z] for p in m.path],
                              path.positions)
        assert [p.wrap_radius > 0 for p in m.path] == list(path.is_wrap)
        assert all(p.wrap_side in (-1, 1) if p.wrap_radius > 0 else p.wrap_side == 0
                   for p in m.path)
    assert any(p.wrap_radius > 0 for m in msg.muscles for p in m.path)   # arm2d_6 wraps
    assert msg.end_effector_body == model.end_effector[1]
    assert np.array_equal(msg.start_posture, sim.start_posture)
    assert np.array_equal(np.stack([msg.workspace_lower, msg.workspace_upper], 1), model.workspace)


def test_what_a_skeleton_does_not_do_is_refused():
    from muscle_naf.sim_skeleton import skeleton_task
    model_file = str(resolve_model_path(MODEL))
    with pytest.raises(ValueError, match='reaching episodes only'):
        skeleton_task(model_file, True, {}, 0)
    with pytest.raises(ValueError, match='reset_point_mass'):
        skeleton_task(model_file, False, {'reset_point_mass': False}, 0)
    with pytest.raises(ModelError, match='control_period'):
        skeleton_task(model_file, False, {'control_period': -1.0}, 0)


def test_bringup_checks_a_model_env(tmp_path):
    from muscle_naf.bringup import BringupError, check_options
    _, agent_config, model = check_options(stack.StackOptions(env=MODEL, record=False))
    assert model.name == MODEL and model.num_muscles == load_model(MODEL).num_muscles
    assert agent_config.endswith('agent.yaml')
    data = yaml.safe_load(resolve_model_path(MODEL).read_text())
    data['joints'][0]['limits'] = list(reversed(data['joints'][0]['limits']))
    bad = tmp_path / 'bad_arm.yaml'
    bad.write_text(yaml.safe_dump(data))
    with pytest.raises(BringupError, match=r'bad_arm\.yaml: joints\[0\]\.limits'):
        check_options(stack.StackOptions(env=str(bad), record=False))


def test_a_new_success_threshold_reaches_the_task_and_the_layout():
    s = SkeletonSim(MODEL, seed=0)
    try:
        before = s.layout
        s.set_success_threshold(0.0125)
        assert s.layout.success_threshold == 0.0125 == s.arm.model.success_threshold
        assert s.layout.muscle_names == before.muscle_names
        assert np.array_equal(s.layout.anchors, before.anchors)
        s.reset(s.arm.world.hand + [0.01, 0.0, 0.0])     # 10 mm away: within 12.5 mm
        assert s.step(np.zeros(s.num_muscles)).terminal
    finally:
        s.close()
