"""Helpers for tests that run real ROS 2 processes over real DDS.

Each test process holds its own ROS_DOMAIN_ID (an exclusive flock on a file per domain id),
so parallel test runs on one machine never see each other's traffic, and discovery stays
on loopback (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST).
"""
import os
import pathlib
import subprocess
import sys
import time

import pytest

from muscle_naf.bringup import executable  # noqa: F401  (re-exported: resolves like ros2 run)
from muscle_naf.isolation import claim_domain_id  # noqa: F401  (re-exported)

ROOT = pathlib.Path(__file__).resolve().parents[1]


def ros_env(**extra) -> dict:
    """Environment for a child process: this process's domain, loopback discovery."""
    claim_domain_id()
    env = dict(os.environ)
    env['PYTHONUNBUFFERED'] = '1'
    env.update({k: str(v) for k, v in extra.items()})
    return env


def start_python(code_or_args, env=None, **popen_kwargs) -> subprocess.Popen:
    """Start `python -c code` (str) or `python args...` (list) as a separate process."""
    args = ['-c', code_or_args] if isinstance(code_or_args, str) else list(code_or_args)
    return subprocess.Popen([sys.executable, *args], env=env or ros_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            **popen_kwargs)


def stop(proc: subprocess.Popen, sig=None, timeout: float = 10.0) -> str:
    """Stop a child (SIGINT by default) and return its output; kill it if it hangs."""
    import signal
    if proc.poll() is None:
        proc.send_signal(sig or signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        out = (out or '') + '\n[killed after timeout]'
    return out or ''


def wait_for(predicate, timeout: float, interval: float = 0.05, what: str = 'condition'):
    """Poll predicate() until it returns a truthy value; raise AssertionError on timeout."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f'timed out after {timeout} s waiting for {what}')


@pytest.fixture(scope='module', autouse=True)
def ros_context():
    """rclpy in the test process itself, on this process's domain; a module that imports
    this fixture gets it for all its tests."""
    import rclpy
    ros_env()  # claims this process's ROS_DOMAIN_ID before rclpy.init reads it
    rclpy.init()
    yield
    rclpy.try_shutdown()
