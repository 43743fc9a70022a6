"""What a controller may ask of a simulator's task in its commands (no ROS): the success
threshold d_thres (its curriculum) and the share of targets beyond the motion domain.

Both take effect from the next episode on, never mid-episode; a value outside its range, or
a request the task has no use for, is refused through `refuse(kind, text)` and changes
nothing.
"""
from __future__ import annotations

import math
from typing import Callable


class ControllerRequests:
    def __init__(self, task, tracking: bool, refuse: Callable[[str, str], None]):
        self.task = task
        self.tracking = tracking
        self.refuse = refuse
        self.pending_threshold: float | None = None

    def threshold(self, value: float):
        """d_thres (m) in (0, 1]; tracking episodes have none (ignored)."""
        if not (math.isfinite(value) and 0.0 < value <= 1.0):
            self.refuse('rejected_threshold', f'success_threshold {value} not in (0, 1] m')
            return
        if self.tracking:
            return
        self.pending_threshold = None if value == self.task.layout.success_threshold else value

    def share(self, value: float):
        """The share of targets sampled beyond the domain, in [0, 1); point-mass reaching
        tasks only (the task samples by it from its next target on)."""
        if getattr(self.task, 'out_of_domain_share', 0.0) == value:
            return
        if not (math.isfinite(value) and 0.0 <= value < 1.0) or self.tracking or \
                not hasattr(self.task, 'out_of_domain_share'):
            self.refuse('rejected_out_of_domain_share',
                        f'out_of_domain_share {value}: not in [0, 1) for a point-mass '
                        'reaching task')
            return
        self.task.out_of_domain_share = float(value)

    def before_episode(self):
        """At an episode's start: the pending threshold becomes the task's rule."""
        if self.pending_threshold is not None:
            self.task.set_success_threshold(self.pending_threshold)
            self.pending_threshold = None
