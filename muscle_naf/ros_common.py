"""Small pieces shared by the nodes: QoS profiles, parameter declaration, conversions, the
spin loop.

ROS-specific on purpose (the cores stay rclpy-free); one place for each convention.
"""
from __future__ import annotations

import math
import signal
from typing import Any, Sequence

import numpy as np
from geometry_msgs.msg import Point
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType)
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

FRAME_ID = 'world'

# Lock-step traffic: reliable, and deep enough that a burst (terminal + next step 0) never drops
# and that a reader falling behind for a while (the recorder on a loaded machine: ~1.4 % of
# step_feedback lost with depth 100 in the main job) catches up from the writer's history.
STREAM_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                        reliability=ReliabilityPolicy.RELIABLE,
                        durability=DurabilityPolicy.VOLATILE)
# Latched: late joiners (an agent, a recorder, RViz) still get the layout.
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Poses and markers are for looking at: the newest one is all that matters.
VIEW_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)

_TYPES = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
          float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING}


def declare(node, name: str, default: Any, description: str, *, low=None, high=None,
            choices: Sequence[str] | None = None, read_only: bool = True, array_of=None):
    """Declare a typed, described parameter (with a range where it has one); return its value."""
    if array_of is not None:
        ptype = {str: ParameterType.PARAMETER_STRING_ARRAY,
                 float: ParameterType.PARAMETER_DOUBLE_ARRAY,
                 int: ParameterType.PARAMETER_INTEGER_ARRAY}[array_of]
    else:
        ptype = _TYPES[type(default)]
    text = description + (f" One of: {', '.join(choices)}." if choices else '')
    desc = ParameterDescriptor(name=name, type=ptype, description=text, read_only=read_only)
    if low is not None and isinstance(default, float):
        desc.floating_point_range = [FloatingPointRange(from_value=float(low), to_value=float(high))]
    elif low is not None and isinstance(default, int):
        desc.integer_range = [IntegerRange(from_value=int(low), to_value=int(high), step=1)]
    value = node.declare_parameter(name, default, desc).value
    if choices is not None and value not in choices:
        raise ValueError(f"parameter '{name}' is '{value}'; expected one of {list(choices)}")
    return value


def on_parameter_change(node, setters: dict):
    """Apply run-time changes of the parameters declared with read_only=False: setters maps a
    name to a function of the new value (rclpy has already checked its type and range)."""
    def apply(parameters):
        for p in parameters:
            if p.name in setters:
                setters[p.name](p.value)
    node.add_post_set_parameters_callback(apply)


EXECUTORS = ('events', 'single_threaded')
# The longest start-up wait of a node for the readers it is told to expect (the simulator's
# feedback_subscribers, the agent's excitation_subscribers); after it, it goes on regardless.
STARTUP_WAIT_S = 10.0


def make_executor(kind: str):
    """'events': rclpy's C++ EventsExecutor (experimental in Jazzy, several times less
    overhead per callback, measured in bench/bench_ros_throughput.py); 'single_threaded':
    the classic Python executor, kept as the conservative fallback."""
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    from rclpy.executors import SingleThreadedExecutor
    return SingleThreadedExecutor()


def to_point(xyz) -> Point:
    return Point(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))


def from_point(p: Point) -> np.ndarray:
    return np.array([p.x, p.y, p.z], dtype=np.float64)


def is_finite_point(p: Point) -> bool:
    return all(math.isfinite(v) for v in (p.x, p.y, p.z))


def sigterm_as_keyboard_interrupt():
    """Make SIGTERM end the node like Ctrl-C does, so its shutdown path (checkpoint, bag
    close) also runs under `kill`, systemd or a supervisor."""
    def _raise(signum, frame):
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, _raise)


class ThrottledCounter:
    """Counts bad inputs per kind; logs the first one of each kind and then at most once per
    `period` seconds, so a flood of garbage never floods the log."""

    def __init__(self, logger, clock, period: float = 5.0):
        self.counts: dict[str, int] = {}
        self._logger, self._clock, self._period = logger, clock, period
        self._last_log: dict[str, float] = {}

    def add(self, kind: str, detail: str):
        self.counts[kind] = self.counts.get(kind, 0) + 1
        now = self._clock.now().nanoseconds * 1e-9
        if now - self._last_log.get(kind, -math.inf) >= self._period:
            self._last_log[kind] = now
            self._logger.warning(f'{kind} (#{self.counts[kind]}): {detail}')


def run_node(make_node, name: str, finished, errors: tuple = (ValueError,), spin_timeout=0.1):
    """Create a node, spin it until finished(node) or SIGINT/SIGTERM, then node.shutdown()
    (a final checkpoint, say) and exit: code 0, or 2 with one line for errors (bad
    configuration). The signals only set a flag, checked between spins: an exception raised
    inside the C++ EventsExecutor surfaces as a pybind11 RuntimeError (exit 1, traceback)."""
    run_nodes([make_node], name, lambda nodes: finished(nodes[0]), errors,
              lambda nodes: nodes[0].executor_kind, spin_timeout)


def run_nodes(makers, name: str, finished, errors: tuple, executor_kind, spin_timeout=0.1,
              args=None):
    """run_node for several nodes in one process and one executor (muscle_naf_stack): each
    maker creates one node, in order; executor_kind(nodes) picks the executor; finished(nodes)
    ends the spin; the nodes are shut down in reverse order. args: rclpy.init's (None: the
    process's command line, whose ROS arguments then apply to every node)."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.signals import SignalHandlerOptions
    stop_requested = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stop_requested.append(signum))
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    nodes, code = [], 0
    try:
        for make in makers:
            nodes.append(make())
        executor = make_executor(executor_kind(nodes))
        for node in nodes:
            executor.add_node(node)
        while rclpy.ok() and not finished(nodes) and not stop_requested:
            executor.spin_once(timeout_sec=spin_timeout)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except errors as err:
        print(f'{name}: {err}', flush=True)
        code = 2
    finally:
        # A second SIGINT/SIGTERM (an impatient Ctrl-C, or one signal per thread from the
        # bringup's parent-death signal) must not abort the shutdown.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        for node in reversed(nodes):
            node.shutdown()
            node.destroy_node()
        rclpy.try_shutdown()
    raise SystemExit(code)
