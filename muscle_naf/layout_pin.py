"""What the agent node keeps per simulator, and the checks that pin a simulator's layout.
No rclpy: plain message objects in, plain values out."""
from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
from std_msgs.msg import Header

from muscle_naf.ros_common import from_point
from muscle_naf_msgs.msg import MuscleExcitation, MuscleLayout


def layout_digest(msg: MuscleLayout) -> str:
    """A layout's identity: its content without the header (stamps differ). Hashed from the
    message's repr (every field, floats to the last bit), not from its CDR bytes, whose
    alignment padding is not guaranteed to be zeroed."""
    header, msg.header = msg.header, Header()
    try:
        return hashlib.sha256(repr(msg).encode()).hexdigest()[:16]
    finally:
        msg.header = header


def layout_values(msg: MuscleLayout):
    """(success threshold, observation box (low, high)) of a layout, or a one-line problem
    (str) when it cannot configure a stream."""
    anchors = np.array([from_point(p) for p in msg.anchors], dtype=np.float64).reshape(-1, 3)
    n = len(msg.muscle_names)
    threshold = float(msg.success_threshold)
    box = (from_point(msg.observation_min), from_point(msg.observation_max))
    if not n or len(anchors) != n or msg.dimension not in (2, 3) or \
            not np.all(np.isfinite(anchors)) or not 0.0 < threshold <= 1.0 or \
            not (np.all(np.isfinite(box)) and np.all(box[0] < box[1])):
        return (f'{n} names, {len(anchors)} anchors, dimension {msg.dimension}, '
                f'success_threshold {threshold}, observation box '
                f'{box[0].tolist()}..{box[1].tolist()}')
    return threshold, box


@dataclass
class Link:
    """The ROS side of one simulator (a namespace); its episode state is the driver's."""
    index: int
    namespace: str
    publisher: object
    summary_publisher: object
    layout_topic: str = ''
    layout: MuscleLayout | None = None      # the pinned layout
    digest: str | None = None               # its layout_digest
    mismatched: bool = False                # the simulator now presents another layout
    layout_fresh: bool = False              # a layout arrived since the last feedback taken
    last_episode: int = -1                  # the highest episode number taken from it
    obs_box: tuple | None = None            # (low, high) of the target observation
    last_sent: MuscleExcitation | None = None
    tracking: object = None                 # a TrackingStream for a tracking simulator
