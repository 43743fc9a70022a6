"""What a tracking agent observes: named components, chosen by the agent's config. ROS-free.

An observation is the concatenation, in the order given, of any of these components (at step
k, with the targets r_k .. r_K of the episode, P the point mass, L the lookahead):

============  ==========  =====================================================================
name          size        value (its box; values outside are clipped, the observation only)
============  ==========  =====================================================================
target        3           r_k, the current target (the layout's observation box)
targets       3 (L + 1)   r_k, r_{k+1}, ..., r_{k+L}, the last target repeated past the end
                          (observation box)
errors        3 (L + 1)   r_{k+j} - P for j = 0..L (+-ERROR_BOX m per axis): the same targets
                          relative to P, at a resolution the networks can use (the box of
                          `targets` is ~20 cm wide; a 0.1 mm error there is 5e-4 of it)
target_velocity 3         (r_{k+1} - r_k) / T (+-VELOCITY_BOX m/s)
point_mass    3           P (observation box)
velocity      3           dP/dt (+-VELOCITY_BOX m/s)
activations   N           the muscles' activations ([0, 1])
============  ==========  =====================================================================

Hindsight (TrackingObservation.along_path): the observations of an episode's steps with the
path the point mass took as the reference, r_j := P_j: from the state at step k, the
excitation of step k led along there.

The default is DEFAULT_COMPONENTS with LOOKAHEAD. ['target'] alone is the paper's observation:
a reaching-style agent run feed-forward along the path.
"""
from __future__ import annotations

import numpy as np

from .layout import Layout, observation_box

#: Targets ahead of the current one (components 'targets' and 'errors').
LOOKAHEAD = 5
#: Velocity bound (m/s) of the observation box.
VELOCITY_BOX = 1.0
#: Error bound (m) of the observation box of 'errors'.
ERROR_BOX = 0.02
COMPONENTS = ('target', 'targets', 'errors', 'target_velocity', 'point_mass', 'velocity',
              'activations')
DEFAULT_COMPONENTS = ('targets', 'point_mass', 'velocity', 'activations')


def check_components(components, lookahead) -> tuple[tuple[str, ...], int]:
    """(components, lookahead) validated: a non-empty list of distinct names of COMPONENTS and an
    integer lookahead >= 0; ValueError naming what is wrong."""
    if isinstance(components, str):
        components = [components]
    try:
        names = tuple(components)
    except TypeError:
        raise ValueError(f'observation must be a list of component names, got '
                         f'{components!r}') from None
    if not names:
        raise ValueError(f'observation must name at least one of {", ".join(COMPONENTS)}')
    for name in names:
        if name not in COMPONENTS:
            raise ValueError(f'observation: unknown component {name!r} (known: '
                             f'{", ".join(COMPONENTS)})')
    if len(set(names)) != len(names):
        raise ValueError(f'observation: a component is named twice in {list(names)}')
    if isinstance(lookahead, bool) or int(lookahead) != lookahead or lookahead < 0:
        raise ValueError(f'lookahead must be an integer >= 0, got {lookahead!r}')
    return names, int(lookahead)


class TrackingObservation:
    """The observation of a set of components (module doc) on one layout."""

    def __init__(self, layout: Layout, components=DEFAULT_COMPONENTS, lookahead: int = LOOKAHEAD,
                 error_box: float = ERROR_BOX):
        self.components, self.lookahead = check_components(components, lookahead)
        lo, hi = observation_box(layout.anchors, layout.dimension)
        ahead = self.lookahead + 1
        v, e = np.full(3, VELOCITY_BOX), np.full(3, float(error_box))
        n = layout.num_muscles
        boxes = {'target': (lo, hi), 'targets': (np.tile(lo, ahead), np.tile(hi, ahead)),
                 'errors': (-np.tile(e, ahead), np.tile(e, ahead)),
                 'target_velocity': (-v, v), 'point_mass': (lo, hi), 'velocity': (-v, v),
                 'activations': (np.zeros(n), np.ones(n))}
        self.low = np.concatenate([boxes[c][0] for c in self.components]).astype(np.float32)
        self.high = np.concatenate([boxes[c][1] for c in self.components]).astype(np.float32)
        self._need_ahead = any(c in ('targets', 'errors') for c in self.components)

    @property
    def size(self) -> int:
        return int(self.low.size)

    def __call__(self, task) -> np.ndarray:
        """The observation of a TrackingTask's current state."""
        w = task.world
        return self.observe(task.targets, task.step_index, task.period, w.position, w.velocity,
                            w.activation)

    def observe(self, targets, step: int, period: float, position, velocity,
                activation) -> np.ndarray:
        """The observation at step `step` of an episode with targets (K + 1, 3) (the trajectory
        resampled to the control period `period`), P at `position` moving at `velocity`, the
        muscles at `activation`; clipped to (low, high). The env and the ROS agent node both
        observe through this."""
        targets = np.asarray(targets, dtype=np.float64)
        last = len(targets) - 1
        p = np.asarray(position, dtype=np.float64)
        ahead = targets[np.minimum(step + np.arange(self.lookahead + 1), last)] \
            if self._need_ahead else None
        parts = []
        for c in self.components:
            if c == 'target':
                parts.append(targets[step])
            elif c == 'targets':
                parts.append(ahead.ravel())
            elif c == 'errors':
                parts.append((ahead - p).ravel())
            elif c == 'target_velocity':
                parts.append((targets[min(step + 1, last)] - targets[step]) / period)
            elif c == 'point_mass':
                parts.append(p)
            elif c == 'velocity':
                parts.append(np.asarray(velocity, dtype=np.float64))
            else:
                parts.append(np.asarray(activation, dtype=np.float64))
        return np.clip(np.concatenate(parts), self.low, self.high).astype(np.float32)

    def along_path(self, positions, velocities, activations, period: float) -> list:
        """Hindsight: the observations of steps 0..K-1 of an episode whose point mass was at
        positions[k] (K + 1 of them, step 0 first) moving at velocities[k] with activations[k],
        with that path as the targets (module doc)."""
        path = np.asarray(positions, dtype=np.float64)
        return [self.observe(path, k, period, path[k], velocities[k], activations[k])
                for k in range(len(path) - 1)]
