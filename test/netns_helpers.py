"""Private networks of Linux network namespaces for tests that run nodes "on other hosts".

PrivateNet(tag) makes a namespace holding only a bridge (the "switch") and, per host, a
namespace of its own linked to that bridge by one veth pair, created directly between the
two namespaces (never in the machine's own namespace). Nothing links them to the root
namespace's interfaces and no namespace has a default route, so nothing sent in them (DDS
multicast discovery included) can leave the machine. teardown() kills every process left in
the namespaces and deletes them (the veths and the bridge go with them).

Fast DDS between namespaces: the namespaces share /dev/shm and the host name. Fast DDS 2.14
tells hosts apart by a hash of their IPv4 addresses, so each namespace is another host to it
and its shared-memory transport is not used between them (checked: the cut link stops the
traffic with or without the setting below). netns_ros_env still sets
FASTDDS_BUILTIN_TRANSPORTS=UDPv4, so that a Fast DDS that took the namespaces for one host
could not carry the traffic past the network through /dev/shm.
"""
from __future__ import annotations

import csv
import os
import pathlib
import shutil
import signal
import subprocess
import time

import numpy as np

BRIDGE = 'br0'
HOST_DEV = 'eth0'        # the host's end of its veth, inside its namespace


def ip(*args, check=True, timeout=10.0) -> subprocess.CompletedProcess:
    """Run `ip args...` (iproute2); raises RuntimeError with ip's message on failure."""
    res = subprocess.run(['ip', *args], capture_output=True, text=True, timeout=timeout)
    if check and res.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {(res.stderr or res.stdout).strip()}")
    return res


def netns_unavailable(probe_name: str) -> str | None:
    """Why namespaces cannot be made here (a skip reason), or None if they can."""
    if not hasattr(os, 'geteuid') or os.geteuid() != 0:
        return 'needs root (ip netns add, veth pairs)'
    if shutil.which('ip') is None:
        return 'iproute2 (the ip command) is not installed'
    res = ip('netns', 'add', probe_name, check=False)
    if res.returncode != 0:
        return f'ip netns add failed: {(res.stderr or res.stdout).strip()}'
    ip('netns', 'del', probe_name, check=False)
    return None


def netns_pids(ns: str) -> list[int]:
    res = ip('netns', 'pids', ns, check=False)
    return [int(p) for p in res.stdout.split()] if res.returncode == 0 else []


def remove_stale(prefix: str) -> list[str]:
    """Delete the namespaces '<prefix><pid>-...' that a test process which no longer runs left
    behind (killed before its teardown), if no process is left in them; returns their names."""
    removed = []
    for name in ip('-all', 'netns', 'list', check=False).stdout.split():
        head = name[len(prefix):].split('-', 1)[0]
        if not name.startswith(prefix) or not head.isdigit() or \
                pathlib.Path(f'/proc/{head}').exists() or netns_pids(name):
            continue
        if ip('netns', 'del', name, check=False).returncode == 0:
            removed.append(name)
    return removed


class PrivateNet:
    """A bridge namespace and one namespace per host on subnet 10.203.<subnet>.0/24."""

    def __init__(self, tag: str, subnet: int):
        self.tag, self.subnet = tag, subnet
        self.bridge_ns = f'{tag}-br'
        self.hosts: dict[str, tuple[str, str, str]] = {}   # name -> (netns, bridge port, addr)
        self.namespaces: list[str] = []
        try:
            self._add_ns(self.bridge_ns)
            self.run(self.bridge_ns, 'link', 'set', 'lo', 'up')
            self.run(self.bridge_ns, 'link', 'add', BRIDGE, 'type', 'bridge', 'stp_state', '0',
                     'forward_delay', '0', 'mcast_snooping', '0')   # multicast to every port
            self.run(self.bridge_ns, 'link', 'set', BRIDGE, 'up')
        except BaseException:
            self.teardown()
            raise

    def _add_ns(self, ns):
        ip('netns', 'add', ns)
        self.namespaces.append(ns)

    def run(self, ns: str, *args, check=True):
        """`ip -n ns args...`."""
        return ip('-n', ns, *args, check=check)

    def add_host(self, name: str) -> str:
        """A namespace '<tag>-<name>' linked to the bridge; returns its address."""
        ns, port = f'{self.tag}-{name}', f'p{len(self.hosts)}'
        addr = f'10.203.{self.subnet}.{len(self.hosts) + 2}'
        self._add_ns(ns)
        # Both ends are created in their namespaces at once: the veth never exists in the
        # root namespace.
        self.run(self.bridge_ns, 'link', 'add', port, 'type', 'veth', 'peer', 'name', HOST_DEV,
                 'netns', ns)
        self.run(self.bridge_ns, 'link', 'set', port, 'master', BRIDGE)
        self.run(self.bridge_ns, 'link', 'set', port, 'up')
        self.run(ns, 'link', 'set', 'lo', 'up')
        self.run(ns, 'addr', 'add', f'{addr}/24', 'dev', HOST_DEV)
        self.run(ns, 'link', 'set', HOST_DEV, 'up')
        # SPDP multicast (239.255.0.1) needs a route; there is no default route at all.
        self.run(ns, 'route', 'add', '224.0.0.0/4', 'dev', HOST_DEV)
        self.hosts[name] = (ns, port, addr)
        return addr

    def links(self, ns: str) -> set:
        """The interface names in namespace ns."""
        lines = self.run(ns, '-o', 'link', 'show').stdout.splitlines()
        return {line.split(':')[1].strip().split('@')[0] for line in lines}

    def netns(self, name: str) -> str:
        return self.hosts[name][0]

    def argv(self, name: str, argv: list[str]) -> list[str]:
        """argv run inside host name's namespace (ip netns exec execs it: same pid)."""
        return ['ip', 'netns', 'exec', self.netns(name), *argv]

    def link(self, name: str, up: bool):
        """Cut (or restore) host name's link: its port on the bridge, `ip link set p down`.
        The host's own interface keeps its address and routes (it only loses carrier)."""
        self.run(self.bridge_ns, 'link', 'set', self.hosts[name][1], 'up' if up else 'down')

    def routes(self, name: str) -> str:
        return self.run(self.netns(name), 'route', 'show', 'table', 'all').stdout

    def teardown(self) -> list[str]:
        """Kill every process in the namespaces, delete them; returns the problems met."""
        problems = []
        for ns in self.namespaces:
            for sig in (signal.SIGTERM, signal.SIGKILL):
                pids = netns_pids(ns)
                for pid in pids:
                    try:
                        os.kill(pid, sig)
                    except ProcessLookupError:
                        pass
                deadline = time.monotonic() + (3.0 if sig == signal.SIGTERM else 5.0)
                while pids and netns_pids(ns) and time.monotonic() < deadline:
                    time.sleep(0.05)
            if netns_pids(ns):
                problems.append(f'{ns}: processes left {netns_pids(ns)}')
        for ns in reversed(self.namespaces):
            res = ip('netns', 'del', ns, check=False)
            if res.returncode != 0:
                problems.append(f'ip netns del {ns}: {res.stderr.strip()}')
        self.namespaces.clear()
        return problems


def netns_ros_env(base: dict, log_dir: pathlib.Path) -> dict:
    """A node's environment: discovery over the subnet, UDP only (see the module doc)."""
    env = dict(base)
    for key in ('ROS_STATIC_PEERS', 'ROS_LOCALHOST_ONLY', 'FASTRTPS_DEFAULT_PROFILES_FILE',
                'FASTDDS_DEFAULT_PROFILES_FILE', 'ROS_DISCOVERY_SERVER'):
        env.pop(key, None)
    env.update(PYTHONUNBUFFERED='1', ROS_AUTOMATIC_DISCOVERY_RANGE='SUBNET',
               FASTDDS_BUILTIN_TRANSPORTS='UDPv4', ROS_LOG_DIR=str(log_dir),
               RMW_IMPLEMENTATION='rmw_fastrtps_cpp')
    return env


def _parent_death_signal():
    """preexec_fn: the child gets SIGTERM when the test process dies (even by SIGKILL, when no
    teardown runs), so no node outlives it. Linux prctl(PR_SET_PDEATHSIG); kept across the
    exec of `ip netns exec` and of the node (neither is set-user-ID)."""
    try:
        import ctypes
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    return lambda: prctl(1, int(signal.SIGTERM), 0, 0, 0)   # PR_SET_PDEATHSIG


_PDEATHSIG = _parent_death_signal()


class NodeProcess:
    """A node process whose output goes to a file (read at any time, no pipe to fill)."""

    def __init__(self, argv, env, log: pathlib.Path):
        self.log_path = log
        self.log = open(log, 'a')
        self.proc = subprocess.Popen(argv, env=env, stdout=self.log, stderr=subprocess.STDOUT,
                                     text=True, preexec_fn=_PDEATHSIG)

    def output(self) -> str:
        if not self.log.closed:
            self.log.flush()
        return self.log_path.read_text(errors='replace')

    def stop(self, sig=signal.SIGINT, timeout=30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        if not self.log.closed:
            self.log.close()
        return self.proc.returncode


EPISODE_COLUMNS = ('mode', 'namespace', 'episode', 'length', 'return', 'final_distance',
                   'success', 'total_steps')   # the order when the file has no header row


def episode_rows(path: pathlib.Path) -> list[dict]:
    """The agent's episodes_<mode>.csv as dicts (columns by the header row if there is one,
    else EPISODE_COLUMNS; a row being written, i.e. incomplete, left out)."""
    if not path.is_file():
        return []
    out, columns = [], EPISODE_COLUMNS
    with open(path, newline='') as f:
        for i, row in enumerate(csv.reader(f)):
            if i == 0 and row and row[0] == 'mode':
                columns = tuple(row)
                continue
            if len(row) != len(columns):
                continue
            r = dict(zip(columns, row))
            try:
                out.append({'mode': r['mode'], 'namespace': r['namespace'],
                            'episode': int(r['episode']), 'steps': int(r['length']),
                            'success': r['success'].strip().lower() in ('1', 'true'),
                            'total_steps': int(r['total_steps'])})
            except (KeyError, ValueError):
                continue   # the last line, half written
    return out


def back_buffer_blocks(st: dict, lengths: list[int], hindsight: bool, future: int):
    """The back buffer of a checkpoint (oldest row first) cut into the logged episodes of
    `lengths` (the order they ended = the order they were pushed). With hindsight an episode
    of s steps is 2 s + future (s - 1) rows (step, its relabelled copy, ..., then the 'future'
    copies). Matched from the newest episode back, so a ring that wrapped is checked as far
    as it reaches. Returns ([(length, ends terminal)] newest first, rows left unmatched at the
    old end (> 0 only if the ring wrapped)); AssertionError if a block is not one episode."""
    rows = st['buffer'].numpy()
    size, pos = int(st['buffer_size']), int(st['buffer_pos'])
    assert size == len(rows)
    if pos < size:   # a full ring: pos is its oldest row (not full: pos == size)
        rows = np.concatenate([rows[pos:], rows[:pos]])
    out, end = [], len(rows)
    for s in reversed(lengths):
        n = (2 * s + future * (s - 1)) if hindsight else s
        if n > end:
            break
        block = rows[end - n:end]
        played = block[0:2 * s:2] if hindsight else block
        assert len(played) == s and np.all(played[:, :3] == played[0, :3]), \
            f'rows {end - n}..{end} are not one episode of {s} steps'
        out.append((s, bool(played[-1, 3 + 6 + 1] == 0.0)))   # not_done 0: terminal
        end -= n
    return out, end
