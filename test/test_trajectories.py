"""Reference trajectories: the Trajectory type, resampling and finite differences, the shape
generators (closed curves close, speeds and accelerations as specified, minimum-jerk boundary
conditions), the random training curves (inside the domain, within the limits), spec strings and
CSV files (round trip, every bad-input error naming the file and the row)."""
import math

import numpy as np
import pytest

from muscle_sim_node.domain import MotionDomain
from muscle_sim_node.layout import load_layout
from muscle_sim_node import trajectories as tr
from muscle_sim_node.trajectories import Trajectory, TrajectoryError


@pytest.fixture(scope='module')
def dom2():
    return MotionDomain(load_layout('point2d_6'))


@pytest.fixture(scope='module')
def dom3():
    return MotionDomain(load_layout('point3d_8'))


CLOSED = [tr.circle(0.02, 0.5, laps=2), tr.circle(0.03, 1.0, tilt=30, ramp=0),
          tr.figure8(0.02, 0.5), tr.figure8(0.02, 0.5, kind='bernoulli', laps=2),
          tr.lissajous(0.02, 2.0, a=3, b=2), tr.lissajous3d(0.03, 3.0), tr.trefoil(0.03, 3.0),
          tr.rose(0.02, 2.0, k=3), tr.rose(0.02, 2.0, k=2), tr.polygon(0.02, 1.0, sides=4),
          tr.polygon(0.02, 1.0, sides=3, laps=2)]


@pytest.mark.parametrize('traj', CLOSED, ids=lambda t: t.name)
def test_closed_curves_close(traj):
    assert np.abs(traj.positions[-1] - traj.positions[0]).max() < 1e-12
    assert np.all(np.diff(traj.t) > 0) and traj.t[0] == 0.0


def test_durations_and_ramp_start_at_rest():
    c = tr.circle(0.02, 0.5, laps=3, ramp=0.2)
    assert c.duration == pytest.approx(3 * 0.5 + 0.1, abs=1e-12)
    v, a = c.velocity(), c.acceleration()
    assert np.linalg.norm(v[0]) < 1e-4 and np.linalg.norm(a[1]) < 0.05     # from rest, smoothly
    assert np.allclose(c.positions[0], [0.02, 0.0, 0.0])


def test_circle_speed_acceleration_and_plane():
    r, lap = 0.02, 0.5
    c = tr.circle(r, lap, laps=2, ramp=0.0, centre=(0.01, 0.0, -0.005))
    v = np.linalg.norm(c.velocity(), axis=1)[2:-2]
    a = np.linalg.norm(c.acceleration(), axis=1)[3:-3]
    speed = 2 * math.pi * r / lap
    assert np.allclose(v, speed, rtol=1e-4) and np.allclose(a, speed ** 2 / r, rtol=2e-4)
    assert np.allclose(np.linalg.norm(c.positions - [0.01, 0.0, -0.005], axis=1), r)
    assert np.all(c.positions[:, 1] == 0.0)                       # the x-z plane
    tilted = tr.circle(r, lap, tilt=30.0, ramp=0.0)
    e2 = [0.0, -math.sin(math.radians(30)), math.cos(math.radians(30))]   # z turned about x
    normal = np.cross([1.0, 0.0, 0.0], e2)
    assert np.abs(tilted.positions @ normal).max() < 1e-12       # planar, tilted 30 degrees
    assert np.ptp(tilted.positions[:, 1]) > 0.01                  # leaves the x-z plane
    with pytest.raises(ValueError, match='plane'):
        tr.circle(r, lap, plane='xx')


@pytest.mark.parametrize('kind', ['gerono', 'bernoulli'])
def test_figure8_through_centre_with_half_width_size(kind):
    f = tr.figure8(0.02, 1.0, kind=kind, ramp=0.0, dt=1e-4)
    assert np.allclose(f.positions[0], 0.0)
    assert np.abs(f.positions[:, 0]).max() == pytest.approx(0.02, rel=1e-6)
    at_centre = np.flatnonzero(np.linalg.norm(f.positions, axis=1) < 1e-12)
    assert len(at_centre) >= 3                                    # start, middle, end
    assert np.abs(f.positions[len(f) // 2]).max() < 1e-12         # crosses at half a lap


def test_polygon_constant_speed_with_corners_and_rose():
    sq = tr.polygon(0.02, 1.0, sides=4, ramp=0.0, dt=1e-3)
    half = 0.02 / math.sqrt(2)
    assert np.abs(sq.positions[:, [0, 2]]).max() == pytest.approx(half)   # axis-aligned square
    v = np.linalg.norm(np.diff(sq.positions, axis=0), axis=1) / np.diff(sq.t)
    perimeter = 4 * 2 * half
    assert np.median(v) == pytest.approx(perimeter / 1.0, rel=1e-9)
    assert np.mean(np.isclose(v, perimeter, rtol=1e-6)) > 0.98            # constant but at corners
    a = np.linalg.norm(sq.acceleration(), axis=1)
    assert a.max() > 50.0 and np.median(a) < 1e-6                          # jumps only there
    tri = tr.polygon(0.02, 1.0, sides=3, ramp=0.0)
    assert np.allclose(np.linalg.norm(tri.positions[[0, 333, 667]], axis=1), 0.02, atol=2e-4)
    rose = tr.rose(0.02, 2.0, k=3, ramp=0.0, dt=1e-4)
    r = np.linalg.norm(rose.positions, axis=1)
    assert r.max() == pytest.approx(0.02) and r.min() < 1e-5


def test_minimum_jerk_boundary_conditions_and_peak_speed():
    pts = [[0, 0, 0], [0.02, 0, 0], [0.02, 0, 0.015], [0, 0, 0]]
    m = tr.minimum_jerk(pts, segment=[0.5, 0.4, 0.6], dwell=0.1, dt=1e-4, centre=(0.001, 0, 0))
    assert m.duration == pytest.approx(1.5 + 0.2)
    v, a = m.velocity(), m.acceleration()
    for tk, p in zip([0.0, 0.5, 1.0, 1.7], pts):
        i = int(round(tk / 1e-4))
        assert np.allclose(m.positions[i], np.add(p, [0.001, 0, 0]), atol=1e-12)
        assert np.linalg.norm(v[i]) < 1e-6 and np.linalg.norm(a[i]) < 2e-2
    first = np.linalg.norm(v[:5001], axis=1).max()
    assert first == pytest.approx(1.875 * 0.02 / 0.5, rel=1e-4)     # 15/8 D / T
    assert np.linalg.norm(v[5001:6000], axis=1).max() < 1e-9        # the dwell


def test_trajectory_type_resampling_and_differences():
    t = np.linspace(0.0, 1.0, 101)
    q = Trajectory(t, np.stack([t ** 2, 0 * t, 3 * t], 1), name='quad')
    assert np.allclose(q.velocity()[:, 0], 2 * t) and np.allclose(q.acceleration()[:, 0], 2)
    assert q.resample(0.01) is q                                     # already on the grid
    c = tr.circle(0.02, 0.5, ramp=0.0, dt=0.005)
    for method, tol in (('linear', 0.02 * (2 * math.pi * 0.005 / 0.5) ** 2 / 8 * 1.01),
                        ('cubic', 2e-7)):
        rs = c.resample(0.002, method)
        assert np.allclose(np.diff(rs.t), 0.002) and rs.t[-1] <= c.t[-1] + 1e-12
        exact = 0.02 * np.stack([np.cos(2 * np.pi * rs.t / 0.5), 0 * rs.t,
                                 np.sin(2 * np.pi * rs.t / 0.5)], 1)
        assert np.abs(rs.positions - exact).max() < tol, method
    assert len(c.resample(0.03)) == int(0.5 / 0.03) + 1
    for bad in (dict(t=[0, 1, 1], positions=np.zeros((3, 3))),
                dict(t=[0, 2, 1], positions=np.zeros((3, 3))),
                dict(t=[0, 1], positions=[[0, 0, np.nan], [0, 0, 0]]),
                dict(t=[0, 1], positions=np.zeros((2, 2))),
                dict(t=[0], positions=np.zeros((1, 3)))):
        with pytest.raises(TrajectoryError):
            Trajectory(**bad)


@pytest.mark.parametrize('which', ['2d', '3d'])
def test_random_curves_inside_domain_within_limits_from_rest(which, dom2, dom3):
    dom = dom2 if which == '2d' else dom3
    for seed in range(12):
        kw = dict(vmax=0.3, amax=5.0) if seed % 2 else {}
        c = tr.random_smooth(dom, np.random.default_rng(seed), duration=3.0, **kw)
        fine = c.resample(0.001)
        assert tr.inside(dom, fine.positions, 0.0019).all()           # margin 2 mm (cubic fit)
        v = np.linalg.norm(fine.velocity(), axis=1)
        a = np.linalg.norm(fine.acceleration(), axis=1)
        assert v.max() <= kw.get('vmax', 0.4) * 1.01 and a[2:-2].max() <= kw.get('amax', 8.0) * 1.02
        assert v[0] < 1e-3 and c.duration == pytest.approx(3.0)
        if which == '2d':
            assert np.all(c.positions[:, 1] == 0.0)
    a1 = tr.random_smooth(dom, np.random.default_rng(5)).positions
    assert np.array_equal(a1, tr.random_smooth(dom, np.random.default_rng(5)).positions)
    assert not np.allclose(a1, tr.random_smooth(dom, np.random.default_rng(6)).positions)


def test_random_curves_cover_a_range_of_speeds(dom2):
    peaks = [tr.random_smooth(dom2, np.random.default_rng(s)).speed().max() for s in range(20)]
    assert min(peaks) < 0.1 and max(peaks) > 0.2


def test_parse_spec(dom2, dom3):
    c = tr.parse_spec('circle:radius=0.02,lap=0.5,laps=3', domain=dom2)
    assert c.duration == pytest.approx(1.6)
    assert np.allclose(c.positions[0], dom2.rest + [0.02, 0, 0])
    f8 = tr.parse_spec('figure8:size=0.02,lap=0.5,kind=bernoulli,cx=0.005')
    assert f8.positions[0][0] == 0.005
    assert len(tr.parse_spec('square:size=0.02,lap=1', period=0.01)) == 111
    assert tr.parse_spec('trefoil:size=0.03,lap=3', domain=dom3).duration == pytest.approx(3.1)
    m = tr.parse_spec('minjerk:waypoints=0;0;0/0.02;0;0/0;0;0.02,segment=0.5,dwell=0.1')
    assert m.duration == pytest.approx(1.1) and np.allclose(m.positions[-1], [0, 0, 0.02])
    assert tr.parse_spec('minjerk:seed=2,count=3', domain=dom2).duration == pytest.approx(1.5)
    r = tr.parse_spec('random:seed=3,duration=2', domain=dom2)
    again = tr.parse_spec('random:seed=3,duration=2', domain=dom2)
    assert np.array_equal(r.positions, again.positions)
    for spec, msg in (('spiral:radius=1', 'unknown trajectory kind'),
                      ('circle:radius=0.02,speed=3', "unknown key 'speed'"),
                      ('circle:radius=abc', 'not a number'), ('circle:radius', 'key=value'),
                      ('circle:radius=-0.02,lap=0', 'lap'), ('random:seed=1', 'domain'),
                      ('lissajous:a=2.5', 'integer'), ('csv:', 'path')):
        with pytest.raises(TrajectoryError, match=msg):
            tr.parse_spec(spec)
    with pytest.raises(TrajectoryError, match='outside the motion domain'):
        tr.parse_spec('circle:radius=0.06,lap=1', domain=dom2)
    with pytest.raises(TrajectoryError, match='2D'):
        tr.parse_spec('circle:radius=0.02,lap=1,plane=xy', domain=dom2)


def test_csv_round_trip_and_resampling(tmp_path, dom2):
    c = tr.circle(0.02, 0.5, laps=2, dt=0.004)
    path = tmp_path / 'c.csv'
    tr.save_csv(c, path)
    assert path.read_text().splitlines()[0] == 't,x,y,z'
    back = tr.load_csv(path, domain=dom2)
    assert np.array_equal(back.t, c.t) and np.array_equal(back.positions, c.positions)
    rs = tr.load_csv(path, period=0.01)
    assert np.allclose(np.diff(rs.t), 0.01) and np.abs(rs.positions - c.at(rs.t)).max() < 1e-12
    assert np.array_equal(tr.parse_spec(str(path)).positions, c.positions)
    blank = tmp_path / 'blank.csv'
    blank.write_text('T, X, Y, Z\n0,0,0,0\n\n0.5,0.01,0,0\n')
    assert len(tr.load_csv(blank)) == 2


BAD_CSV = [('0,0,0,0\n1,0,0,0\n', 1, 'header'), ('', 1, 'header'),
           ('t,x,z\n0,0,0\n', 1, 'header'), ('t,x,y,z\n0,0,0,0\n1,0,0\n', 3, '4 values'),
           ('t,x,y,z\n0,0,0,0\n0.1,abc,0,0\n', 3, "column 'x': not a number"),
           ('t,x,y,z\n0,0,0,0\n0.1,0,nan,0\n', 3, "column 'y': non-finite"),
           ('t,x,y,z\n0,0,0,0\n0.1,0,0,inf\n', 3, "column 'z': non-finite"),
           ('t,x,y,z\n0,0,0,0\n0.2,0,0,0\n0.1,0,0,0\n', 4, 'increase strictly'),
           ('t,x,y,z\n0,0,0,0\n0,0,0,0\n', 3, 'increase strictly'),
           ('t,x,y,z\n0,0,0,0\n', None, 'at least 2'),
           ('t,x,y,z\n0,0,0,0\n0.1,0.01,0,0\n0.2,0.09,0,0\n', 4, 'outside the motion domain'),
           ('t,x,y,z\n0,0,0,0\n0.1,0,0.01,0\n', 3, 'y = 0')]


@pytest.mark.parametrize('text, row, msg', BAD_CSV)
def test_csv_bad_input_one_clear_error(tmp_path, dom2, text, row, msg):
    path = tmp_path / 'bad.csv'
    path.write_text(text)
    with pytest.raises(TrajectoryError, match=msg) as info:
        tr.load_csv(path, domain=dom2)
    err = info.value
    assert isinstance(err, ValueError) and str(path) in str(err) and err.row == row
    if row is not None:
        assert f'row {row}:' in str(err)
    assert '\n' not in str(err)


def test_csv_unreadable(tmp_path):
    with pytest.raises(TrajectoryError, match='cannot read'):
        tr.load_csv(tmp_path / 'missing.csv')
    (tmp_path / 'bin.csv').write_bytes(b'\xff\xfe\x00t,x')
    with pytest.raises(TrajectoryError):
        tr.load_csv(tmp_path / 'bin.csv')
