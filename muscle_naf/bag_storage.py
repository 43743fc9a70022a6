"""The recorder's storage: rosbag2 bags that a SIGKILL cannot take, and what a cut one holds.

McapBagWriter  a rosbag2 MCAP bag written with the `mcap` library: small chunks, each flushed
               to the OS when the recorder asks (an episode ended, or every flush_period), and
               only ever appended, so a killed recorder leaves every flushed chunk intact.
RosbagsBagWriter  rosbags' rosbag2 Writer (sqlite3; MCAP for comparison), flushed through its
               storage objects (MCAP: close the pending chunk; sqlite3: commit, WAL journal).
BagSink        one open bag of the recorder: connections, counts, episodes, flush state.
FileSyncer     a thread that fdatasyncs the flushed files (a crash of the machine, not only
               of the process, keeps what was synced).
write_metadata()  a bag's metadata.yaml (rosbag2 version 8, rosbags' layout).
No rclpy import.
"""
from __future__ import annotations

import dataclasses
import fcntl
import io
import json
import os
import pathlib
import threading
import time

from muscle_naf.bag_common import BAG_VERSION, CD_PREFIX

CHUNK_SIZE = 1 << 20   # a chunk is also cut when it grows past this (between flushes)
SYNCFS_ABOVE = 16      # more files than this to sync in one round: one syncfs instead
ROS_DISTRO = 'jazzy'


# ---------------------------------------------------------------------------- metadata.yaml
def dump_qos(qos_list) -> str:
    """offered_qos_profiles as rosbag2 version 8 stores it (a YAML string)."""
    from rosbags.rosbag2.metadata import dump_qos_v8
    return dump_qos_v8(list(qos_list))


@dataclasses.dataclass
class TopicInfo:
    name: str
    type: str
    qos: str            # offered_qos_profiles, version 8 string
    type_hash: str      # RIHS01
    count: int = 0


def metadata_dict(storage_id: str, files: list[str], topics: list[TopicInfo], start: int,
                  end: int, custom: dict) -> dict:
    """rosbag2_bagfile_information as rosbags' Writer lays it out (start/end: ns, or no
    messages: start 2**63-1, end 0)."""
    count = sum(t.count for t in topics)
    duration = max(0, end - start) if count else 0
    start = start if count else 2**63 - 1
    return {
        'version': BAG_VERSION,
        'storage_identifier': storage_id,
        'relative_file_paths': list(files),
        'duration': {'nanoseconds': duration},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': count,
        'topics_with_message_count': [
            {'topic_metadata': {'name': t.name, 'type': t.type, 'serialization_format': 'cdr',
                                'offered_qos_profiles': t.qos,
                                'type_description_hash': t.type_hash},
             'message_count': t.count} for t in topics],
        'compression_format': '',
        'compression_mode': '',
        'files': [{'path': f, 'starting_time': {'nanoseconds_since_epoch': start},
                   'duration': {'nanoseconds': duration},
                   'message_count': count if len(files) == 1 else 0} for f in files],
        'custom_data': {k: str(v) for k, v in custom.items()} or None,
        'ros_distro': ROS_DISTRO,
    }


def embedded_text(info: dict) -> str:
    """The serialized_metadata of the file's `rosbag2` metadata record: YAML in its JSON
    form (flow style; any YAML parser reads it; 0.01 ms instead of ruamel's 2-7 ms, which
    matters with a bag per episode)."""
    return json.dumps(info, sort_keys=True)


def yaml_text(data) -> str:
    from ruamel.yaml import YAML
    yaml = YAML(typ='safe')
    yaml.default_flow_style = False
    out = io.StringIO()
    yaml.dump(data, out)
    return out.getvalue()


def write_metadata(bag_dir: pathlib.Path, info: dict) -> pathlib.Path:
    """Write <bag_dir>/metadata.yaml atomically (temporary file, then rename)."""
    path = pathlib.Path(bag_dir) / 'metadata.yaml'
    tmp = path.with_suffix('.yaml.tmp')
    tmp.write_text(yaml_text({'rosbag2_bagfile_information': info}), 'utf-8')
    tmp.replace(path)
    return path


# ---------------------------------------------------------------------------- writers
def lock_storage(path) -> int:
    """An exclusive flock on a storage file, held while a writer has it open (the kernel drops
    it when the process dies, SIGKILL included): bag_recover and the tools leave a locked bag
    alone. Returns the descriptor holding the lock; BlockingIOError if someone holds it."""
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise
    return fd


def storage_busy(path) -> bool:
    """A writer (a running recorder) holds the file's lock."""
    try:
        os.close(lock_storage(path))
    except BlockingIOError:
        return True
    except OSError:
        return False
    return False


class McapBagWriter:
    """A rosbag2 MCAP bag (profile ros2, ros2msg schemas, channel metadata
    offered_qos_profiles + topic_type_hash), written with the mcap library.

    The bag's metadata goes into the file twice, as rosbag2 does: a `rosbag2` metadata record
    at the start (custom_data known when the bag opens: what bag_recover restores) and the
    final one at close. flush() ends the pending chunk and hands everything to the OS."""

    storage_id = 'mcap'

    def __init__(self, bag_dir: pathlib.Path, custom: dict, chunk_size: int = CHUNK_SIZE):
        from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer
        bag_dir = pathlib.Path(bag_dir)
        bag_dir.mkdir(parents=True)  # FileExistsError: never overwrite a bag
        self.bag_dir = bag_dir
        self.path = bag_dir / f'{bag_dir.name}.mcap'
        self.file = open(self.path, 'xb')
        fcntl.flock(self.file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)  # see lock_storage()
        self.mcap = Writer(self.file, chunk_size=chunk_size, compression=CompressionType.NONE,
                           enable_crcs=True)
        self.mcap.start(profile='ros2',
                        library=f'muscle_naf episode_recorder ({LIBRARY_IDENTIFIER})')
        self.mcap.add_metadata('rosbag2', {'serialized_metadata': embedded_text(metadata_dict(
            self.storage_id, [self.path.name], [], 0, 0, custom))})
        self.file.flush()
        self.schemas: dict[str, int] = {}
        self.topics: dict[int, TopicInfo] = {}
        self.start, self.end = 2**63 - 1, 0

    def add_connection(self, topic, msgtype, msgdef: str, rihs01: str, qos_list) -> int:
        schema = self.schemas.get(msgtype)
        if schema is None:
            schema = self.schemas[msgtype] = self.mcap.register_schema(
                msgtype, 'ros2msg', msgdef.encode())
        qos = dump_qos(qos_list)
        cid = self.mcap.register_channel(topic, 'cdr', schema, {
            'offered_qos_profiles': qos, 'topic_type_hash': rihs01})
        self.topics[cid] = TopicInfo(topic, msgtype, qos, rihs01)
        return cid

    def write(self, conn: int, stamp: int, data: bytes):
        self.mcap.add_message(conn, stamp, data, stamp)
        self.topics[conn].count += 1
        if stamp < self.start:
            self.start = stamp
        if stamp > self.end:
            self.end = stamp

    def flush(self):
        self.mcap.flush()

    def close(self, custom: dict):
        info = metadata_dict(self.storage_id, [self.path.name], list(self.topics.values()),
                             self.start, self.end, custom)
        self.mcap.flush()
        self.mcap.add_metadata('rosbag2', {'serialized_metadata': embedded_text(info)})
        self.mcap.finish()
        self.file.close()
        write_metadata(self.bag_dir, info)

    def files(self):
        return [self.path]


class RosbagsBagWriter:
    """rosbags' rosbag2 Writer; flush() reaches into its storage object (pinned rosbags):
    MCAP closes the pending chunk (rosbags cuts one only at 1 MiB) and flushes the file,
    sqlite3 commits (WAL journal, synchronous=NORMAL: rosbag2's `resilient` preset)."""

    def __init__(self, bag_dir: pathlib.Path, custom: dict, storage: str = 'sqlite3'):
        from rosbags.rosbag2 import StoragePlugin, Writer
        plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
        self.storage_id = storage
        self.bag_dir = pathlib.Path(bag_dir)
        self.writer = Writer(self.bag_dir, version=BAG_VERSION, storage_plugin=plugin)
        self.writer.open()
        self.conns = {}
        self.lock = None
        files = self.files()
        if files:
            self.lock = lock_storage(files[0])
        st = self.writer.storage
        if storage == 'sqlite3' and hasattr(st, 'conn'):
            st.conn.commit()
            st.conn.execute('PRAGMA journal_mode=WAL')
            st.conn.execute('PRAGMA synchronous=NORMAL')

    def add_connection(self, topic, msgtype, msgdef: str, rihs01: str, qos_list) -> int:
        conn = self.writer.add_connection(topic, msgtype, msgdef=msgdef, rihs01=rihs01,
                                          offered_qos_profiles=qos_list)
        self.conns[conn.id] = conn
        return conn.id

    def write(self, conn: int, stamp: int, data: bytes):
        self.writer.write(self.conns[conn], stamp, data)

    def flush(self):
        st = self.writer.storage
        if hasattr(st, 'conn'):          # sqlite3
            st.conn.commit()
        elif hasattr(st, 'close_chunk'):  # MCAP
            if st.chunk.bio.tell():
                st.close_chunk()
            st.bio.flush()

    def close(self, custom: dict):
        for key, value in custom.items():
            self.writer.set_custom_data(key, str(value))
        st = self.writer.storage
        if self.storage_id == 'sqlite3' and hasattr(st, 'conn'):
            st.conn.commit()
            st.conn.execute('PRAGMA journal_mode=DELETE')  # a closed bag: one plain file
        self.writer.close()
        if self.lock is not None:
            os.close(self.lock)

    def files(self):
        return [p for p in self.bag_dir.iterdir()
                if p.suffix in ('.mcap', '.db3') or p.name.endswith('.db3-wal')]


class BagSink:
    """One open bag of the recorder: lazily added connections, counts, episodes, flushing."""

    def __init__(self, path: pathlib.Path, storage: str, typestore, custom: dict,
                 writer: str = 'mcap'):
        self.path = pathlib.Path(path)
        self.custom = {CD_PREFIX + k: str(v) for k, v in custom.items()}
        if callable(writer):  # a writer class of the same interface (bench)
            self.writer = writer(self.path, self.custom)
        elif storage == 'mcap' and writer == 'mcap':
            self.writer = McapBagWriter(self.path, self.custom)
        else:
            self.writer = RosbagsBagWriter(self.path, self.custom, storage)
        self.typestore = typestore
        self.connections = {}
        self.count = 0
        self.flushes = 0
        self.episodes: set[int] = set()
        self.superseded_at = None  # monotonic time a later bag was opened
        self.summarized = False  # last episode of this bag complete: its EpisodeSummary and
                                 # the StepFeedback of its final step both recorded
        self.dirty_since = None  # monotonic time of the oldest write not flushed yet
        self.flush_at = None     # flush once this time has come (an episode completed)

    def write(self, topic: str, type_name: str, qos_list, stamp: int, data: bytes, now=None):
        conn = self.connections.get(topic)
        if conn is None:
            msgdef, _ = self.typestore.generate_msgdef(type_name, ros_version=2)
            conn = self.writer.add_connection(topic, type_name, msgdef,
                                              self.typestore.hash_rihs01(type_name), qos_list)
            self.connections[topic] = conn
        self.writer.write(conn, stamp, data)
        self.count += 1
        if self.dirty_since is None:
            self.dirty_since = time.monotonic() if now is None else now

    def maybe_flush(self, now: float, period: float) -> bool:
        """Flush if an episode completed (flush_at passed) or data waited `period` s."""
        if self.dirty_since is None or period <= 0:
            return False
        if (self.flush_at is not None and now >= self.flush_at) or \
                now - self.dirty_since >= period:
            self.flush()
            return True
        return False

    def flush(self):
        self.writer.flush()
        self.flushes += 1
        self.dirty_since = self.flush_at = None

    def close(self):
        custom = dict(self.custom)
        custom[CD_PREFIX + 'episodes'] = ','.join(map(str, sorted(self.episodes)))
        self.writer.close(custom)

    def files(self):
        return self.writer.files()


class FileSyncer:
    """fdatasync of recently flushed files every `period` s, in a thread (the syscall releases
    the GIL; the recorder's callbacks go on). Paths, not descriptors: a file being closed by
    the recorder is synced through a descriptor of our own."""

    def __init__(self, period: float, on_error=None):
        self.period = period
        self.on_error = on_error
        self.pending: set = set()
        self.lock = threading.Lock()
        self.stopped = threading.Event()
        self.syncs = 0
        self.thread = None
        if period > 0:
            self.thread = threading.Thread(target=self._run, name='bag-fsync', daemon=True)
            self.thread.start()

    def add(self, *paths):
        if self.thread is not None:
            with self.lock:
                self.pending.update(pathlib.Path(p) for p in paths)

    def _run(self):
        while not self.stopped.wait(self.period):
            self.sync_now()

    def sync_now(self):
        with self.lock:
            paths, self.pending = self.pending, set()
        if len(paths) > SYNCFS_ABOVE and self._syncfs(next(iter(paths))):
            return  # many files (a bag per episode): one syncfs of their filesystem instead
        for path in sorted(paths, key=lambda p: p.is_dir()):  # files first, then folders
            try:
                fd = os.open(path, os.O_RDONLY)
                try:
                    (os.fsync if path.is_dir() else os.fdatasync)(fd)
                finally:
                    os.close(fd)
                self.syncs += 1
            except OSError as exc:
                if self.on_error is not None and exc.errno != 2:  # a renamed .tmp: fine
                    self.on_error(f'fsync {path}: {exc.strerror}')

    def _syncfs(self, path) -> bool:
        """Linux syncfs(2) of the filesystem holding path; False if unavailable."""
        try:
            import ctypes
            libc = ctypes.CDLL(None, use_errno=True)
            fd = os.open(path if path.exists() else path.parent, os.O_RDONLY)
        except (OSError, AttributeError):
            return False
        try:
            if libc.syncfs(fd) != 0:
                return False
        except AttributeError:
            return False
        finally:
            os.close(fd)
        self.syncs += 1
        return True

    def stop(self):
        self.stopped.set()
        if self.thread is not None:
            self.thread.join(timeout=5)
            self.sync_now()
