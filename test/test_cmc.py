"""Tracking baselines: computed muscle control tracks a slow circle to a small error and beats
static optimisation on fast ones; static optimisation reproduces the figures measured before
activation dynamics existed; the metrics (RMSE, maximum error, lag) and the per-step arrays."""
import numpy as np
import pytest

from muscle_sim_node.cmc import (ComputedMuscleControl, StaticTracker, run_tracking,
                                 tracking_metrics)
from muscle_sim_node.tracking import TrackingTask
from muscle_sim_node.trajectories import circle


@pytest.fixture(scope='module')
def task():
    t = TrackingTask('point2d_6')
    yield t
    t.close()


def test_cmc_tracks_a_slow_circle(task):
    run = run_tracking(task, ComputedMuscleControl(), circle(0.02, 2.0, centre=task.domain.rest))
    assert run.rmse < 2e-5 and run.max_error < 5e-5 and abs(run.mean_lag) <= 1e-3
    k = len(run.t)
    assert k == task.num_steps + 1 == 211
    assert run.target.shape == run.achieved.shape == (k, 3)
    assert run.excitation.shape == run.activation.shape == run.force.shape == (k, 6)
    assert np.all((run.excitation >= 0) & (run.excitation <= 1))
    assert np.linalg.norm(run.achieved[1] - run.target[1]) < 1e-5    # first step: tiny error
    s = run.summary()
    assert s['steps'] == 210 and s['rmse_mm'] == pytest.approx(run.rmse * 1e3)


@pytest.mark.parametrize('spec', ['circle:radius=0.02,lap=0.5,laps=2',
                                  'figure8:size=0.02,lap=0.5,laps=2'])
def test_cmc_beats_static_optimisation_on_fast_laps(task, spec):
    static = run_tracking(task, StaticTracker(), spec)
    cmc = run_tracking(task, ComputedMuscleControl(), spec)
    textbook = run_tracking(task, ComputedMuscleControl(reference='central'), spec)
    assert static.rmse > 5e-3 and static.mean_lag > 0.03            # lags by tens of ms
    assert cmc.rmse < 0.01 * static.rmse and cmc.max_error < 5e-5
    assert textbook.rmse < 0.15 * static.rmse and abs(textbook.mean_lag) < 0.005


def test_static_optimisation_matches_the_figures_without_activation_dynamics():
    """Before activation dynamics: 2.74 mm at a 1 s lap, 5.46 mm at 0.5 s (10 ms control)."""
    t = TrackingTask('point2d_6', activation_dynamics=False)
    for lap, mm in ((1.0, 2.74), (0.5, 5.46)):
        run = run_tracking(t, StaticTracker(), f'circle:radius=0.02,lap={lap},laps=3,ramp=0')
        assert run.rmse * 1e3 == pytest.approx(mm, rel=0.02)
    assert run_tracking(t, ComputedMuscleControl(), 'circle:radius=0.02,lap=0.5,laps=2').rmse < 2e-5
    t.close()


def test_cmc_on_3d_and_options():
    t = TrackingTask('point3d_8')
    run = run_tracking(t, ComputedMuscleControl(), 'circle:radius=0.03,lap=1,tilt=30')
    assert run.rmse < 1e-4
    with pytest.raises(ValueError):
        ComputedMuscleControl(geometry='elsewhere')
    with pytest.raises(ValueError):
        ComputedMuscleControl(time_constant=0)
    t.close()


def test_metrics():
    t = np.arange(0, 2.001, 0.01)
    target = np.stack([0.02 * np.cos(2 * np.pi * t), 0 * t, 0.02 * np.sin(2 * np.pi * t)], 1)
    rmse, worst, lag = tracking_metrics(t, target, target)
    assert rmse == worst == lag == 0.0
    late = np.stack([0.02 * np.cos(2 * np.pi * (t - 0.03)), 0 * t,
                     0.02 * np.sin(2 * np.pi * (t - 0.03))], 1)
    rmse, worst, lag = tracking_metrics(t, target, late)
    assert lag == pytest.approx(0.03, abs=6e-4)
    assert rmse == pytest.approx(2 * 0.02 * np.sin(np.pi * 0.03), rel=1e-3)
    early = target + [1e-3, 0, 0]
    assert tracking_metrics(t, target, early)[2] == pytest.approx(0.0, abs=1e-3)
