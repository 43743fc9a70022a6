"""TrackTrajectory goals, without ROS: a goal's path checked and turned into the trajectory the
simulator follows, and the result assembled from the steps run.

The ROS action server (muscle_naf/tracking_server.py) converts a nav_msgs/Path into plain
arrays (positions, stamps in s, frame ids) and calls ``goal_trajectory``; it feeds each step
of the episode to a ``GoalRun`` and sends ``GoalRun.result(...)`` back.

Rules (docs/NODES.md, "Trajectory tracking"):
- the path has at least 2 poses, every coordinate and stamp finite, every frame ``world``
  (a pose's empty frame takes the path's);
- times: the stamps relative to the first pose's, strictly increasing; all stamps zero: the
  poses are uniformly spaced at the control period;
- control_period 0 is the simulator's; any other value must equal it (relative 1e-6);
- resampled to the control period (Trajectory.resample, cubic), at least 2 samples; in a 2D
  layout the points must lie in the plane y = 0; no point more than ``tolerance`` (2 mm)
  outside the box [domain_min, domain_max] of the layout (the simulator then checks the
  motion domain itself, trajectories.check_domain, and refuses the rest).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from muscle_sim_node.trajectories import Trajectory, TrajectoryError

FRAME = 'world'
DOMAIN_TOLERANCE = 0.002    # m, as trajectories.check_domain


class GoalError(ValueError):
    """A goal that cannot be run; the message says why."""


def exact_period(period32: float) -> float:
    """A control period carried as float32 (MuscleLayout.control_period) back to the value
    the simulator uses: float32 holds ~7 significant digits, so 0.0099999998 -> 0.01."""
    return float(f'{float(period32):.7g}')


def goal_trajectory(positions, stamps, frames, path_frame: str, control_period: float,
                    sim_period: float, dimension: int = 3, domain_min=None, domain_max=None,
                    tolerance: float = DOMAIN_TOLERANCE) -> Trajectory:
    """The trajectory (resampled to sim_period) a goal asks for; GoalError if it is refused.

    positions (M, 3) m; stamps (M,) s (absolute: only their differences count); frames (M,)
    the poses' frame ids; path_frame the path header's; control_period the goal's (0: the
    simulator's sim_period); dimension, domain_min, domain_max: the layout's (bounds optional).
    """
    x = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if len(x) == 0:
        raise GoalError('the path is empty')
    if len(x) < 2:
        raise GoalError(f'the path needs at least 2 poses, got {len(x)}')
    if path_frame != FRAME:
        raise GoalError(f"the path's frame is '{path_frame}', expected '{FRAME}'")
    wrong = [i for i, f in enumerate(frames) if f not in ('', FRAME)]
    if wrong:
        raise GoalError(f"pose {wrong[0]} is in frame '{frames[wrong[0]]}', expected '{FRAME}'")
    if not np.all(np.isfinite(x)):
        i = int(np.flatnonzero(~np.all(np.isfinite(x), axis=1))[0])
        raise GoalError(f'pose {i} has a non-finite coordinate')
    period = float(sim_period)
    cp = float(control_period)
    if not math.isfinite(cp) or cp < 0:
        raise GoalError(f'control_period {cp}: expected 0 (the simulator\'s) or {period:g} s')
    if cp != 0.0 and abs(cp - period) > 1e-6 * period:
        raise GoalError(f'control_period {cp:g} s differs from the simulator\'s {period:g} s')
    t = np.asarray(stamps, dtype=np.float64).reshape(-1)
    if len(t) != len(x) or not np.all(np.isfinite(t)):
        raise GoalError('every pose needs a finite header stamp')
    if np.all(t == 0.0):
        t = period * np.arange(len(x))
    else:
        t = t - t[0]
        bad = np.flatnonzero(np.diff(t) <= 0)
        if len(bad):
            raise GoalError(f'stamps must increase strictly: pose {int(bad[0]) + 1} is not '
                            f'after pose {int(bad[0])}')
    try:
        traj = Trajectory(t, x, 'goal').resample(period)
    except TrajectoryError as err:
        raise GoalError(err.problem) from None
    ref = traj.positions
    if dimension == 2:
        off = np.flatnonzero(np.abs(ref[:, 1]) > 1e-9)
        if len(off):
            raise GoalError(f'y = {ref[off[0], 1]:g} m at sample {int(off[0])}, but the layout '
                            f'is 2D: points must lie in the plane y = 0')
    if domain_min is not None and domain_max is not None:
        lo = np.asarray(domain_min, np.float64) - tolerance
        hi = np.asarray(domain_max, np.float64) + tolerance
        out = np.flatnonzero(np.any((ref < lo) | (ref > hi), axis=1))
        if len(out):
            p = ref[out[0]]
            raise GoalError(f'sample {int(out[0])} ({", ".join(f"{v:.4g}" for v in p)}) m is '
                            f'outside the motion domain (its bounding box, '
                            f'{tolerance * 1e3:g} mm tolerance)')
    return traj


def tracking_errors(targets, achieved) -> np.ndarray:
    """|P - r_k| of steps 1..K (row 0, the reset, left out), as cmc.tracking_metrics."""
    target, achieved = (np.asarray(a, dtype=np.float64).reshape(-1, 3) for a in (targets, achieved))
    return np.linalg.norm(achieved[1:] - target[1:], axis=1)


@dataclass
class GoalRun:
    """The steps of one goal's episode, as they come: row 0 the reset (step 0), row k step k."""

    steps: int                                   # K, the episode's length
    targets: list = field(default_factory=list)
    achieved: list = field(default_factory=list)
    excitations: list = field(default_factory=list)   # the one sent at step k (k = 0..K-1)

    def add(self, step: int, target, point_mass) -> float:
        """The feedback of step `step` (0, 1, ... in order); returns |P - r_step| (m)."""
        if step != len(self.targets):
            raise ValueError(f'step {step} out of order (expected {len(self.targets)})')
        self.targets.append(np.asarray(target, np.float64))
        self.achieved.append(np.asarray(point_mass, np.float64))
        return float(np.linalg.norm(self.achieved[-1] - self.targets[-1]))

    def sent(self, excitation):
        self.excitations.append(np.asarray(excitation, np.float32))

    @property
    def done(self) -> bool:
        return len(self.targets) > self.steps

    @property
    def taken(self) -> int:
        """Control steps run so far."""
        return max(len(self.targets) - 1, 0)

    def result(self, success: bool, message: str, muscle_names) -> dict:
        """The TrackTrajectory result's fields: rmse and max_error over steps 1..taken (NaN
        before any step), the excitations of those steps, row-major."""
        err = tracking_errors(self.targets, self.achieved) if self.taken else np.zeros(0)
        n = len(muscle_names)
        ex = np.asarray(self.excitations[:self.taken], np.float32).reshape(-1, n) if n else \
            np.zeros((0, 0), np.float32)
        return {'success': bool(success), 'message': message,
                'rmse': float(np.sqrt(np.mean(err ** 2))) if err.size else math.nan,
                'max_error': float(err.max()) if err.size else math.nan,
                'steps': int(self.taken), 'muscle_names': list(muscle_names),
                'excitations': ex.reshape(-1).tolist()}
