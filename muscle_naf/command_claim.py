"""Which command source a simulator obeys: one at a time, as ros2_control claims a command
interface. Pure logic (no rclpy), used by muscle_sim_node.

The first source that sends a command claims the simulator; commands from any other source
are refused until the claimant has been silent for `timeout` seconds, after which the next
source to send takes over (a restarted controller, a pipeline that replaces the agent).
Without DDS security a source id is a label, not a credential: the claim keeps a stray or
misconfigured publisher from steering a simulator that a controller is driving, it does not
stop a publisher that copies the controller's id.
"""
from __future__ import annotations

import math

UNTAGGED = 'untagged'   # excitation_array and MuscleExcitation without a controller id


class CommandClaim:
    def __init__(self, timeout: float):
        if not (math.isfinite(timeout) and timeout > 0):
            raise ValueError(f'claim timeout must be a positive number of seconds, got {timeout!r}')
        self.timeout = float(timeout)
        self.owner: str | None = None
        self.last = -math.inf
        self.handovers = 0          # times the claim went to a new source

    def admit(self, source: str, now: float) -> bool:
        """True if `source` may command at time `now` (s, monotonic); it then holds the claim."""
        if source != self.owner:
            if self.owner is not None and now - self.last <= self.timeout:
                return False
            self.owner = source
            self.handovers += 1
        self.last = now
        return True
