"""Layout YAML files: the paper's environments, user layouts without code, and rejected files."""
import pathlib
import shutil

import numpy as np
import pytest
import yaml

from muscle_sim_node.layout import (LayoutError, PAPER_ENVS, available_layouts, layout_dirs,
                                    layout_from_dict, load_layout)

REPO = pathlib.Path(__file__).resolve().parent.parent
LAYOUTS = REPO / 'config' / 'layouts'


@pytest.mark.parametrize('n', [6, 14, 24])
def test_paper_2d_layouts(n):
    lay = load_layout(f'point2d_{n}')
    assert lay.name == f'point2d_{n}' and lay.dimension == 2 and lay.num_muscles == n
    i = np.arange(n)
    expected = np.stack([0.1 * np.sin(2 * np.pi * i / n), np.zeros(n),
                         0.1 * np.cos(2 * np.pi * i / n)], 1)
    assert lay.anchors == pytest.approx(expected, abs=1e-15)
    assert lay.mass == 0.001 and lay.point_damping == 0.1
    assert lay.control_period == 0.1 and lay.max_episode_steps == 200
    assert lay.success_threshold == 0.005 and lay.success_reward == 5.0
    assert lay.reset_point_mass is True
    assert set(lay.muscle_models) == {'linear'}
    assert lay.max_forces.tolist() == [1.0] * n
    assert lay.muscles.rest_length.tolist() == [0.05] * n
    assert lay.muscles.max_length.tolist() == [0.20] * n
    assert lay.muscles.passive_fraction.tolist() == [0.1] * n


def test_paper_3d_layout():
    lay = load_layout('point3d_8')
    assert lay.dimension == 3 and lay.num_muscles == 8
    assert sorted(map(tuple, lay.anchors.tolist())) == sorted(
        (x, y, z) for x in (-0.1, 0.1) for y in (-0.1, 0.1) for z in (-0.1, 0.1))


def test_all_paper_envs_are_shipped_as_yaml():
    for name in PAPER_ENVS:
        assert (LAYOUTS / f'{name}.yaml').is_file()
    assert set(PAPER_ENVS) <= set(available_layouts())
    assert LAYOUTS.resolve() in [d.resolve() for d in layout_dirs()]


def test_load_by_path_and_overrides(tmp_path):
    copy = tmp_path / 'mine.yaml'
    shutil.copy(LAYOUTS / 'point2d_6.yaml', copy)
    lay = load_layout(str(copy), control_period=0.2, max_episode_steps=7, success_threshold=0.01,
                      reset_point_mass=False)
    assert lay.source == str(copy)
    assert (lay.control_period, lay.max_episode_steps, lay.success_threshold,
            lay.reset_point_mass) == (0.2, 7, 0.01, False)
    assert load_layout(copy).num_muscles == 6          # a Path works too
    with pytest.raises(LayoutError, match='control_period'):
        load_layout('point2d_6', control_period=-1.0)
    with pytest.raises(LayoutError, match='anchors'):
        load_layout('point2d_6', anchors=[[0, 0, 0]])  # not overridable


def test_layout_is_immutable():
    lay = load_layout('point2d_6')
    with pytest.raises(Exception):
        lay.mass = 2.0
    with pytest.raises(ValueError):
        lay.anchors[0, 0] = 1.0


def test_digest_tracks_physics_only():
    a = load_layout('point2d_6')
    b = load_layout('point2d_6', max_episode_steps=3)
    c = load_layout('point2d_14')
    assert a.digest == b.digest != c.digest


# --- rejected files ------------------------------------------------------------------------------
BASE = yaml.safe_load((LAYOUTS / 'point2d_6.yaml').read_text())


def edited(**changes):
    data = yaml.safe_load(yaml.safe_dump(BASE))
    for key, value in changes.items():
        if value is ...:
            data.pop(key)
        else:
            data[key] = value
    return data


CASES = [
    ('unknown_top_key', edited(colour='red'), 'colour'),
    ('missing_anchors', edited(anchors=...), 'anchors'),
    ('non_numeric_anchor', edited(anchors=[[0.1, 0, 0], [0, 0, 'x'], [-0.1, 0, 0]]),
     'anchors[1][2]'),
    ('short_anchor', edited(anchors=[[0.1, 0, 0], [0, 0], [-0.1, 0, 0]]), 'anchors[1]'),
    ('wrong_dimension', edited(dimension=4), 'dimension'),
    ('string_dimension', edited(dimension='2'), 'dimension'),
    ('missing_dimension', edited(dimension=...), 'dimension'),
    ('lmax_le_l0', edited(muscle={'rest_length': 0.2, 'max_length': 0.1}), 'muscle.max_length'),
    ('lmax_le_l0_per_muscle', edited(muscles=[{}, {}, {'max_length': 0.04}, {}, {}, {}]),
     'muscles[2].max_length'),
    ('unknown_muscle_key', edited(muscle={'strength': 3}), 'muscle.strength'),
    ('unknown_model', edited(muscle={'model': 'hill'}), 'muscle.model'),
    ('negative_force', edited(muscle={'max_force': -1}), 'muscle.max_force'),
    ('bad_generator', edited(anchors={'spiral': {'count': 3}}), 'anchors.spiral'),
    ('generator_unknown_key', edited(anchors={'ring': {'count': 6, 'radius': 0.1, 'z': 1}}),
     'anchors.ring.z'),
    ('generator_count', edited(anchors={'ring': {'count': 2.5, 'radius': 0.1}}),
     'anchors.ring.count'),
    ('y_off_plane', edited(anchors=[[0.1, 0, 0], [0, 0.01, 0.1], [-0.1, 0, 0]]),
     'anchors[1][1]'),
    ('too_few_anchors', edited(anchors=[[0.1, 0, 0], [-0.1, 0, 0]]), 'anchors'),
    ('collinear_anchors', edited(anchors=[[0.1, 0, 0], [0.0, 0, 0], [-0.1, 0, 0]]), 'anchors'),
    ('coplanar_3d', edited(dimension=3, anchors={'ring': {'count': 6, 'radius': 0.1}}),
     'anchors'),
    ('muscle_names_length', edited(muscle_names=['a', 'b']), 'muscle_names'),
    ('muscle_names_case', edited(muscle_names=['A', 'b', 'c', 'd', 'e', 'f']), 'muscle_names[0]'),
    ('zero_mass', edited(mass=0), 'mass'),
    ('bool_period', edited(control_period=True), 'control_period'),
    ('negative_threshold', edited(success_threshold=-0.1), 'success_threshold'),
    ('fractional_steps', edited(max_episode_steps=10.5), 'max_episode_steps'),
    ('reset_not_bool', edited(reset_point_mass='yes'), 'reset_point_mass'),
    ('substep_too_long', edited(substep=0.5), 'substep'),
    ('initial_off_plane', edited(initial_position=[0, 0.01, 0]), 'initial_position[1]'),
    ('nan_anchor', edited(anchors=[[0.1, 0, 0], [0, 0, float('nan')], [-0.1, 0, 0]]),
     'anchors[1][2]'),
]


@pytest.mark.parametrize('case, data, field', CASES, ids=[c[0] for c in CASES])
def test_bad_layout_file_names_file_and_field(tmp_path, case, data, field):
    path = tmp_path / f'{case}.yaml'
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(LayoutError) as err:
        load_layout(str(path))
    message = str(err.value)
    assert str(path) in message
    assert repr(field) in message, message
    assert err.value.field == field
    assert isinstance(err.value, ValueError)


def test_unreadable_files(tmp_path):
    with pytest.raises(LayoutError, match='no such layout file'):
        load_layout(str(tmp_path / 'missing.yaml'))
    with pytest.raises(LayoutError, match='unknown layout'):
        load_layout('no_such_env')
    bad = tmp_path / 'bad.yaml'
    bad.write_text('dimension: [2\n')
    with pytest.raises(LayoutError, match=str(bad)):
        load_layout(str(bad))
    lst = tmp_path / 'list.yaml'
    lst.write_text('- 1\n- 2\n')
    with pytest.raises(LayoutError, match='mapping'):
        load_layout(str(lst))


# --- user-defined layouts ----------------------------------------------------------------------
def test_ellipse_generator_and_per_muscle_overrides():
    lay = load_layout('example_ellipse_10')
    assert lay.num_muscles == 10 and lay.dimension == 2
    phi = 2 * np.pi * np.arange(10) / 10
    assert lay.anchors[:, 0] == pytest.approx(0.12 * np.sin(phi))
    assert lay.anchors[:, 2] == pytest.approx(0.08 * np.cos(phi))
    assert lay.muscle_names[0] == 'top'
    assert lay.max_forces.tolist() == [1, 1, 1.5, 1.5, 1, 1, 1, 1.5, 1.5, 1]
    assert lay.muscles.rest_length.tolist() == [0.04] * 10


def test_explicit_anchor_list_and_dict_layout():
    data = {'dimension': 3, 'anchors': [[0.1, 0, 0], [-0.1, 0, 0], [0, 0.1, 0], [0, -0.1, 0],
                                        [0, 0, 0.1], [0, 0, -0.1]],
            'muscle': {'model': 'thelen2003', 'optimal_length': 0.09}}
    lay = layout_from_dict(data, default_name='octahedron')
    assert lay.name == 'octahedron' and lay.num_muscles == 6
    assert lay.muscle_models == ('thelen2003',) * 6
    assert lay.muscles.optimal_length.tolist() == [0.09] * 6
    assert lay.muscle_names == tuple(f'm{i}' for i in range(6))


def test_installed_share_directory_is_searched(tmp_path, monkeypatch):
    """Installed: share/muscle_naf/config/layouts found through the ament index."""
    pytest.importorskip('ament_index_python')
    prefix = tmp_path / 'install'
    (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages').mkdir(parents=True)
    (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'muscle_naf').write_text('')
    share = prefix / 'share' / 'muscle_naf' / 'config' / 'layouts'
    share.mkdir(parents=True)
    data = yaml.safe_load((LAYOUTS / 'point2d_6.yaml').read_text())
    data['name'] = 'installed_only'
    (share / 'installed_only.yaml').write_text(yaml.safe_dump(data))
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(prefix))
    assert share in layout_dirs()
    lay = load_layout('installed_only')
    assert lay.source == str(share / 'installed_only.yaml')
    assert load_layout('point2d_14').num_muscles == 14     # source tree still searched after it


def test_layout_path_environment_variable(tmp_path, monkeypatch):
    shutil.copy(LAYOUTS / 'example_ellipse_10.yaml', tmp_path / 'from_env_var.yaml')
    monkeypatch.setenv('MUSCLE_NAF_LAYOUT_PATH', str(tmp_path))
    assert load_layout('from_env_var').num_muscles == 10
    assert 'from_env_var' in available_layouts()
