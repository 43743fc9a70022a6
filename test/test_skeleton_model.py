"""Skeleton models: the reference arm, the YAML format and its validation, the URDF. Real
PyBullet. The kinematics and muscle paths: test_skeleton_paths.py."""
import copy
import pathlib
import xml.etree.ElementTree as ET

import numpy as np
import pybullet as p
import pytest
import yaml

from muscle_sim_node.skeleton.kinematics import Kinematics
from muscle_sim_node.skeleton.model import ModelError, load_model, model_from_dict
from muscle_sim_node.skeleton.paths import PathSet
from muscle_sim_node.skeleton.urdf import model_urdf
from muscle_sim_node.skeleton.world import SkeletonWorld

REPO = pathlib.Path(__file__).resolve().parent.parent
ARM = REPO / 'config' / 'models' / 'arm2d_6.yaml'


@pytest.fixture(scope='module')
def arm():
    return load_model('arm2d_6')


def raw_arm():
    return yaml.safe_load(ARM.read_text())


# --- the reference model ------------------------------------------------------------------------
def test_arm2d_6_is_the_published_arm(arm):
    assert arm.name == 'arm2d_6' and arm.dimension == 2 and arm.plane == 'xz'
    assert arm.joint_names == ('shoulder', 'elbow') and arm.num_muscles == 6
    ua, fa = arm.body('upper_arm'), arm.body('forearm')
    assert (ua.mass, fa.mass) == (1.4, 1.0)
    # Li & Todorov's inertias are about the joints: I_com + m s^2
    assert ua.inertia[2] + 1.4 * 0.11 ** 2 == pytest.approx(0.025, abs=1e-5)
    assert fa.inertia[2] + 1.0 * 0.16 ** 2 == pytest.approx(0.045, abs=1e-5)
    kin = Kinematics(arm)
    assert np.linalg.norm(kin.frames([0, 0]).p[1]) == pytest.approx(0.30)     # elbow
    assert np.linalg.norm(kin.hand([0, 0])) == pytest.approx(0.63)            # l1 + l2
    assert arm.max_forces.tolist() == [572.0, 445.0, 700.0, 382.0, 159.0, 318.0]
    assert not np.any(arm.gravity)
    assert np.all(arm.limits[:, 0] < arm.limits[:, 1])


#: Li & Todorov 2004's constant moment arms (m): rows shoulder, elbow; columns the muscles in
#: file order (flexors +, extensors -)
LI_TODOROV_MOMENT_ARMS = np.array([[2.0, -2.0, 0.0, 0.0, 1.5, -2.0],
                                   [0.0, 0.0, 2.0, -2.0, 2.0, -1.5]]) * 0.01


def test_arm2d_6_moment_arms_are_li_and_todorovs_constants(arm):
    """Every path stays on its wrapping cylinders (radius = the published moment arm) over
    the whole joint range, so the moment arms are the published constants there."""
    paths = PathSet(arm)
    lim = arm.limits
    for q1 in np.linspace(lim[0, 0], lim[0, 1], 15):
        for q2 in np.linspace(lim[1, 0], lim[1, 1], 15):
            assert paths.contact([q1, q2]).all()
            r = paths.moment_arms([q1, q2]).T                  # (2 joints, 6 muscles)
            assert np.allclose(r, LI_TODOROV_MOMENT_ARMS, rtol=0.0, atol=1e-9)
    radii = sorted(r for path in arm.paths for r in path.radii if r > 0)
    assert radii == sorted([0.02, 0.02, 0.02, 0.02, 0.015, 0.02, 0.02, 0.015])


def test_arm2d_6_muscle_lengths_bracket_the_linear_law(arm):
    """l_0 and l_max bracket each path's length range over the joint limits by a quarter of
    that range on each side (the header's rule, to 0.1 mm)."""
    paths = PathSet(arm)
    lim = arm.limits
    grid = [np.array([a, b]) for a in np.linspace(*lim[0], 21) for b in np.linspace(*lim[1], 21)]
    lengths = np.array([paths.lengths(q) for q in grid])
    lo, hi = lengths.min(0), lengths.max(0)
    assert np.allclose(arm.muscles.rest_length, lo - (hi - lo) / 4, atol=1.5e-4)
    assert np.allclose(arm.muscles.max_length, hi + (hi - lo) / 4, atol=1.5e-4)


# --- the URDF -----------------------------------------------------------------------------------
def test_urdf_has_the_model_and_loads(arm):
    text = model_urdf(arm)
    root = ET.fromstring(text)
    assert root.get('name') == 'arm2d_6'
    assert [ln.get('name') for ln in root.findall('link')] == ['world', 'upper_arm', 'forearm']
    joints = {j.get('name'): j for j in root.findall('joint')}
    assert set(joints) == {'shoulder', 'elbow'}
    el = joints['elbow']
    assert (el.find('parent').get('link'), el.find('child').get('link')) == ('upper_arm',
                                                                              'forearm')
    assert [float(v) for v in el.find('origin').get('xyz').split()] == [0.30, 0.0, 0.0]
    assert float(el.find('limit').get('upper')) == 2.6
    assert float(el.find('dynamics').get('damping')) == 0.05
    ua = root.find("link[@name='upper_arm']/inertial")
    assert float(ua.find('mass').get('value')) == 1.4
    world = SkeletonWorld(arm)
    try:
        for k, j in enumerate(arm.joints):
            info = p.getJointInfo(world.body, world.joint_ids[k], physicsClientId=world.client)
            assert info[2] == p.JOINT_REVOLUTE and (info[8], info[9]) == (j.lower, j.upper)
            assert info[6] == pytest.approx(j.damping)
            dyn = p.getDynamicsInfo(world.body, world.joint_ids[k],
                                    physicsClientId=world.client)
            body = arm.body(j.child)
            assert dyn[0] == body.mass and np.allclose(dyn[2], body.inertia)
            assert np.allclose(dyn[3], body.com)
    finally:
        world.close()


# --- bad input ----------------------------------------------------------------------------------
def _set(path, value):
    def edit(d):
        node = d
        for k in path[:-1]:
            node = node[k]
        if value is KeyError:
            del node[path[-1]]
        else:
            node[path[-1]] = value
    return edit


def _path(muscle, edit):
    def apply(d):
        d['muscles'][muscle]['path'] = edit(d['muscles'][muscle]['path'])
    return apply


WRAP0 = ['muscles', 0, 'path', 1, 'wrap']        # shoulder_flexor: origin, wrap, insertion

BAD = [
    ('unknown body in a path', _set(['muscles', 3, 'path', 2, 'body'], 'forearm2'),
     'muscles[3].path[2].body', "unknown body 'forearm2'"),
    ('via point on a missing body', _set(['muscles', 4, 'path', 2, 'body'], 'scapula'),
     'muscles[4].path[2].body', "unknown body 'scapula'"),
    ('zero-length segment', _path(4, lambda p: p[:3] + [copy.deepcopy(p[2])] + p[3:]),
     'muscles[4].path[3]', 'zero-length segment'),
    ('wrap on an unknown body', _set(WRAP0 + ['body'], 'humerus'), 'muscles[0].path[1].wrap.body',
     "unknown body 'humerus'"),
    ('zero wrap radius', _set(WRAP0 + ['radius'], 0.0), 'muscles[0].path[1].wrap.radius',
     'must be > 0'),
    ('negative wrap radius', _set(WRAP0 + ['radius'], -0.02), 'muscles[0].path[1].wrap.radius',
     'must be > 0'),
    ('missing wrap radius', _set(WRAP0 + ['radius'], KeyError), 'muscles[0].path[1].wrap.radius',
     'missing'),
    ('bad wrap side', _set(WRAP0 + ['side'], 2), 'muscles[0].path[1].wrap.side',
     'expected +1 or -1'),
    ('named wrap side', _set(WRAP0 + ['side'], 'positive'), 'muscles[0].path[1].wrap.side',
     'expected +1 or -1'),
    ('boolean wrap side', _set(WRAP0 + ['side'], True), 'muscles[0].path[1].wrap.side',
     'expected +1 or -1'),
    ('unknown wrap key', _set(WRAP0 + ['axis'], [0, 1, 0]), 'muscles[0].path[1].wrap.axis',
     'unknown key'),
    ('wrap with point keys', _set(['muscles', 0, 'path', 1, 'body'], 'world'),
     'muscles[0].path[1].body', 'unknown key'),
    ('wrap centre out of plane', _set(WRAP0 + ['position'], [0.0, 0.01, 0.0]),
     'muscles[0].path[1].wrap.position[1]', 'planar'),
    ('wrap first', _path(0, lambda p: p[1:]), 'muscles[0].path[0].wrap', 'first or last'),
    ('wrap last', _path(0, lambda p: p[:2]), 'muscles[0].path[1].wrap', 'first or last'),
    ('two wraps in a row', _path(0, lambda p: p[:2] + [copy.deepcopy(p[1])] + p[2:]),
     'muscles[0].path[2].wrap', 'two wraps in a row'),
    ('wrap in a 3D model', _set(['plane'], None), 'muscles[0].path[1].wrap', 'planar model'),
    ('point inside a wrap cylinder', _set(WRAP0 + ['radius'], 0.05),
     'muscles[0].path[1].wrap.radius', 'path[0] lies inside the cylinder'),
    ('inverted limits', _set(['joints', 1, 'limits'], [2.6, 0.0]),
     'joints[1].limits', 'lower must be < upper'),
    ('non-positive mass', _set(['bodies', 0, 'mass'], 0.0), 'bodies[0].mass', 'must be > 0'),
    ('negative mass', _set(['bodies', 1, 'mass'], -1.0), 'bodies[1].mass', 'must be > 0'),
    ('non-finite number', _set(['muscles', 0, 'max_force'], float('nan')),
     'muscles[0].max_force', 'finite'),
    ('infinite position', _set(['end_effector', 'position'], [float('inf'), 0, 0]),
     'end_effector.position[0]', 'finite'),
    ('missing field', _set(['muscles'], KeyError), 'muscles', 'missing'),
    ('missing joint axis', _set(['joints', 0, 'axis'], KeyError), 'joints[0].axis', 'missing'),
    ('missing mass', _set(['bodies', 0, 'mass'], KeyError), 'bodies[0].mass', 'missing'),
    ('unknown joint parent', _set(['joints', 1, 'parent'], 'humerus'), 'joints[1].parent',
     "unknown body 'humerus'"),
    ('unknown key', _set(['muscles', 0, 'maxforce'], 3.0), 'muscles[0].maxforce',
     'unknown key'),
    ('unknown law', _set(['muscles', 0, 'model'], 'hill'), 'muscles[0].model', 'unknown model'),
    ('bad name', _set(['muscles', 0, 'name'], 'Biceps'), 'muscles[0].name', 'lowercase'),
    ('zero axis', _set(['joints', 0, 'axis'], [0, 0, 0]), 'joints[0].axis', 'zero'),
    ('l_max <= l_0', _set(['muscles', 1, 'max_length'], 0.01), 'muscles[1].max_length',
     'l_max must be > l_0'),
    ('one-body path', _set(['muscles', 0, 'path', 2, 'body'], 'world'), 'muscles[0].path',
     'crosses no joint'),
    ('substep', _set(['substep'], 0.003), 'substep', 'does not divide'),
    ('workspace outside limits', _set(['workspace', 'joints', 'elbow'], [-0.5, 1.0]),
     'workspace.joints.elbow', 'joint limits'),
    ('second parent joint', _set(['joints', 1, 'child'], 'upper_arm'), 'joints[1].child',
     'already has a parent joint'),
    ('out-of-plane point', _set(['muscles', 0, 'path', 2, 'position'], [0.1, 0.02, 0.0]),
     'muscles[0].path[2].position[1]', 'planar'),
    ('out-of-plane hand', _set(['end_effector', 'position'], [0.33, 0.01, 0.0]),
     'end_effector.position[1]', 'planar'),
    ('out-of-plane joint', _set(['joints', 1, 'axis'], [0, 0, 1]), 'joints[1].axis', 'planar'),
    ('unknown end-effector body', _set(['end_effector', 'body'], 'hand'), 'end_effector.body',
     "unknown body 'hand'"),
    ('initial posture outside the limits', _set(['initial_posture'], {'shoulder': 0.0,
                                                                       'elbow': 3.0}),
     'initial_posture.elbow', 'outside the joint limits'),
    ('broken shape', _set(['bodies', 0, 'shape'], {'type': 'cone'}), 'bodies[0].shape.type',
     'expected one of'),
]


@pytest.mark.parametrize('case, edit, field, problem', BAD, ids=[b[0] for b in BAD])
def test_bad_model_names_file_and_field(tmp_path, case, edit, field, problem):
    data = copy.deepcopy(raw_arm())
    edit(data)
    path = tmp_path / 'arm2d_6.yaml'
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ModelError) as err:
        load_model(path)
    msg = str(err.value)
    assert '\n' not in msg
    assert msg.startswith(f'arm2d_6.yaml: {field}: '), msg
    assert problem in msg, msg
    assert err.value.field == field and isinstance(err.value, ValueError)


def test_broken_and_missing_files(tmp_path):
    bad = tmp_path / 'broken.yaml'
    bad.write_text('bodies: [\n  - name: x\n')
    with pytest.raises(ModelError, match=r'^broken\.yaml: <yaml>: not valid YAML at line'):
        load_model(bad)
    with pytest.raises(ModelError, match='no such model file'):
        load_model(tmp_path / 'none.yaml')
    with pytest.raises(ModelError, match='unknown model'):
        load_model('no_such_model')
    top = tmp_path / 'list.yaml'
    top.write_text('- 1\n- 2\n')
    with pytest.raises(ModelError, match='mapping'):
        load_model(top)


def test_shape_gives_inertia_and_overrides_are_validated():
    data = raw_arm()
    del data['bodies'][1]['inertia']                # capsule r 0.03, length 0.33, 1 kg
    model = model_from_dict(data)
    i_across = model.body('forearm').inertia[2]
    rod = 1.0 * 0.33 ** 2 / 12                      # thin rod of the same mass and length
    assert rod < i_across < 1.0 * (0.33 + 0.06) ** 2 / 12 + 1e-3
    assert load_model('arm2d_6', control_period=0.04).control_period == 0.04
    with pytest.raises(ModelError, match='cannot be overridden'):
        load_model('arm2d_6', bodies=[])
    with pytest.raises(ModelError, match='success_threshold'):
        load_model('arm2d_6', success_threshold=-1.0)
