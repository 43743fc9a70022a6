"""ROS 2 traffic isolation: a ROS_DOMAIN_ID of one's own and loopback-only discovery.

A process claims a domain id by holding an exclusive flock on /tmp/muscle_naf_ros_domains/
<id>.lock for its lifetime, so parallel training runs and test runs on one machine never
cross-talk; ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST keeps discovery off the lab network.
"""
from __future__ import annotations

import fcntl
import os
import pathlib

LOCK_DIR = pathlib.Path('/tmp/muscle_naf_ros_domains')
_held = {}  # domain id -> open lock file, kept for the life of the process


def claim_domain_id(preferred: int | None = None) -> int:
    """Claim a free ROS_DOMAIN_ID in 1..101 (the range safe for every RMW on Linux) and set
    it, with loopback-only discovery, in os.environ. Idempotent per process."""
    if _held:
        return next(iter(_held))
    LOCK_DIR.mkdir(exist_ok=True)
    start = (preferred - 1) if preferred else os.getpid() % 101
    for i in range(101):
        domain = 1 + (start + i) % 101
        handle = open(LOCK_DIR / f'{domain}.lock', 'w')
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        _held[domain] = handle
        os.environ['ROS_DOMAIN_ID'] = str(domain)
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        return domain
    raise RuntimeError('no free ROS_DOMAIN_ID in 1..101')
