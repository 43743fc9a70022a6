"""Faults survived by the running stack (real processes, real DDS, real files).

- the simulator SIGKILLed mid-training and restarted (its episode count starts at 0 again);
- the agent SIGKILLed and resumed from its checkpoint, also from a truncated one;
- messages lost between agent and simulator (the lossy relay of bench/soak.py);
- the recorder SIGKILLed inside a bringup run.

Figures (recovery times, steps lost) are printed; run with -s to see them.
"""
import json
import pathlib
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from ros_helpers import ROOT, ros_env, stop, wait_for

CONFIG = ROOT / 'config'
EPISODE_STEPS = 20


def executable(name):
    from ament_index_python.packages import get_package_prefix
    return str(pathlib.Path(get_package_prefix('muscle_naf'), 'lib', 'muscle_naf', name))


class Node:
    """A node process whose output goes to a file (read at any time, no pipe to fill)."""

    def __init__(self, argv, log: pathlib.Path):
        self.log_path = log
        self.log = open(log, 'a')
        self.proc = subprocess.Popen(argv, env=ros_env(), stdout=self.log,
                                     stderr=subprocess.STDOUT, text=True)

    def output(self) -> str:
        if not self.log.closed:
            self.log.flush()
        return self.log_path.read_text()

    def stop(self, sig=signal.SIGINT, timeout=30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.log.close()
        return self.proc.returncode


def start_sim(tmp, *extra, name='sim', seed=1, feedback_timeout=0.2, steps=EPISODE_STEPS):
    argv = [executable('muscle_sim_node'), '--ros-args', '--params-file',
            str(CONFIG / 'point2d_6.yaml'), '-p', f'seed:={seed}',
            '-p', f'max_episode_steps:={steps}',
            '-p', f'feedback_timeout:={feedback_timeout}', *extra]
    return Node(argv, tmp / f'{name}.log')


def start_agent(run_dir, *extra, name='agent', overrides=('warmup_steps=50',
                                                          'checkpoint_interval=0')):
    argv = [executable('naf_agent_node'), '--ros-args', '-p', 'mode:=train',
            '-p', f'run_dir:={run_dir}', '-p', 'eval_episodes:=0', '-p', 'progress_period:=0.0',
            '-p', 'simulator_timeout:=1.0', '-p', 'overrides:=' + json.dumps(list(overrides)),
            *extra]
    return Node(argv, run_dir.parent / f'{name}.log')


def episodes(run_dir):
    path = run_dir / 'episodes_train.csv'
    if not path.is_file():
        return []
    return [line.split(',') for line in path.read_text().splitlines()
            if line.count(',') == 7 and not line.startswith('mode,')]


def log_times(text, pattern):
    """Wall times (s, from the ROS log stamps) of the log lines matching pattern."""
    return [float(m.group(1)) for m in
            re.finditer(r'\[(\d+\.\d+)\] \[naf_agent_node\]: ' + pattern, text)]


def buffer_episodes(checkpoint, lengths):
    """The back buffer of a checkpoint cut into the episodes of the CSV (`lengths`, in the
    order they ended, which is the order they were pushed). With hindsight an episode of s
    steps is 2 s + k (s - 1) rows: step, its relabelled copy, ..., then the k 'future' copies
    per step. Checks every block (all rows accounted for, the played steps share one target)
    and returns [(length, ends terminal)]."""
    from naf_agent_node.checkpoints import read_checkpoint
    from naf_agent_node.config import AgentConfig
    st = read_checkpoint(checkpoint)
    cfg = AgentConfig.from_json(st['config_json'])
    rows = st['buffer'].numpy()
    assert st['buffer_size'] == len(rows)
    out, start = [], 0
    for s in lengths:
        size = (2 * s + cfg.hindsight_future * (s - 1)) if cfg.hindsight else s
        played = rows[start:start + size][0:2 * s:2] if cfg.hindsight else rows[start:start + s]
        assert len(played) == s and np.all(played[:, :3] == played[0, :3])
        out.append((s, played[-1, 3 + 6 + 1] == 0.0))
        start += size
    assert start == len(rows), (start, len(rows))
    return out, st


class FeedbackWatcher:
    """The simulator's step_feedback as a passive reader sees it (this process's domain)."""

    def __init__(self):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node as RosNode
        ros_env()   # this process's ROS_DOMAIN_ID, before rclpy reads it
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = RosNode('fault_test_watcher', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.last = None   # (episode, step)

    def wait_step(self, at_least: int, timeout: float):
        """Until a feedback published from now on is at step >= at_least of its episode (the
        reader is made here: volatile, it gets no older feedback)."""
        from muscle_naf.ros_common import STREAM_QOS
        from muscle_naf_msgs.msg import StepFeedback
        self.node.create_subscription(StepFeedback, 'step_feedback',
                                      lambda m: setattr(self, 'last', (m.episode, m.step)),
                                      STREAM_QOS)

        def mid():
            self.executor.spin_once(timeout_sec=0.01)
            return self.last is not None and self.last[1] >= at_least
        wait_for(mid, timeout, interval=0.0, what=f'a step >= {at_least}')

    def close(self):
        if self.context.ok():
            self.executor.shutdown()
            self.node.destroy_node()
            self.context.try_shutdown()


def test_simulator_killed_and_restarted_agent_discards_partial_episode_and_resumes(tmp_path):
    run = tmp_path / 'run'
    run.mkdir()
    long = 200  # steps per episode: the kill comes in the middle of one
    watcher = FeedbackWatcher()
    sim = start_sim(tmp_path, steps=long)
    agent = start_agent(run)
    restarted = None
    try:
        wait_for(lambda: len(episodes(run)) >= 2, 90, what='2 training episodes')
        watcher.wait_step(10, 30)   # 10 steps into an episode, however slow the machine
        watcher.close()
        t_kill = time.time()
        sim.proc.kill()
        sim.stop()
        time.sleep(1.5)   # longer than the agent's simulator_timeout (1 s)
        n_before = len(episodes(run))
        assert agent.proc.poll() is None, agent.output()
        t_restart = time.time()
        restarted = start_sim(tmp_path, name='sim_restarted', steps=long)
        wait_for(lambda: len(episodes(run)) >= n_before + 2, 90, what='training to resume')
        t_resumed = time.time()
        assert agent.proc.poll() is None, agent.output()
    finally:
        watcher.close()
        code = agent.stop()
        for s in (sim, restarted):
            if s is not None:
                s.stop()
    out = agent.output()
    assert code == 0 and 'Traceback' not in out, out
    gone = log_times(out, r"no feedback from '/' for 1.0 s: simulator considered gone")
    back = log_times(out, r"simulator '/' is back")
    assert len(gone) == 1 and len(back) == 1, out
    assert 'discarded the partial episode' in out, out
    stats = json.loads((run / 'training.json').read_text())
    faults = stats['faults']
    assert faults['simulator_timeouts'] == 1 and faults['episodes_discarded'] == 1, faults
    lost = faults['steps_discarded']
    assert 0 < lost < long
    # The restarted simulator counts from episode 0 again: the agent took those episodes.
    rows = episodes(run)
    episode_numbers = [int(r[2]) for r in rows]
    assert episode_numbers[n_before:n_before + 2] == [0, 1], episode_numbers
    # No half episode in the back buffer: every stored episode is complete (truncated at
    # `long` or ending in a terminal transition), and all other steps are there.
    eps, st = buffer_episodes(run / 'checkpoint_latest.pt', [int(r[3]) for r in rows])
    assert all(length == long or terminal for length, terminal in eps), eps
    assert len(eps) == len(rows) == st['counters']['episodes']
    running = st['counters']['total_steps'] - lost - sum(length for length, _ in eps)
    assert 0 <= running < long  # the episode running at shutdown is not stored
    detect = gone[0] - t_kill
    first_step_after = back[0] - t_restart
    print(f'\nsim SIGKILL: agent declared it gone after {detect:.2f} s (simulator_timeout 1 s); '
          f'restarted sim back after {first_step_after:.2f} s (process start to first feedback),'
          f' 2 episodes after {t_resumed - t_restart:.2f} s; {lost} steps discarded')


def test_agent_killed_resumes_from_checkpoint_and_survives_a_truncated_one(tmp_path):
    from naf_agent_node.agent import NAFAgent
    run = tmp_path / 'run'
    run.mkdir()
    interval = 100
    sim = start_sim(tmp_path)
    agent = start_agent(run, overrides=('warmup_steps=50', f'checkpoint_interval={interval}'))
    resumed = None
    try:
        wait_for(lambda: (run / 'checkpoint_previous.pt').is_file() and len(episodes(run)) >= 12,
                 120, what='two periodic checkpoints')
        agent.proc.kill()
        agent.stop()
        last_logged = int(episodes(run)[-1][7])  # agent steps at the last episode's end
        latest = NAFAgent.load(run / 'checkpoint_latest.pt')
        previous = NAFAgent.load(run / 'checkpoint_previous.pt')
        assert previous.total_steps < latest.total_steps
        # At most one checkpoint interval of learning is lost. A checkpoint is taken between
        # steps, so it can be up to one episode newer than the last episode end logged (its
        # running episode is counted in total_steps, logged only when it ends).
        assert -EPISODE_STEPS < last_logged - latest.total_steps < interval + EPISODE_STEPS
        # A clean resume continues the counters and the noise schedule.
        resumed = start_agent(run, '-p', f'checkpoint:={run / "checkpoint_latest.pt"}',
                              name='agent_resumed',
                              overrides=('warmup_steps=50', f'checkpoint_interval={interval}'))
        n = len(episodes(run))
        wait_for(lambda: len(episodes(run)) >= n + 2, 60, what='resumed training')
        assert resumed.stop() == 0
        out = resumed.output()
        assert f'({latest.total_steps} steps, {latest.episodes} episodes, ' \
               f'sigma {latest.sigma():.4f})' in out, out
        new_rows = episodes(run)[n:]
        assert latest.total_steps < int(new_rows[0][7]) <= latest.total_steps + EPISODE_STEPS
        again = NAFAgent.load(run / 'checkpoint_latest.pt')
        assert again.episodes >= latest.episodes + 2 and again.updates > latest.updates
        # The checkpoint saved at shutdown is truncated (say, the disk filled up): the
        # agent says so and resumes from checkpoint_previous.pt instead.
        good = NAFAgent.load(run / 'checkpoint_previous.pt')
        data = (run / 'checkpoint_latest.pt').read_bytes()
        (run / 'checkpoint_latest.pt').write_bytes(data[:len(data) // 2])
        resumed = start_agent(run, '-p', f'checkpoint:={run / "checkpoint_latest.pt"}',
                              name='agent_after_truncation',
                              overrides=('warmup_steps=50', f'checkpoint_interval={interval}'))
        n = len(episodes(run))
        wait_for(lambda: len(episodes(run)) >= n + 2, 60, what='training after a bad checkpoint')
        assert resumed.stop() == 0
        out = resumed.output()
        assert 'Traceback' not in out
        assert re.search(r'checkpoint_latest.pt: not a loadable NAF checkpoint .*truncated or '
                         r'corrupt file.*; using the previous good checkpoint .*'
                         r'checkpoint_previous.pt', out), out
        assert f'({good.total_steps} steps, {good.episodes} episodes' in out, out
        # The bad file was not rotated over the good one.
        assert NAFAgent.load(run / 'checkpoint_previous.pt').total_steps >= good.total_steps
        assert NAFAgent.load(run / 'checkpoint_latest.pt').total_steps > good.total_steps
    finally:
        for p in (agent, resumed, sim):
            if p is not None:
                p.stop()
    print(f'\nagent SIGKILL: checkpoint at {latest.total_steps} steps, last logged episode end '
          f'at {last_logged}: {last_logged - latest.total_steps} steps lost '
          f'(checkpoint_interval {interval})')


def test_no_usable_checkpoint_exits_2_with_one_line(tmp_path):
    run = tmp_path / 'run'
    run.mkdir()
    (run / 'checkpoint_latest.pt').write_bytes(b'\x00' * 100)
    (run / 'checkpoint_previous.pt').write_bytes(b'PK\x03\x04 truncated zip')
    agent = start_agent(run, '-p', f'checkpoint:={run / "checkpoint_latest.pt"}')
    code = agent.proc.wait(timeout=60)
    agent.stop()
    text = agent.output()
    assert code == 2 and 'Traceback' not in text, text
    line = [ln for ln in text.splitlines() if ln.startswith('naf_agent_node: ')]
    assert len(line) == 1 and 'checkpoint_latest.pt' in line[0] and \
        'checkpoint_previous.pt' in line[0], text


def test_lockstep_training_completes_episodes_with_lost_messages(tmp_path):
    """10 % of excitations and of feedbacks dropped by a relay between agent and sim (300 steps)."""
    run = tmp_path / 'run'
    run.mkdir()
    sim = start_sim(tmp_path, '-r', 'step_feedback:=step_feedback_raw',
                    '-r', 'excitation:=excitation_raw', feedback_timeout=0.08)
    relay = Node([sys.executable, str(ROOT / 'bench' / 'soak.py'), 'relay', '--drop', '0.1',
                  '--seed', '3'], tmp_path / 'relay.log')
    agent = start_agent(run, '-p', 'train_steps:=300')
    try:
        code = agent.proc.wait(timeout=120)
    finally:
        agent.stop()
        relay.stop()
        sim.stop()
    out = agent.output()
    assert code == 0 and 'Traceback' not in out, out
    counts = json.loads([ln for ln in relay.output().splitlines()
                         if ln.startswith('RELAY ')][-1][6:])
    assert counts['feedback_dropped'] > 10 and counts['excitation_dropped'] > 10, counts
    rows = episodes(run)
    assert len(rows) >= 300 // EPISODE_STEPS - 5
    assert all(int(r[3]) == EPISODE_STEPS or r[6] == '1' for r in rows), rows
    stats = json.loads((run / 'training.json').read_text())
    assert stats['total_steps'] >= 300
    # A lost terminal feedback costs nothing either: the next episode's step 0 carries a copy
    # of it, from which the agent closes the episode.
    print(f"\n10 % loss: {counts}; {len(rows)} episodes completed, "
          f"{stats['episodes_ended_from_copy']} closed from the copy, "
          f"{stats['faults']['episodes_discarded']} discarded "
          f"({stats['faults']['steps_discarded']} steps), {stats['steps_per_s']:.0f} steps/s")
    assert stats['faults']['episodes_discarded'] == 0, stats['faults']


def test_lost_terminal_feedbacks_cost_no_episode(tmp_path):
    """Half of the terminal feedbacks dropped (their first copy): every episode is still
    learned, closed from the copy the next episode's step 0 carries."""
    run = tmp_path / 'run'
    run.mkdir()
    sim = start_sim(tmp_path, '-r', 'step_feedback:=step_feedback_raw',
                    '-r', 'excitation:=excitation_raw', feedback_timeout=0.5)
    relay = Node([sys.executable, str(ROOT / 'bench' / 'soak.py'), 'relay', '--drop', '0',
                  '--drop-terminal', '0.5', '--seed', '4'], tmp_path / 'relay.log')
    agent = start_agent(run, '-p', 'train_steps:=400')
    try:
        code = agent.proc.wait(timeout=120)
    finally:
        agent.stop()
        relay.stop()
        sim.stop()
    assert code == 0, agent.output()
    counts = json.loads([ln for ln in relay.output().splitlines()
                         if ln.startswith('RELAY ')][-1][6:])
    stats = json.loads((run / 'training.json').read_text())
    rows = episodes(run)
    print(f"\nterminal feedbacks dropped: {counts['terminal_dropped']}; {len(rows)} episodes, "
          f"{stats['episodes_ended_from_copy']} closed from the copy, faults {stats['faults']}")
    assert counts['terminal_dropped'] >= 3, counts
    assert stats['episodes_ended_from_copy'] >= counts['terminal_dropped'] - 1   # the last may
    assert stats['faults']['episodes_discarded'] == 0, stats['faults']          # end the run
    assert [int(r[2]) for r in rows] == list(range(len(rows)))     # every episode, in order


def child_pids(pid):
    out = []
    for stat in pathlib.Path('/proc').glob('[0-9]*/stat'):
        try:
            fields = stat.read_text().rsplit(')', 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def cmdline(pid):
    try:
        return pathlib.Path(f'/proc/{pid}/cmdline').read_bytes().replace(b'\0', b' ').decode()
    except OSError:
        return ''


def readable_bags(folder):
    from rosbags.highlevel import AnyReader
    from muscle_naf.bag_common import build_typestore
    out = {}
    for bag in sorted(p for p in folder.iterdir() if p.is_dir()):
        if (bag / 'metadata.yaml').is_file():
            with AnyReader([bag], default_typestore=build_typestore()) as reader:
                out[bag.name] = sum(1 for _ in reader.messages())
    return out


def test_recorder_killed_in_a_bringup_run_is_restarted_and_finished_bags_stay_readable(tmp_path):
    run = tmp_path / 'run'
    bags = run / 'bags' / 'env'
    proc = subprocess.Popen([executable('muscle_naf_bringup'), 'train', '--env', 'point2d_6',
                             '--steps', '3000', '--eval-episodes', '0', '--run-dir', str(run),
                             '--quiet', '--set', 'warmup_steps=50', '--record-split', 'episode'],
                            env=ros_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out = ''
    try:
        wait_for(lambda: bags.is_dir() and len(list(bags.glob('*/metadata.yaml'))) >= 2, 120,
                 what='2 closed bags')
        recorder = [p for p in child_pids(proc.pid) if 'episode_recorder' in cmdline(p)]
        assert len(recorder) == 1
        import os
        os.kill(recorder[0], signal.SIGKILL)
        closed = {p.parent.name for p in bags.glob('*/metadata.yaml')}
        out, _ = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            out = stop(proc)
    assert proc.returncode == 0, out  # training went on and finished
    assert 'recorder0 exited with code -9; restarting it (1/5)' in out, out
    readable = readable_bags(bags)
    # Every bag closed before the kill is intact; the restarted recorder made more.
    assert closed <= set(readable), (closed, readable)
    assert all(readable[name] > 0 for name in closed)
    log = (run / 'logs' / 'recorder0.log').read_text()
    assert log.count('recorder stopped') == 1 and 'Traceback' not in log  # the restarted one
    assert len(readable) > len(closed), readable
    lost = sorted(p.name for p in bags.iterdir() if p.is_dir() and p.name not in readable)
    report = subprocess.run([executable('bag_report'), str(run / 'bags'), '--out',
                             str(tmp_path / 'report')], env=ros_env(), capture_output=True,
                            text=True, timeout=120)
    assert report.returncode == 0, report.stdout + report.stderr
    print(f'\nrecorder SIGKILL: {len(closed)} closed bags intact, {len(lost)} open bags lost '
          f'({lost}), {len(readable) - len(closed)} bags recorded after the restart')


@pytest.mark.parametrize('compose', [[], ['--compose']], ids=['separate', 'composed'])
def test_agent_killed_in_a_bringup_run_is_restarted_from_its_checkpoint(tmp_path, compose):
    """Composed, the process killed holds the simulator too: both come back in one process."""
    from naf_agent_node.checkpoints import read_checkpoint
    run = tmp_path / 'run'
    proc = subprocess.Popen([executable('muscle_naf_bringup'), 'train', '--env', 'point2d_6',
                             '--steps', '1200', '--eval-episodes', '0', '--run-dir', str(run),
                             '--quiet', '--no-record', '--set', 'warmup_steps=50',
                             '--set', 'checkpoint_interval=200', *compose], env=ros_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out = ''
    try:
        wait_for(lambda: (run / 'checkpoint_latest.pt').is_file(), 120, what='a checkpoint')
        agent = [p for p in child_pids(proc.pid) if 'naf_agent_node' in cmdline(p)]
        assert len(agent) == 1
        import os
        os.kill(agent[0], signal.SIGKILL)
        saved = read_checkpoint(run / 'checkpoint_latest.pt')['counters']['total_steps']
        out, _ = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            out = stop(proc)
    assert proc.returncode == 0, out
    assert 'agent exited with code -9; restarting it (1/5), resuming from' in out, out
    log = (run / 'logs' / 'agent.log').read_text()
    assert re.search(r'loaded .*checkpoint_latest.pt \((\d+) steps', log), log
    resumed_at = int(re.search(r'loaded .*checkpoint_latest.pt \((\d+) steps', log).group(1))
    assert resumed_at >= saved and 'Traceback' not in log
    stats = json.loads((run / 'training.json').read_text())
    assert stats['total_steps'] >= 1200 and (run / 'checkpoint_final.pt').is_file()
    print(f'\nagent SIGKILL in bringup: restarted, resumed at {resumed_at} steps, '
          f'finished at {stats["total_steps"]}')


def test_no_node_outlives_a_killed_bringup(tmp_path):
    run = tmp_path / 'run'
    proc = subprocess.Popen([executable('muscle_naf_bringup'), 'train', '--env', 'point2d_6',
                             '--steps', '100000', '--run-dir', str(run), '--quiet',
                             '--set', 'warmup_steps=50'], env=ros_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_for(lambda: len(episodes(run)) >= 1, 120, what='an episode')
        children = child_pids(proc.pid)
        assert len(children) == 3, children  # recorder, sim, agent
        proc.kill()
        proc.wait()
        import os

        def gone():
            alive = []
            for pid in children:
                try:
                    os.kill(pid, 0)
                    state = pathlib.Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()[0]
                    if state != 'Z':
                        alive.append(pid)
                except (OSError, IndexError):
                    pass
            return not alive
        wait_for(gone, 30, what='the nodes to stop after the bringup was SIGKILLed')
    finally:
        for pid in child_pids(proc.pid) if proc.poll() is None else []:
            os.kill(pid, signal.SIGKILL)
    # The agent stopped like on Ctrl-C: it saved its checkpoint.
    assert (run / 'checkpoint_latest.pt').is_file()
