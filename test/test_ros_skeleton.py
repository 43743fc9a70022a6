"""The simulator node running a skeleton model (arm2d_6) over real DDS: what it publishes
(layout, joint_states, robot_description, skeleton_model, markers) against the in-process
ArmEnv driven by the same excitations; training with the agent node through the bringup,
recorded; broken model files. Separate processes, this test process's own ROS_DOMAIN_ID."""
import csv
import json
import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import yaml
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from visualization_msgs.msg import Marker, MarkerArray

from muscle_naf.ros_common import LATCHED_QOS, STREAM_QOS, VIEW_QOS
from muscle_naf_msgs.msg import SkeletonModel
from muscle_sim_node.skeleton.env import ArmEnv
from muscle_sim_node.skeleton.model import ModelError, load_model, resolve_model_path
from muscle_sim_node.skeleton.sim import SkeletonSim, path_polylines
from muscle_sim_node.skeleton.urdf import model_urdf
from ros_helpers import executable, ros_context, ros_env, stop  # noqa: F401 (fixture)
from sim_client import SimClient

MODEL = 'arm2d_6'


def start(*ros_args):
    return subprocess.Popen([executable('muscle_sim_node'), '--ros-args', *ros_args],
                            env=ros_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def xyz(p):
    return np.array([p.x, p.y, p.z])


def stamp_key(header):
    return header.stamp.sec, header.stamp.nanosec


@pytest.fixture(scope='module')
def arm():
    """The in-process reference: the model, a SkeletonSim (layout facts, paths), an ArmEnv."""
    model = load_model(MODEL)
    sim = SkeletonSim(MODEL, seed=0)
    env = ArmEnv(MODEL)
    yield model, sim, env
    sim.close()
    env.close()


def test_the_arm_over_dds_equals_the_in_process_env(arm):
    model, ref, env = arm
    proc = start('-p', f'env:={MODEL}', '-p', 'seed:=5', '-p', 'feedback_timeout:=30.0',
                 '-p', 'visualization_period:=0.0')
    c = SimClient(name='arm_client')
    joints, markers, models = [], [], []
    c.node.create_subscription(JointState, 'joint_states', joints.append, STREAM_QOS)
    c.node.create_subscription(MarkerArray, 'muscle_markers', markers.append, VIEW_QOS)
    c.node.create_subscription(SkeletonModel, 'skeleton_model', models.append, LATCHED_QOS)
    try:
        lay = c.wait_ready(60)
        # MuscleLayout: the skeleton's facts (what the agent pins and scales by)
        assert lay.env_name == model.name and lay.dimension == 2 and not lay.tracking
        assert list(lay.muscle_names) == list(model.muscle_names)
        assert np.allclose(lay.max_force, model.max_forces)
        assert lay.max_episode_steps == model.max_episode_steps
        assert lay.success_threshold == pytest.approx(model.success_threshold)
        assert lay.control_period == pytest.approx(model.control_period)
        lo, hi = ref.domain.bounds
        assert np.array_equal(xyz(lay.domain_min), lo) and np.array_equal(xyz(lay.domain_max), hi)
        assert np.array_equal([xyz(a) for a in lay.anchors], ref.layout.anchors)
        # the box the agent scales observations by: the in-process ArmEnv's, to the bit
        space = env.observation_space
        assert np.array_equal(np.float32(xyz(lay.observation_min)), space.low)
        assert np.array_equal(np.float32(xyz(lay.observation_max)), space.high)

        # the same target and excitations (float32, as MuscleExcitation carries them) in both
        env.reset(seed=21)
        target = env.unwrapped.task.target
        _, info0 = env.reset(options={'target': target})
        response = c.reset(target)
        assert response.success, response.message
        episode = response.feedback.episode
        rng = np.random.default_rng(8)
        excitations = rng.uniform(0, 1, (40, model.num_muscles)).astype(np.float32)
        infos, feedback = [info0], [c.wait_step(episode, 0)]
        for k, a in enumerate(excitations):
            _, _, terminal, truncated, info = env.step(a.astype(np.float64))
            infos.append(info)
            c.send(episode, k, a)
            feedback.append(c.wait_step(episode, k + 1))
            if terminal or truncated:
                assert feedback[-1].terminal == terminal and feedback[-1].truncated == truncated
                break
        wanted = {stamp_key(f.header): f.step for f in feedback}
        c.spin_until(lambda: wanted.keys() <= {stamp_key(j.header) for j in joints}, 20,
                     'joint_states of every step')
        by_step = {wanted[stamp_key(j.header)]: j for j in joints if stamp_key(j.header) in wanted}
        assert sorted(by_step) == list(range(len(feedback)))
        paths, kin = ref.arm.world.paths, ref.arm.world.kin
        for step, (fb, info) in enumerate(zip(feedback, infos)):
            js = by_step[step]
            assert js.header.frame_id == 'world' and list(js.name) == list(model.joint_names)
            q = np.array(js.position)
            assert np.all(np.isfinite(js.position + js.velocity + js.effort))
            assert np.array_equal(q, info['joint_angles']), step        # to the bit
            assert np.array_equal(xyz(fb.point_mass), info['hand']), step
            assert np.allclose(js.effort, paths.moment_arms(q).T @ info['muscle_force'],
                               rtol=1e-12, atol=1e-9)
            assert np.allclose(fb.muscle_force, info['muscle_force'], rtol=1e-6, atol=1e-4)
        # the velocity is the joints': the hand's velocity from it is StepFeedback.velocity
        last = by_step[len(feedback) - 1]
        q, qd = np.array(last.position), np.array(last.velocity)
        assert np.abs(qd).max() > 1e-3
        assert np.allclose(xyz(feedback[-1].velocity), kin.hand_jacobian(q) @ qd, atol=1e-12)

        # markers: one LINE_STRIP per muscle through its path at that step, plus bones, target,
        # hand; coloured by the activation
        c.spin_until(lambda: any(m.markers and stamp_key(m.markers[0].header) in wanted
                                 and wanted[stamp_key(m.markers[0].header)] > 0
                                 for m in markers), 20, 'markers of a step')
        array = next(m for m in reversed(markers) if m.markers and
                     wanted.get(stamp_key(m.markers[0].header), 0) > 0)
        step = wanted[stamp_key(array.markers[0].header)]
        strips = [m for m in array.markers if m.ns == 'muscle_paths']
        assert [m.id for m in strips] == list(range(model.num_muscles))
        assert all(m.type == Marker.LINE_STRIP and m.header.frame_id == 'world' for m in strips)
        q = np.array(by_step[step].position)
        for m, line, a in zip(strips, path_polylines(paths, kin.frames(q)),
                              feedback[step].activation):
            assert np.allclose([xyz(p) for p in m.points], line, atol=1e-12)
            assert m.color.r == pytest.approx(a, abs=1e-6)
            assert m.color.b == pytest.approx(1 - a, abs=1e-6)
        others = {(m.ns, m.id): m for m in array.markers if m.ns != 'muscle_paths'}
        assert np.allclose(xyz(others[('muscle_naf', 2)].pose.position), target)
        assert np.allclose(xyz(others[('muscle_naf', 3)].pose.position), infos[step]['hand'])

        # skeleton_model describes the model's bodies, joints and paths
        c.spin_until(lambda: models, 20, 'skeleton_model')
        sm = models[-1]
        assert sm.name == model.name and sm.header.frame_id == 'world'
        assert [b.name for b in sm.bodies] == [b.name for b in model.bodies]
        assert [(j.name, j.parent, j.child) for j in sm.joints] == \
            [(j.name, j.parent, j.child) for j in model.joints]
        assert [[p.body for p in m.path] for m in sm.muscles] == \
            [list(p.bodies) for p in model.paths]
        assert [[p.wrap_radius > 0 for p in m.path] for m in sm.muscles] == \
            [list(p.is_wrap) for p in model.paths]

        # robot_description reaches a subscriber that joins late (transient-local)
        late = []
        c.node.create_subscription(String, 'robot_description', late.append, LATCHED_QOS)
        c.spin_until(lambda: late, 20, 'robot_description (late joiner)')
        assert late[0].data == model_urdf(model)
        root = ET.fromstring(late[0].data)
        assert root.tag == 'robot' and root.get('name') == model.name
        assert {link.get('name') for link in root.iter('link')} == \
            {'world', *(b.name for b in model.bodies)}
        assert [j.get('name') for j in root.iter('joint')] == list(model.joint_names)
    finally:
        out = stop(proc)
        c.destroy()
    assert proc.returncode == 0, out[-3000:]


@pytest.fixture(scope='module')
def trained(tmp_path_factory):
    """`muscle_naf_bringup train --env arm2d_6` (recorder, simulator, agent; its own
    ROS_DOMAIN_ID), a small budget."""
    run = tmp_path_factory.mktemp('arm_train')
    res = subprocess.run([executable('muscle_naf_bringup'), 'train', '--env', MODEL,
                          '--steps', '400', '--eval-episodes', '2', '--run-dir', str(run),
                          '--quiet'], env=ros_env(), capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return run, res.stdout


def test_the_agent_node_trains_on_the_arm(trained):
    run, out = trained
    log = (run / 'logs' / 'agent.log').read_text()
    assert f"pinned '{MODEL}'" in log
    with open(run / 'episodes_train.csv') as f:
        rows = list(csv.DictReader(f))
    train = [r for r in rows if r['mode'] == 'train']
    evaluated = [r for r in rows if r['mode'] == 'evaluate']
    steps = load_model(MODEL).max_episode_steps
    assert len(train) >= 2 and len(evaluated) == 2, rows
    assert all(1 <= int(r['length']) <= steps for r in rows), rows
    assert int(train[-1]['total_steps']) >= 400
    assert all(np.isfinite(float(r['final_distance'])) for r in rows)
    stats = json.loads((run / 'evaluation.json').read_text())
    assert stats['n'] == 2 and (run / 'checkpoint_final.pt').is_file()
    training = json.loads((run / 'training.json').read_text())
    assert training['faults']['episodes_discarded'] == 0


def test_the_recorded_bag_holds_the_arm_and_bag_report_reads_it(trained, tmp_path):
    from muscle_naf.bag_common import find_bags, read_bag
    run, _ = trained
    model = load_model(MODEL)
    bags, _ = find_bags([str(run / 'bags')])
    assert bags
    by_topic = {}
    for bag in bags:
        messages, _, _ = read_bag(bag)
        for topic, _type, _stamp, _raw, msg in messages:
            by_topic.setdefault(topic, []).append(msg)
    for topic in ('/joint_states', '/robot_description', '/skeleton_model', '/muscle_layout',
                  '/step_feedback', '/muscle_markers'):
        assert by_topic.get(topic), f'{topic} not recorded: {sorted(by_topic)}'
    assert by_topic['/robot_description'][0].data == model_urdf(model)
    assert by_topic['/skeleton_model'][0].name == MODEL
    steps = {(m.header.stamp.sec, m.header.stamp.nanosec) for m in by_topic['/step_feedback']}
    joints = by_topic['/joint_states']
    assert all(list(j.name) == list(model.joint_names) and
               np.all(np.isfinite(np.concatenate([j.position, j.velocity, j.effort])))
               for j in joints)
    # one joint state per step, stamped like its StepFeedback, the step-0 state too (published
    # before the recorder listened, sent again when it matched)
    stamps = [(j.header.stamp.sec, j.header.stamp.nanosec) for j in joints]
    assert len(set(stamps)) == len(stamps)
    assert set(stamps) == steps, (len(stamps), len(steps), min(steps) in stamps)
    res = subprocess.run([sys.executable, '-m', 'muscle_naf.bag_report', str(run / 'bags'),
                          '--out', str(tmp_path)], env=ros_env(), capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    with open(tmp_path / 'episodes.csv') as f:
        assert len(list(csv.DictReader(f))) >= 4
    assert (tmp_path / 'trajectory.png').is_file()


def _broken(data, kind):
    """Break a copy of the model mapping; returns the fragment the error's field must name."""
    if kind == 'unknown body':
        data['end_effector']['body'] = 'no_such_bone'
        return 'end_effector.body'
    if kind == 'via point on a missing body':
        i, k = next((i, k) for i, m in enumerate(data['muscles'])
                    for k, p in enumerate(m['path'][1:-1], 1) if 'body' in p)
        data['muscles'][i]['path'][k]['body'] = 'no_such_bone'
        return f'muscles[{i}].path[{k}]'
    if kind == 'zero-length path':
        child = data['joints'][0]['child']           # at the reference pose its frame is
        origin = data['joints'][0].get('origin', [0.0, 0.0, 0.0])   # the world's, shifted
        data['muscles'][0]['path'] = [{'body': 'world', 'position': [0.01 + origin[0], 0.0,
                                                                     origin[2]]},
                                      {'body': child, 'position': [0.01, 0.0, 0.0]}]
        return 'muscles[0].path'
    if kind == 'inverted joint limits':
        data['joints'][1]['limits'] = list(reversed(data['joints'][1]['limits']))
        return 'joints[1].limits'
    if kind == 'non-positive mass':
        data['bodies'][0]['mass'] = 0.0
        return 'bodies[0].mass'
    raise AssertionError(kind)


@pytest.mark.parametrize('kind', ['unknown body', 'via point on a missing body',
                                  'zero-length path', 'inverted joint limits',
                                  'non-positive mass'])
def test_a_broken_model_file_exits_2_with_one_line(kind, tmp_path):
    data = yaml.safe_load(resolve_model_path(MODEL).read_text())
    fragment = _broken(data, kind)
    path = tmp_path / 'broken_arm.yaml'
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ModelError) as err:          # what the core says of it
        load_model(path)
    assert err.value.field.startswith(fragment), (kind, str(err.value))
    proc = start('-p', f'env:={path}')
    try:
        proc.wait(timeout=60)
    finally:
        out = stop(proc)
    assert proc.returncode == 2, out[-2000:]
    lines = [line for line in out.splitlines() if 'broken_arm.yaml' in line]
    assert lines == [f'muscle_sim_node: {err.value}'], out[-2000:]
    assert f'broken_arm.yaml: {fragment}' in lines[0]
    assert 'Traceback' not in out


def test_tracking_on_a_model_is_refused_with_exit_2():
    proc = start('-p', f'env:={MODEL}', '-p', 'task:=tracking')
    try:
        proc.wait(timeout=60)
    finally:
        out = stop(proc)
    assert proc.returncode == 2, out[-2000:]
    assert f"muscle_sim_node: task: skeleton model '{MODEL}' runs reaching episodes only" in out
