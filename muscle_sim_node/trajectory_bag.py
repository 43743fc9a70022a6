"""A trajectory from a rosbag2 bag: a PoseStamped or PointStamped stream (rosbags, no ROS).

load_bag(path, topic=None, period=None, domain=None): the positions of one topic's messages
(geometry_msgs/msg/PoseStamped or PointStamped, frame `world`, m) at their header stamps (s;
the bag's log time where a header stamp is zero), relative to the first, as a Trajectory;
with a domain checked (trajectories.check_domain), with a period resampled to it. `topic`
may be left out when the bag holds exactly one such topic. A bag that cannot be read, no or
several candidate topics, a wrong frame, a non-finite coordinate, times that do not increase
or fewer than 2 messages raise TrajectoryError naming the bag (and the message).
"""
from __future__ import annotations

import math
import pathlib

import numpy as np

from .trajectories import Trajectory, TrajectoryError, check_domain

TYPES = ('geometry_msgs/msg/PoseStamped', 'geometry_msgs/msg/PointStamped')
FRAME = 'world'


def is_bag(path) -> bool:
    """A rosbag2 bag folder (metadata.yaml) or a bag's storage file (.mcap, .db3)."""
    p = pathlib.Path(path)
    return (p.is_dir() and (p / 'metadata.yaml').is_file()) or \
        (p.is_file() and p.suffix in ('.mcap', '.db3'))


def load_bag(path, topic: str | None = None, period: float | None = None, domain=None,
             tolerance: float = 0.002, method: str = 'cubic') -> Trajectory:
    from rosbags.highlevel import AnyReader
    src = str(path)
    p = pathlib.Path(path)
    folder = p if p.is_dir() else p.parent
    try:
        with AnyReader([folder]) as reader:
            candidates = sorted({c.topic for c in reader.connections if c.msgtype in TYPES})
            if topic is None:
                if len(candidates) != 1:
                    raise TrajectoryError(src, f'give the topic: {len(candidates)} '
                                          f'PoseStamped/PointStamped topics {candidates}')
                topic = candidates[0]
            elif topic not in candidates:
                raise TrajectoryError(src, f'no PoseStamped/PointStamped topic {topic!r} '
                                      f'(there are {candidates})')
            conns = [c for c in reader.connections if c.topic == topic]
            t, x = [], []
            for i, (conn, log_ns, raw) in enumerate(reader.messages(connections=conns)):
                msg = reader.deserialize(raw, conn.msgtype)
                if msg.header.frame_id != FRAME:
                    raise TrajectoryError(src, f'{topic} message {i}: frame '
                                          f"'{msg.header.frame_id}', expected '{FRAME}'")
                q = msg.pose.position if conn.msgtype.endswith('PoseStamped') else msg.point
                stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
                x.append((q.x, q.y, q.z))
                t.append(stamp if stamp > 0 else 1e-9 * log_ns)
                if not all(math.isfinite(v) for v in x[-1]):
                    raise TrajectoryError(src, f'{topic} message {i}: a non-finite coordinate')
                if len(t) > 1 and t[-1] <= t[-2]:
                    raise TrajectoryError(src, f'{topic} message {i}: t = {t[-1]!r} s is not '
                                          f'after the previous message\'s (times must increase)')
    except TrajectoryError:
        raise
    except Exception as err:  # noqa: BLE001 - rosbags raises many kinds for a bad bag
        raise TrajectoryError(src, f'cannot read the bag: {type(err).__name__}: {err}') from None
    if len(t) < 2:
        raise TrajectoryError(src, f'{topic}: needs at least 2 messages, got {len(t)}')
    times = np.asarray(t) - t[0]
    traj = Trajectory(times, np.asarray(x, dtype=np.float64), name=f'{src}:{topic}')
    if domain is not None:
        check_domain(traj, domain, tolerance, src)
    return traj.resample(period, method) if period else traj
