"""Soak test of the lock-step training stack (a benchmark, not run in CI).

    python bench/soak.py --duration 600 --restart-every 120 --drop 0.01

Starts muscle_sim_node, a lossy relay (this file's `relay` command) and naf_agent_node as
separate processes on an isolated ROS_DOMAIN_ID (loopback), SIGKILLs and restarts the
simulator every --restart-every seconds, and reports: crashes (any process that died on its
own), episodes completed, steps lost per fault (partial episodes discarded), recovery time
after each restart, and the agent's RSS over time (memory must not grow beyond the replay
buffer). Everything goes to --run-dir (default: a fresh folder under runs/); the summary is
printed as JSON and written to <run-dir>/soak.json.

    python bench/soak.py relay --drop 0.01 [--seed 0] [--drop-terminal 0.5]

The relay alone: step_feedback_raw -> step_feedback and excitation -> excitation_raw (in its
namespace), dropping each message with probability --drop. The simulator is started with
`-r step_feedback:=step_feedback_raw -r excitation:=excitation_raw`, so the agent talks to
the relay unchanged. The fault tests (test/test_faults.py) use it too.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import random
import re
import signal
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


# --------------------------------------------------------------------------------------
# The lossy relay
# --------------------------------------------------------------------------------------
def run_relay(drop: float, seed: int, drop_terminal: float = 0.0) -> int:
    """Forward both ways, dropping each message with probability drop; and the first copy of
    each terminal feedback with probability drop_terminal (later copies pass)."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node

    from muscle_naf.ros_common import STREAM_QOS, sigterm_as_keyboard_interrupt
    from muscle_naf_msgs.msg import MuscleExcitation, StepFeedback

    sigterm_as_keyboard_interrupt()
    rclpy.init()
    node = Node('lossy_relay')
    rng = random.Random(seed)
    counts = {'feedback_in': 0, 'feedback_dropped': 0, 'excitation_in': 0,
              'excitation_dropped': 0, 'terminal_dropped': 0}
    terminals_seen = set()

    def forward(pub, kind):
        def cb(msg):
            counts[kind + '_in'] += 1
            if kind == 'feedback' and (msg.terminal or msg.truncated) and \
                    (msg.episode, msg.step) not in terminals_seen:
                terminals_seen.add((msg.episode, msg.step))
                if rng.random() < drop_terminal:
                    counts['terminal_dropped'] += 1
                    return
            if rng.random() < drop:
                counts[kind + '_dropped'] += 1
                return
            pub.publish(msg)
        return cb

    pub_fb = node.create_publisher(StepFeedback, 'step_feedback', STREAM_QOS)
    pub_ex = node.create_publisher(MuscleExcitation, 'excitation_raw', STREAM_QOS)
    node.create_subscription(StepFeedback, 'step_feedback_raw', forward(pub_fb, 'feedback'),
                             STREAM_QOS)
    node.create_subscription(MuscleExcitation, 'excitation', forward(pub_ex, 'excitation'),
                             STREAM_QOS)
    node.get_logger().info(f'relay dropping {drop:.3%} of the messages')

    def report():
        print('RELAY ' + json.dumps(counts), flush=True)
    node.create_timer(5.0, report)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        report()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


# --------------------------------------------------------------------------------------
# The soak run
# --------------------------------------------------------------------------------------
def executable(name: str) -> str:
    from ament_index_python.packages import get_package_prefix
    return str(pathlib.Path(get_package_prefix('muscle_naf'), 'lib', 'muscle_naf', name))


def rss_mib(pid: int) -> float | None:
    try:
        for line in pathlib.Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


class Child:
    def __init__(self, name, argv, env, log_dir):
        self.name = name
        self.log_path = log_dir / f'{name}.log'
        self.log = open(self.log_path, 'a')
        self.proc = subprocess.Popen(argv, env=env, stdout=self.log, stderr=subprocess.STDOUT,
                                     start_new_session=True)

    def stop(self, sig=signal.SIGINT, timeout=20.0):
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.log.flush()
        return self.proc.returncode


LOG_LINE = re.compile(r'\[(\d+\.\d+)\] \[naf_agent_node\]: (.*)')


def per_kill_figures(agent_log: str, kill_walls: list) -> list:
    """For each simulator kill, from the agent's log: when the agent noticed (timeout), when
    feedback came again (the restarted simulator), the partial-episode steps discarded."""
    lines = [(float(m.group(1)), m.group(2)) for m in LOG_LINE.finditer(agent_log)]
    out = []
    for i, kill in enumerate(kill_walls):
        end = kill_walls[i + 1] if i + 1 < len(kill_walls) else float('inf')
        mine = [(t, text) for t, text in lines if kill <= t < end]
        noticed = next((t for t, text in mine if 'simulator considered gone' in text
                        or 'the simulator restarted' in text), None)
        back = next((t for t, text in mine if 'is back' in text
                     or 'the simulator restarted' in text), None)
        lost = next((int(m.group(1)) for _, text in mine[:4] for m in
                     [re.search(r'\((\d+) steps\): (simulator timeout|the simulator restarted)',
                                text)] if m), 0)
        out.append({'noticed_after_s': None if noticed is None else round(noticed - kill, 2),
                    'feedback_again_after_s': None if back is None else round(back - kill, 2),
                    'steps_discarded': lost})
    return out


def sim_argv(args, env_file):
    return [executable('muscle_sim_node'), '--ros-args', '--params-file', str(env_file),
            '-p', f'seed:={args.seed}', '-p', f'feedback_timeout:={args.feedback_timeout}',
            '-p', f'max_episode_steps:={args.episode_steps}',
            '-r', 'step_feedback:=step_feedback_raw', '-r', 'excitation:=excitation_raw']


def soak(args) -> int:
    from muscle_naf.isolation import claim_domain_id
    domain = claim_domain_id()
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    stamp = datetime.datetime.now().strftime('%Y%m%d_%H%M%S')
    run_dir = pathlib.Path(args.run_dir or ROOT / 'runs' / f'soak_{stamp}').resolve()
    logs = run_dir / 'logs'
    logs.mkdir(parents=True, exist_ok=True)
    env_file = ROOT / 'config' / f'{args.env}.yaml'
    print(f'soak: {args.duration:.0f} s, sim SIGKILLed every {args.restart_every:.0f} s, '
          f'{args.drop:.1%} of messages dropped, ROS_DOMAIN_ID={domain}, run dir {run_dir}',
          flush=True)
    overrides = [f'checkpoint_interval={args.checkpoint_interval}',
                 f'buffer_capacity={args.buffer_capacity}']
    agent_argv = [executable('naf_agent_node'), '--ros-args', '-p', 'mode:=train',
                  '-p', f'run_dir:={run_dir}', '-p', 'train_steps:=0', '-p', 'eval_episodes:=0',
                  '-p', f'simulator_timeout:={args.simulator_timeout}',
                  '-p', 'progress_period:=30.0', '-p', 'overrides:=' + json.dumps(overrides)]
    relay = Child('relay', [sys.executable, __file__, 'relay', '--drop', str(args.drop),
                            '--seed', str(args.seed)], env, logs)
    sim = Child('sim', sim_argv(args, env_file), env, logs)
    agent = Child('agent', agent_argv, env, logs)
    t0 = time.monotonic()
    crashes, kills, kill_walls, rss = [], [], [], []
    next_kill = t0 + args.restart_every
    next_rss = t0 + args.rss_every  # after start-up (imports, torch)
    try:
        while time.monotonic() - t0 < args.duration:
            now = time.monotonic()
            for child in (relay, sim, agent):
                if child.proc.poll() is not None:
                    crashes.append({'process': child.name, 'code': child.proc.returncode,
                                    't_s': round(now - t0, 1)})
                    raise RuntimeError(f'{child.name} died (exit {child.proc.returncode}); '
                                       f'see {child.log_path}')
            if now >= next_rss:
                rss.append((round(now - t0, 1), rss_mib(agent.proc.pid)))
                next_rss = now + args.rss_every
            if now >= next_kill:
                sim.proc.kill()
                sim.proc.wait()
                kills.append(round(time.monotonic() - t0, 2))
                kill_walls.append(time.time())
                time.sleep(args.down_time)
                sim = Child('sim', sim_argv(args, env_file), env, logs)
                next_kill = time.monotonic() + args.restart_every
                print(f'soak: t={kills[-1]:.0f} s: simulator killed and restarted', flush=True)
            time.sleep(0.2)
    except KeyboardInterrupt:
        print('soak: interrupted', flush=True)
    except RuntimeError as err:
        print(f'soak: {err}', flush=True)
    wall = time.monotonic() - t0
    agent_code = agent.stop()
    sim_code = sim.stop()
    relay_code = relay.stop()
    if agent_code != 0:
        crashes.append({'process': 'agent', 'code': agent_code, 'at': 'stop'})
    stats = json.loads((run_dir / 'training.json').read_text()) \
        if (run_dir / 'training.json').is_file() else {}
    rows = [line.split(',') for line in (run_dir / 'episodes_train.csv').read_text().splitlines()
            if line and not line.startswith('mode,')] \
        if (run_dir / 'episodes_train.csv').is_file() else []
    relay_counts = {}
    for line in relay.log_path.read_text().splitlines():
        if line.startswith('RELAY '):
            relay_counts = json.loads(line[6:])
    faults = stats.get('faults', {})
    per_kill = per_kill_figures((logs / 'agent.log').read_text(), kill_walls)
    values = [v for _, v in rss if v is not None]
    half = values[len(values) // 2:] or values
    summary = {
        'command': ' '.join(sys.argv),
        'duration_s': round(wall, 1),
        'crashes': crashes,
        'exit_codes': {'agent': agent_code, 'sim (last)': sim_code, 'relay': relay_code},
        'sim_kills': len(kills), 'kill_times_s': kills,
        'episodes_completed': len(rows),
        'episodes_successful': sum(int(r[6]) for r in rows),
        'agent_total_steps': stats.get('total_steps'),
        'steps_per_s': round(stats.get('steps_per_s', 0.0), 1),
        'faults': faults,
        'per_kill': per_kill,
        'steps_discarded_per_kill': [k['steps_discarded'] for k in per_kill],
        'episodes_discarded_other': faults.get('episodes_discarded', 0) - sum(
            1 for k in per_kill if k['steps_discarded']),
        'relay': relay_counts,
        'rss_mib': {'first': values[0] if values else None,
                    'min': min(values) if values else None,
                    'max': max(values) if values else None,
                    'last': values[-1] if values else None,
                    'max_growth_second_half': round(max(half) - min(half), 1) if half else None,
                    'samples': rss},
        'buffer_capacity': args.buffer_capacity,
        'buffer_bytes_mib': round(args.buffer_capacity * (2 * 3 + 6 + 2) * 4 / 2**20, 2),
    }
    (run_dir / 'soak.json').write_text(json.dumps(summary, indent=2))
    print(json.dumps({k: v for k, v in summary.items() if k != 'rss_mib'}, indent=2))
    print('rss_mib: ' + json.dumps({k: v for k, v in summary['rss_mib'].items() if k != 'samples'}))
    ok = not crashes and len(rows) > 0
    return 0 if ok else 1


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ['relay']:
        ap = argparse.ArgumentParser(prog='soak.py relay')
        ap.add_argument('--drop', type=float, default=0.01)
        ap.add_argument('--seed', type=int, default=0)
        ap.add_argument('--drop-terminal', type=float, default=0.0)
        a = ap.parse_args(argv[1:])
        return run_relay(a.drop, a.seed, a.drop_terminal)
    ap = argparse.ArgumentParser(prog='soak.py', description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--duration', type=float, default=600.0, help='seconds (default 600)')
    ap.add_argument('--restart-every', type=float, default=120.0,
                    help='SIGKILL + restart the simulator every S seconds (default 120)')
    ap.add_argument('--down-time', type=float, default=1.0,
                    help='seconds between the kill and the restart')
    ap.add_argument('--drop', type=float, default=0.01, help='fraction of messages dropped')
    ap.add_argument('--env', default='point2d_6')
    ap.add_argument('--episode-steps', type=int, default=100, help='max_episode_steps')
    ap.add_argument('--feedback-timeout', type=float, default=0.2,
                    help='sim: republish the last feedback after S s without an excitation')
    ap.add_argument('--simulator-timeout', type=float, default=2.0,
                    help='agent: a simulator silent for S s is gone')
    ap.add_argument('--checkpoint-interval', type=int, default=5000)
    ap.add_argument('--buffer-capacity', type=int, default=50000)
    ap.add_argument('--rss-every', type=float, default=10.0)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--run-dir', default='')
    return soak(ap.parse_args(argv))


if __name__ == '__main__':
    sys.exit(main())
