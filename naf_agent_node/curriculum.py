"""The d_thres curriculum of the paper's discussion: shrink the success threshold once the
recent success rate is high. ROS-free.

The agent only decides: whoever runs the env reads ``agent.success_threshold`` and applies it
(the trainer after every episode; the agent node publishes it on ``success_threshold``).
"""
from __future__ import annotations

from collections import deque

from .config import AgentConfig


class ThresholdCurriculum:
    """Tracks recent successes; shrinks the threshold when the success rate is high."""

    def __init__(self, cfg: AgentConfig):
        self.enabled = cfg.curriculum
        self.cfg = cfg
        self.threshold: float | None = (cfg.curriculum_initial_threshold
                                        if cfg.curriculum and cfg.curriculum_initial_threshold > 0
                                        else None)
        self.window: deque[bool] = deque(maxlen=cfg.curriculum_window)
        self.changes = 0

    def record(self, success: bool) -> bool:
        """Feed one episode outcome; returns True when the threshold changed."""
        if not self.enabled or self.threshold is None:
            return False
        self.window.append(bool(success))
        c = self.cfg
        if len(self.window) == c.curriculum_window and \
                sum(self.window) >= c.curriculum_success_rate * c.curriculum_window:
            new = max(self.threshold * c.curriculum_factor, c.curriculum_min_threshold)
            self.window.clear()
            if new < self.threshold:
                self.threshold = new
                self.changes += 1
                return True
        return False

    def state(self) -> dict:
        return {'threshold': self.threshold, 'window': [int(x) for x in self.window],
                'changes': self.changes}

    def load(self, st: dict):
        self.threshold = st.get('threshold')
        self.window = deque((bool(x) for x in st.get('window', [])), maxlen=self.cfg.curriculum_window)
        self.changes = int(st.get('changes', 0))
