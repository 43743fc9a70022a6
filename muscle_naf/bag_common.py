"""Shared pieces of the episode recorder, replay, report and recovery: types, header stamps
from CDR bytes, QoS, bag discovery, errors.

Everything here is importable without rclpy except the QoS helpers, which import it lazily.
"""
from __future__ import annotations

import functools
import pathlib
import struct
import sys

# The stack's topics (relative names) and their types: the recorder's default topic list.
STACK_TOPICS = {
    'step_feedback': 'muscle_naf_msgs/msg/StepFeedback',
    'excitation': 'muscle_naf_msgs/msg/MuscleExcitation',
    'excitation_array': 'std_msgs/msg/Float64MultiArray',
    'episode_summary': 'muscle_naf_msgs/msg/EpisodeSummary',
    'target_pose': 'geometry_msgs/msg/PoseStamped',
    'point_mass_pose': 'geometry_msgs/msg/PoseStamped',
    'muscle_layout': 'muscle_naf_msgs/msg/MuscleLayout',
    'muscle_markers': 'visualization_msgs/msg/MarkerArray',
}
# Published only by a simulator running a skeleton model (docs/SKELETON.md, section ROS); in
# the recorder's default topics too (a point-mass run leaves them empty: no bag lists them).
SKELETON_TOPICS = {
    'joint_states': 'sensor_msgs/msg/JointState',
    'robot_description': 'std_msgs/msg/String',
    'skeleton_model': 'muscle_naf_msgs/msg/SkeletonModel',
}
# Topics published with TRANSIENT_LOCAL durability (latched) by the stack.
LATCHED_TOPICS = {'muscle_layout', 'robot_description', 'skeleton_model'}

CUSTOM_PACKAGE = 'muscle_naf_msgs'
# rosbag2 metadata version: 8 is what Jazzy's rosbag2 writes and reads (version 9 stores
# offered_qos_profiles as a YAML list, which Jazzy's `ros2 bag` cannot parse).
BAG_VERSION = 8
# custom_data keys written by the recorder into each bag's metadata.yaml.
CD_PREFIX = 'muscle_naf.'


class BagError(Exception):
    """A bag (or something given as a bag) cannot be used; str() is a one-line reason."""


def msg_files() -> dict[str, pathlib.Path]:
    """Map 'muscle_naf_msgs/msg/Name' -> .msg file: installed share dir first, else msg_defs/."""
    candidates = []
    try:
        from ament_index_python.packages import get_package_share_directory
        candidates.append(pathlib.Path(get_package_share_directory(CUSTOM_PACKAGE)) / 'msg')
    except Exception:  # not installed / no ament index: fall back to the source tree
        pass
    candidates.append(pathlib.Path(__file__).resolve().parents[1] / 'msg_defs' / 'msg')
    for folder in candidates:
        files = sorted(folder.glob('*.msg'))
        if files:
            return {f'{CUSTOM_PACKAGE}/msg/{f.stem}': f for f in files}
    return {}


@functools.lru_cache(maxsize=1)
def build_typestore():
    """A rosbags Jazzy typestore with the custom muscle_naf_msgs types registered."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name, path in msg_files().items():
        types.update(get_types_from_msg(path.read_text(encoding='utf-8'), name))
    store.register(types)
    return store


# ---------------------------------------------------------------------------- CDR bytes
def header_stamp(type_name: str, data: bytes, header_first=frozenset()):
    """(sec, nanosec) of the std_msgs/Header a message starts with, read from its CDR bytes
    (MarkerArray: the first marker's header); None if it has none.

    header_first: further types whose first field is a std_msgs/msg/Header."""
    if type_name in HEADER_FIRST or type_name in header_first:
        offset = 4
    elif type_name == 'visualization_msgs/msg/MarkerArray':
        offset = 8  # uint32 sequence length, then the first Marker (starts with a Header)
        if len(data) < 8 or struct.unpack_from('<I' if data[1] else '>I', data, 4)[0] == 0:
            return None
    else:
        return None
    if len(data) < offset + 8:
        return None
    return struct.unpack_from('<iI' if data[1] else '>iI', data, offset)


def episode_step(data: bytes):
    """(episode, step) of a STEP_TAGGED message (std_msgs/Header, then uint32 episode and
    uint32 step), read from its CDR bytes without deserialising; None if truncated."""
    if len(data) < 16:
        return None
    end = '<' if data[1] else '>'
    # header: stamp (8 bytes), frame_id (uint32 length with the NUL, then its bytes); then
    # the uint32s, aligned to 4 from the start of the payload (after the 4-byte prefix)
    length = struct.unpack_from(end + 'I', data, 12)[0]
    offset = 4 + ((12 + length + 3) & ~3)
    if len(data) < offset + 8:
        return None
    return struct.unpack_from(end + 'II', data, offset)


# Messages with an episode field: the recorder files them by it.
EPISODE_TAGGED = {f'muscle_naf_msgs/msg/{n}' for n in
                  ('StepFeedback', 'MuscleExcitation', 'EpisodeSummary')}
# Those whose episode and step follow the header (episode_step reads them).
STEP_TAGGED = {'muscle_naf_msgs/msg/StepFeedback', 'muscle_naf_msgs/msg/MuscleExcitation'}

HEADER_FIRST = {
    'geometry_msgs/msg/PoseStamped', 'muscle_naf_msgs/msg/MuscleLayout',
    'muscle_naf_msgs/msg/StepFeedback', 'muscle_naf_msgs/msg/MuscleExcitation',
    'muscle_naf_msgs/msg/EpisodeSummary', 'muscle_naf_msgs/msg/SkeletonModel',
    'sensor_msgs/msg/JointState',
}


def import_type(type_name: str):
    """'pkg/msg/Name' -> the rclpy message class."""
    import importlib
    pkg, kind, name = type_name.split('/')
    return getattr(importlib.import_module(f'{pkg}.{kind}'), name)


# ---------------------------------------------------------------------------- QoS conversion
def rclpy_qos_to_rosbags(profile):
    """rclpy QoSProfile -> rosbags.interfaces.Qos (enum values are the rmw ones in both)."""
    from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                    QosReliability, QosTime)

    def dur(d):
        ns = d.nanoseconds
        return QosTime(ns // 10**9, ns % 10**9)

    def enum(cls, value, unknown):
        try:
            return cls(int(value))
        except ValueError:
            return cls(unknown)

    return Qos(
        history=enum(QosHistory, profile.history, QosHistory.UNKNOWN.value),
        depth=int(profile.depth),
        reliability=enum(QosReliability, profile.reliability, QosReliability.UNKNOWN.value),
        durability=enum(QosDurability, profile.durability, QosDurability.UNKNOWN.value),
        deadline=dur(profile.deadline),
        lifespan=dur(profile.lifespan),
        liveliness=enum(QosLiveliness, profile.liveliness, QosLiveliness.UNKNOWN.value),
        liveliness_lease_duration=dur(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


def rosbags_qos_to_rclpy(qos_list, min_depth: int = 0):
    """QoS for a replay publisher from a bag's offered_qos_profiles (like `ros2 bag play`).

    Reliability and durability come from the recorded profiles (reliable only if every
    recorded publisher was reliable; transient-local if any was); depth is the largest
    recorded depth, at least min_depth. No profile -> reliable, volatile.
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rosbags.interfaces import QosDurability, QosReliability
    depth = max([q.depth for q in qos_list if q.depth > 0] + [10, min_depth])
    reliable = all(q.reliability != QosReliability.BEST_EFFORT for q in qos_list)
    latched = any(q.durability == QosDurability.TRANSIENT_LOCAL for q in qos_list)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


# ---------------------------------------------------------------------------- reading bags
def is_bag_dir(path: pathlib.Path) -> bool:
    return path.is_dir() and (path / 'metadata.yaml').is_file()


def find_bags(args) -> tuple[list[pathlib.Path], list[str]]:
    """Expand BAG_OR_DIR arguments to bag directories.

    A bag directory (with metadata.yaml) is taken as is. Any other directory is searched
    recursively for bag directories; sub-directories that look like an unfinished bag (a
    .mcap/.db3 file but no metadata.yaml, e.g. left by a SIGKILL) are skipped with a warning
    (bag_recover makes them bags).
    Raises BagError for an argument that is neither.
    """
    bags: list[pathlib.Path] = []
    warnings: list[str] = []
    for arg in args:
        path = pathlib.Path(arg)
        if not path.exists():
            raise BagError(f'{arg}: no such file or directory')
        if is_bag_dir(path):
            bags.append(path)
            continue
        if path.is_file() and path.suffix in ('.mcap', '.db3') and is_bag_dir(path.parent):
            bags.append(path.parent)  # the storage file of a bag: take its bag directory
            continue
        if not path.is_dir():
            raise BagError(f'{arg}: not a rosbag2 bag (expected a bag directory with '
                           'metadata.yaml)')
        found = sorted({p.parent for p in path.rglob('metadata.yaml')})
        for sub in sorted(path.rglob('*')):
            if sub.is_dir() and not is_bag_dir(sub) and (
                    any(sub.glob('*.mcap')) or any(sub.glob('*.db3'))):
                from muscle_naf.bag_storage import storage_busy
                if any(storage_busy(f) for f in (*sub.glob('*.mcap'), *sub.glob('*.db3'))):
                    warnings.append(f'{sub}: skipped, being recorded (open in a running '
                                    'recorder)')
                    continue
                warnings.append(f'{sub}: skipped, no metadata.yaml (bag never closed, e.g. '
                                'recorder killed with SIGKILL; `python -m '
                                'muscle_naf.bag_recover` repairs it)')
        if not found:
            raise BagError(f'{arg}: no rosbag2 bag (metadata.yaml) in this directory')
        bags.extend(found)
    return bags, warnings


def read_bag(path, topics=None, msgtypes=None, decode=True):
    """Read a whole bag: (messages, connections_by_topic, custom_data).

    messages: list of (topic, msgtype, timestamp_ns, rawdata, decoded) in bag order,
    restricted to the given topics / message types; decoded is None unless decode.
    Every rosbags / storage / YAML failure becomes a BagError with a one-line reason.
    """
    from rosbags.highlevel import AnyReader
    path = pathlib.Path(path)
    if not is_bag_dir(path):
        raise BagError(f'{path}: not a rosbag2 bag (no metadata.yaml)')
    try:
        with AnyReader([path], default_typestore=build_typestore()) as reader:
            conns = [c for c in reader.connections
                     if (topics is None or c.topic in topics) and
                     (msgtypes is None or c.msgtype in msgtypes)]
            out = []
            if conns:
                for conn, stamp, raw in reader.messages(connections=conns):
                    out.append((conn.topic, conn.msgtype, stamp, bytes(raw),
                                reader.deserialize(raw, conn.msgtype) if decode else None))
            custom = read_custom_data(path)
            by_topic = {c.topic: c for c in reader.connections}
            return out, by_topic, custom
    except BagError:
        raise
    except Exception as exc:  # noqa: BLE001 - any failure of a bad bag is reported in one line
        raise BagError(f'{path}: unreadable bag: {one_line(exc)}') from None


def read_custom_data(path) -> dict:
    """custom_data of a bag's metadata.yaml ({} if none)."""
    from ruamel.yaml import YAML
    meta = YAML(typ='safe').load((pathlib.Path(path) / 'metadata.yaml').read_text('utf-8'))
    info = (meta or {}).get('rosbag2_bagfile_information') or {}
    return dict(info.get('custom_data') or {})


def one_line(exc: BaseException) -> str:
    text = ' '.join(str(exc).split()) or type(exc).__name__
    if len(text) > 300:
        text = text[:297] + '...'
    return f'{type(exc).__name__}: {text}'


def fail(prog: str, message: str, code: int = 2) -> int:
    print(f'{prog}: error: {message}', file=sys.stderr)
    return code
