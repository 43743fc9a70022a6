"""naf_agent_node: ROS 2 adapter around the ROS-free NAF learner (agent.NAFAgent).

Drives one or more simulators (namespaces in `env_namespaces`) through the lock-step
protocol: StepFeedback(e, k) in, MuscleExcitation(e, k) out. The action is published
before the gradient update runs, so the update overlaps with the simulator's step.
"""
from __future__ import annotations

import collections
import csv
import json
import pathlib
import signal
import time
from dataclasses import dataclass, field

import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.signals import SignalHandlerOptions
from rclpy.node import Node
from std_msgs.msg import Float64

from muscle_naf.ros_common import (EXECUTORS, FRAME_ID, LATCHED_QOS, STREAM_QOS, declare, from_point,
                                   load_checkpoint_with_fallback, make_executor,
                                   rotate_checkpoint)
from muscle_naf_msgs.msg import EpisodeSummary, MuscleExcitation, MuscleLayout, StepFeedback
from muscle_sim_node.layout import observation_box
from muscle_sim_node.task import hindsight_transition
from naf_agent_node.agent import CheckpointError, NAFAgent
from naf_agent_node.config import ConfigError, load_agent_config
from naf_agent_node.hindsight import FutureRelabeller
from naf_agent_node.evaluation import summarize_final_distances


@dataclass
class Stream:
    """One simulator the agent drives (a namespace) and where its episode stands."""
    index: int
    namespace: str
    publisher: object = None
    summary_publisher: object = None
    threshold_publisher: object = None
    layout: MuscleLayout | None = None
    episode: int = -1           # simulator episode being played, -1 before the first
    step: int = -1              # last step index answered
    obs: np.ndarray | None = None
    target: np.ndarray | None = None   # target of the episode being played (obs of step 0)
    action: np.ndarray | None = None
    last_sent: MuscleExcitation | None = None
    total_reward: float = 0.0
    last_message: float = field(default_factory=time.monotonic)
    lost_since: float | None = None     # monotonic time the simulator was declared gone
    passive: bool = False               # playing an episode joined mid-way (not learned from)
    skip_eval_episode: bool = False     # the episode running when evaluation began (old d_thres)
    obs_box: tuple | None = None        # (low, high) of the target observation (env's box)
    point_mass: np.ndarray | None = None    # P in the last feedback (hindsight 'future')
    future: FutureRelabeller | None = None  # this episode's steps for hindsight 'future'


class NafAgentNode(Node):

    def __init__(self):
        super().__init__('naf_agent_node')
        self.mode = declare(self, 'mode', 'train',
                            'train: act with noise and learn; evaluate: noise off, N episodes, '
                            'report and exit; act: noise off, drive simulators indefinitely.',
                            choices=['train', 'evaluate', 'act'])
        config_path = declare(self, 'config', '',
                              'Agent hyper-parameter YAML (config/agent.yaml); empty: the installed default.')
        overrides = declare(self, 'overrides', [''], 'key=value overrides of the agent config.',
                            array_of=str)
        namespaces = declare(self, 'env_namespaces', [''],
                             "Simulator namespaces to drive, relative to this node's ('' = same).",
                             array_of=str)
        self.checkpoint = declare(self, 'checkpoint', '',
                                  'Checkpoint to load (required in evaluate/act mode; resumes in '
                                  'train mode, falling back to checkpoint_previous.pt next to it '
                                  'if the file is bad).')
        self.run_dir = pathlib.Path(declare(self, 'run_dir', 'runs/latest',
                                            'Folder for checkpoints, CSV logs and evaluation results.'))
        self.train_steps = declare(self, 'train_steps', 0,
                                   'Train mode: environment steps after which training stops '
                                   '(then evaluation if eval_episodes > 0); 0 = until shutdown.',
                                   low=0, high=10**10)
        self.eval_episodes = declare(self, 'eval_episodes', 500,
                                     'Evaluation episodes (evaluate mode, or after training).',
                                     low=0, high=10**7)
        self.seed = declare(self, 'seed', 0, 'Seed of the network initialisation and noise.',
                            low=0, high=2**31 - 1)
        self.sim_timeout = declare(self, 'simulator_timeout', 5.0,
                                   'Wall time (s) without feedback after which a simulator is '
                                   'considered gone and its partial episode discarded.',
                                   low=0.1, high=3600.0)
        self.executor_kind = declare(self, 'executor', 'events', 'rclpy executor.',
                                     choices=list(EXECUTORS))
        self.config = load_agent_config(config_path or None, [o for o in overrides if o])
        self.run_dir.mkdir(parents=True, exist_ok=True)
        # Fault bookkeeping (training.json, log): what was lost and how long recovery took.
        self.faults = {'episodes_discarded': 0, 'steps_discarded': 0, 'simulator_timeouts': 0,
                       'simulator_restarts': 0, 'recovery_s': []}
        # False while checkpoint_latest.pt in run_dir is known to be bad: it is then not
        # rotated into checkpoint_previous.pt (which may be the only good one).
        self.latest_is_good = True

        self.agent: NAFAgent | None = None
        if self.checkpoint:  # before any traffic: a bad file ends the node at once (exit 2)
            self.agent = self.load_checkpoint()
        self.threshold_started = False
        self.streams = []
        for i, ns in enumerate(namespaces):
            prefix = f'{ns.strip("/")}/' if ns.strip('/') else ''
            s = Stream(index=i, namespace=ns.strip('/'))
            s.publisher = self.create_publisher(MuscleExcitation, prefix + 'excitation', STREAM_QOS)
            # Summaries go to the simulator's namespace, so each namespace holds a complete
            # record of its episodes (one recorder per namespace).
            s.summary_publisher = self.create_publisher(EpisodeSummary, prefix + 'episode_summary',
                                                        STREAM_QOS)
            # d_thres curriculum: the agent decides, the simulator applies (latched).
            s.threshold_publisher = self.create_publisher(Float64, prefix + 'success_threshold',
                                                          LATCHED_QOS)
            self.create_subscription(MuscleLayout, prefix + 'muscle_layout',
                                     lambda m, s=s: self.on_layout(s, m), LATCHED_QOS)
            self.create_subscription(StepFeedback, prefix + 'step_feedback',
                                     lambda m, s=s: self.on_feedback(s, m), STREAM_QOS)
            self.streams.append(s)
        self.create_timer(min(1.0, self.sim_timeout / 4), self.check_simulators)
        self.excitation_subscribers = declare(
            self, 'excitation_subscribers', 1,
            'Subscribers of each excitation topic (the simulator + recorders) to wait for, at '
            'most 10 s after start-up, before the first answer: a recorder started with the '
            'stack then has the first episode complete.', low=0, high=100)
        self.started = time.monotonic()
        self.progress_period = declare(self, 'progress_period', 5.0,
                                       'Wall time (s) between progress log lines; 0 disables.',
                                       low=0.0, high=3600.0)
        if self.progress_period > 0:
            self.create_timer(self.progress_period, self.log_progress)
        self.recent = collections.deque(maxlen=100)  # (final distance, success) of recent episodes
        self.progress_mark = (time.monotonic(), 0)
        self.train_clock = None  # (wall time, agent steps) when this process started stepping
        self.steps_acted = 0     # control steps this process answered (all modes)

        self.evaluating = self.mode == 'evaluate'
        self.eval_distances: list[float] = []
        self.eval_skipped = 0   # evaluation episodes not counted (old d_thres)
        self.eval_successes: list[bool] = []
        self.finished = False
        self.last_checkpoint_step = 0
        self.episode_log = open(self.run_dir / f'episodes_{self.mode}.csv', 'a', newline='')
        self.episode_csv = csv.writer(self.episode_log)
        self.get_logger().info(f'{self.mode} mode, driving {len(self.streams)} simulator(s): '
                               f'{[s.namespace or "/" for s in self.streams]}; run dir {self.run_dir}')

    # --- set-up once a layout is known -----------------------------------------------------
    def on_layout(self, stream: Stream, msg: MuscleLayout):
        anchors = np.array([from_point(p) for p in msg.anchors], dtype=np.float64).reshape(-1, 3)
        if (not msg.muscle_names or len(anchors) != len(msg.muscle_names)
                or msg.dimension not in (2, 3) or not np.all(np.isfinite(anchors))):
            self.get_logger().error(
                f"simulator '{stream.namespace}' sent a malformed muscle_layout "
                f'({len(msg.muscle_names)} names, {len(anchors)} anchors, dimension '
                f'{msg.dimension}): ignoring it')
            return
        stream.layout = msg
        stream.obs_box = observation_box(anchors, msg.dimension)
        if self.agent is None:
            # the same observation box as the Gymnasium env (muscle_sim_node.layout), so a
            # fresh agent scales targets exactly as the in-process trainer does
            low, high = stream.obs_box
            self.agent = self.make_agent(obs_dim=3, act_dim=len(msg.muscle_names),
                                         obs_low=low, obs_high=high)
        if self.agent.act_dim != len(msg.muscle_names):
            self.get_logger().error(
                f"simulator '{stream.namespace}' has {len(msg.muscle_names)} muscles, the agent "
                f'{self.agent.act_dim}: ignoring it')
            stream.layout = None
            return
        if not self.threshold_started:
            self.threshold_started = True
            self.agent.set_success_threshold(float(msg.success_threshold))
            self.published_threshold = None
            self.publish_threshold()

    def load_checkpoint(self) -> NAFAgent:
        """The `checkpoint` parameter; in train mode a bad file falls back to the
        checkpoint_previous.pt next to it (one clear warning, no traceback)."""
        def warn(text):
            self.get_logger().warning(text)
        agent, used, bad = load_checkpoint_with_fallback(self.checkpoint,
                                                         fallback=self.mode == 'train', warn=warn)
        if any(pathlib.Path(b).resolve() == (self.run_dir / 'checkpoint_latest.pt').resolve()
               for b in bad):
            self.latest_is_good = False
        self.get_logger().info(f'loaded {used} ({agent.total_steps} steps, '
                               f'{agent.episodes} episodes, sigma {agent.sigma():.4f})')
        self.last_checkpoint_step = agent.total_steps
        return agent

    def make_agent(self, obs_dim, act_dim, obs_low=None, obs_high=None) -> NAFAgent:
        if self.mode != 'train':
            raise ConfigError(f'mode {self.mode} needs the checkpoint parameter')
        agent = NAFAgent(obs_dim, act_dim, self.config, seed=self.seed,
                         obs_low=obs_low, obs_high=obs_high)
        self.last_checkpoint_step = agent.total_steps
        return agent

    def discard(self, s: Stream, why: str):
        """Drop the stream's partial episode (never reaches the back buffer)."""
        if self.mode == 'train' and not self.evaluating and self.agent is not None:
            lost = self.agent.episode_length(s.index)
            self.agent.discard_episode(s.index)
            if s.future is not None:
                s.future.clear()
            if lost:
                self.faults['episodes_discarded'] += 1
                self.faults['steps_discarded'] += lost
                self.get_logger().warning(
                    f"discarded the partial episode {s.episode} of '{s.namespace or '/'}' "
                    f'({lost} steps): {why}')
        s.obs = None

    # --- the lock-step loop ---------------------------------------------------------------
    def on_feedback(self, s: Stream, fb: StepFeedback):
        now = time.monotonic()
        s.last_message = now
        if s.lost_since is not None:
            back = now - s.lost_since
            s.lost_since = None
            self.faults['recovery_s'].append(round(back, 3))
            self.get_logger().info(f"simulator '{s.namespace or '/'}' is back "
                                   f'({back:.2f} s after it was declared gone)')
        if self.agent is None or s.layout is None or self.finished:
            return
        if s.episode < 0 and now - self.started < 10.0 and (
                s.publisher.get_subscription_count() < self.excitation_subscribers
                or any(o.layout is None for o in self.streams)):
            # Not everyone listens yet, or not every simulator is up (one that starts late
            # would get only a small share of a short run): the simulator republishes the
            # feedback, and after 10 s the agent starts with whoever is there.
            return
        obs = from_point(fb.target).astype(np.float32)
        point_mass = from_point(fb.point_mass)
        if fb.episode == s.episode and fb.step == s.step and \
                (s.target is None or np.array_equal(obs, s.target)):
            # A republished feedback: our excitation was lost, send it again.
            if s.last_sent is not None and (s.last_sent.episode, s.last_sent.step) == \
                    (fb.episode, fb.step):
                s.publisher.publish(s.last_sent)
            return
        learning = self.mode == 'train' and not self.evaluating
        if fb.step == 0:
            # Any step 0 starts an episode: the next one, one after a reset, or episode 0 of
            # a restarted simulator (whose count starts again at 0).
            if s.obs is not None:
                restarted = fb.episode <= s.episode
                if restarted:
                    self.faults['simulator_restarts'] += 1
                self.discard(s, 'the simulator restarted' if restarted
                             else f'episode {fb.episode} started before its end arrived')
            s.episode, s.total_reward, s.target, s.passive = fb.episode, 0.0, obs, False
        elif fb.episode == s.episode and fb.step < s.step:
            return  # stale
        elif fb.episode == s.episode and fb.step == s.step + 1 and s.obs is not None:
            if s.passive:  # an episode joined in the middle: played out, not learned from
                if fb.terminal or fb.truncated:
                    s.obs, s.step, s.passive = None, fb.step, False
                    return
            else:
                s.total_reward += fb.reward
                if learning:
                    self.agent.observe(s.obs, s.action, fb.reward, obs, bool(fb.terminal),
                                       s.index)
                    if self.config.hindsight:
                        self.observe_relabelled(s, fb.step, point_mass)
                if fb.terminal or fb.truncated:
                    self.end_episode(s, fb)
                    return
        else:
            # Joined mid-episode (this agent restarted, or its step 0 was lost) or a gap (an
            # excitation from elsewhere advanced the sim): the simulator waits for an answer,
            # so play the episode to its end without learning from it (no half episode in
            # the replay buffer), then learn again from the next step 0.
            if s.obs is not None:
                self.discard(s, f'step {fb.step} of episode {fb.episode} came out of order')
            if fb.terminal or fb.truncated:
                s.obs, s.episode, s.step = None, fb.episode, fb.step
                return
            s.episode, s.target, s.passive = fb.episode, obs, True
        if self.train_clock is None:
            self.train_clock = (time.monotonic(), self.agent.total_steps)
        self.steps_acted += 1
        s.step, s.obs, s.point_mass = fb.step, obs, point_mass
        s.action = self.agent.act(obs, explore=learning, stream=s.index)
        out = MuscleExcitation(episode=fb.episode, step=fb.step, excitation=s.action.tolist())
        out.header.frame_id = FRAME_ID
        out.header.stamp = self.get_clock().now().to_msg()
        s.publisher.publish(out)
        s.last_sent = out
        if learning:
            self.agent.update()  # overlaps with the simulator stepping on the action just sent
            self.maybe_checkpoint()

    def relabel(self, s: Stream, point_mass, step, goal=None, previous_point_mass=None):
        """(obs, reward, terminal) of a step relabelled with another target, as the in-process
        trainer's MuscleEnv.relabel does it (task.hindsight_transition, clipped to the box)."""
        lay = s.layout
        threshold = self.agent.success_threshold or float(lay.success_threshold)  # curriculum's
        target, r, terminal = hindsight_transition(point_mass, step, threshold,
                                                   float(lay.success_reward), lay.dimension,
                                                   goal, previous_point_mass)
        return np.clip(target, *s.obs_box).astype(np.float32), r, terminal

    def observe_relabelled(self, s: Stream, step: int, point_mass: np.ndarray):
        """Hindsight replay: the step again, with the point mass's position as the target;
        with hindsight_future, kept for the episode-end copies."""
        h_obs, r, terminal = self.relabel(s, point_mass, step)
        self.agent.observe_relabelled(h_obs, s.action, r, h_obs, terminal, s.index)
        self.agent.observe_achieved(h_obs, s.action, s.index)
        if self.config.hindsight_future:
            if s.future is None:
                s.future = FutureRelabeller(self.config.hindsight_future, seed=self.seed)
            s.future.add(s.action, s.point_mass, point_mass, step)

    def relabel_future(self, s: Stream, episode: int):
        """At a learned episode's end: its 'future' copies (naf_agent_node.hindsight)."""
        if s.future is None or not s.future.steps:
            return
        for h_obs, a, r, terminal in s.future.relabelled(
                lambda p, step, goal, prev: self.relabel(s, p, step, goal, prev), episode):
            self.agent.observe_relabelled(h_obs, a, r, h_obs, terminal, s.index)

    def end_episode(self, s: Stream, fb: StepFeedback):
        learning = self.mode == 'train' and not self.evaluating
        if learning:
            if self.config.hindsight:
                self.relabel_future(s, self.agent.episodes)
            self.agent.end_episode(s.index, success=bool(fb.terminal))
            self.publish_threshold()
        s.obs, s.step = None, fb.step
        mode = 'evaluate' if self.evaluating else self.mode
        summary = EpisodeSummary(episode=fb.episode, mode=mode, env_namespace=s.namespace,
                                 steps=fb.step, total_reward=float(s.total_reward),
                                 final_distance=float(fb.distance), success=bool(fb.terminal),
                                 total_steps=int(self.agent.total_steps))
        summary.header.frame_id = FRAME_ID
        summary.header.stamp = self.get_clock().now().to_msg()
        s.summary_publisher.publish(summary)
        self.episode_csv.writerow([mode, s.namespace, fb.episode, fb.step, f'{s.total_reward:.4f}',
                                   f'{fb.distance:.6f}', int(fb.terminal), self.agent.total_steps])
        self.episode_log.flush()  # once per episode: a killed run keeps its log
        self.recent.append((float(fb.distance), bool(fb.terminal)))
        # The new d_thres reaches the simulator on its own topic, so it may still end an
        # episode or two with the old one. Such an episode shows it: a success farther than
        # the layout's d_thres. Every other episode ends as it would under the new threshold.
        stale = self.evaluating and s.layout is not None and fb.terminal and \
            fb.distance > s.layout.success_threshold * (1 + 1e-6) + 1e-9
        if self.evaluating and (s.skip_eval_episode or stale):
            s.skip_eval_episode = False
            self.eval_skipped += 1
        elif self.evaluating:
            self.eval_distances.append(float(fb.distance))
            self.eval_successes.append(bool(fb.terminal))
            if len(self.eval_distances) >= self.eval_episodes:
                self.finish_evaluation()
        elif learning and self.train_steps and self.agent.total_steps >= self.train_steps:
            self.finish_training()

    # --- phase changes ---------------------------------------------------------------------
    def write_training_stats(self):
        if self.train_clock is None:
            return
        wall = time.monotonic() - self.train_clock[0]
        steps = self.agent.total_steps - self.train_clock[1]
        stats = {'steps': steps, 'total_steps': self.agent.total_steps, 'wall_s': wall,
                 'steps_per_s': steps / max(wall, 1e-9), 'simulators': len(self.streams),
                 'updates': self.agent.updates, 'episodes': self.agent.episodes,
                 'faults': self.faults}
        (self.run_dir / 'training.json').write_text(json.dumps(stats, indent=2))

    def finish_training(self):
        self.write_training_stats()
        path = self.save_checkpoint('final')
        self.get_logger().info(f'training done at {self.agent.total_steps} steps; saved {path}')
        if self.eval_episodes > 0:
            # Evaluate with the layout's own d_thres, as the in-process evaluation does: undo
            # the curriculum, and do not count the episode each simulator has already started
            # with the old threshold (the new one applies from the next episode on).
            self.evaluating = True
            self.recent.clear()
            if self.published_threshold is not None:
                for s in self.streams:
                    if s.layout is not None:
                        s.threshold_publisher.publish(
                            Float64(data=float(s.layout.success_threshold)))
                        s.skip_eval_episode = True
        else:
            self.finished = True

    def finish_evaluation(self):
        threshold = self.streams[0].layout.success_threshold
        stats = summarize_final_distances(self.eval_distances, threshold)
        stats['skipped_episodes'] = self.eval_skipped   # ran (partly) with the old d_thres
        (self.run_dir / 'evaluation.json').write_text(json.dumps(stats, indent=2))
        self.get_logger().info(
            f"evaluation over {stats['n']} episodes: RMSE {stats['rmse'] * 1000:.2f} mm, "
            f"success rate {stats['success_rate'] * 100:.1f} %")
        print(f"EVALUATION n={stats['n']} rmse_mm={stats['rmse'] * 1000:.3f} "
              f"success_rate={stats['success_rate']:.3f}", flush=True)
        self.finished = True

    def publish_threshold(self):
        threshold = self.agent.success_threshold
        if self.mode != 'train' or threshold is None or threshold == self.published_threshold:
            return
        for s in self.streams:
            s.threshold_publisher.publish(Float64(data=float(threshold)))
        if self.published_threshold is not None:
            self.get_logger().info(f'curriculum: success threshold now {threshold * 1000:.2f} mm')
        self.published_threshold = threshold

    def maybe_checkpoint(self):
        interval = self.config.checkpoint_interval
        if interval and self.agent.total_steps - self.last_checkpoint_step >= interval:
            self.save_checkpoint('latest')

    def save_checkpoint(self, name: str) -> pathlib.Path:
        path = self.run_dir / f'checkpoint_{name}.pt'
        rotate = None
        if name == 'latest':
            # The last good one stays as checkpoint_previous.pt (a hard link, so
            # checkpoint_latest.pt exists at every moment); the save itself is atomic. The
            # link is made once the new file is written, just before it replaces the old:
            # made first, previous and latest were one file for the whole write (a kill
            # then left no older checkpoint; test_faults caught it)
            if self.latest_is_good:
                def rotate():
                    rotate_checkpoint(path, self.run_dir / 'checkpoint_previous.pt')
            self.latest_is_good = True
        self.agent.save(path, before_replace=rotate)
        self.last_checkpoint_step = self.agent.total_steps
        return path

    def log_progress(self):
        if self.agent is None:
            self.get_logger().info('waiting for a simulator (muscle_layout)')
            return
        now, steps = time.monotonic(), self.steps_acted
        rate = (steps - self.progress_mark[1]) / max(now - self.progress_mark[0], 1e-9)
        self.progress_mark = (now, steps)
        phase = 'evaluate' if self.evaluating else self.mode
        line = f'{phase}: {self.agent.total_steps} training steps, {rate:.0f} steps/s'
        if self.evaluating:
            line += f', {len(self.eval_distances)}/{self.eval_episodes} episodes'
        if self.recent:
            d, ok = zip(*self.recent)
            line += (f', last {len(d)} episodes: success {100 * np.mean(ok):.0f} %, '
                     f'mean final distance {1000 * np.mean(d):.1f} mm')
        self.get_logger().info(line)

    def check_simulators(self):
        """A simulator silent for simulator_timeout is gone (killed, hung, network): its
        partial episode is discarded and its stream state reset, so whatever comes next
        (the same simulator, or a restarted one counting from episode 0) starts cleanly."""
        now = time.monotonic()
        for s in self.streams:
            if s.lost_since is None and s.episode >= 0 and now - s.last_message > self.sim_timeout:
                self.get_logger().warning(
                    f"no feedback from '{s.namespace or '/'}' for {self.sim_timeout} s: "
                    'simulator considered gone')
                self.faults['simulator_timeouts'] += 1
                self.discard(s, 'simulator timeout')
                s.episode, s.step, s.target, s.last_sent = -1, -1, None, None
                s.lost_since = now

    def shutdown(self):
        if self.agent is not None and self.mode == 'train' and not self.evaluating:
            self.write_training_stats()
            path = self.save_checkpoint('latest')
            self.get_logger().info(f'saved {path}')
        self.episode_log.close()


def main(args=None):
    # SIGINT/SIGTERM only set a flag, checked between spins: an exception raised inside the
    # C++ EventsExecutor surfaced as a pybind11 RuntimeError (exit 1, traceback) in CI.
    stop_requested = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stop_requested.append(signum))
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    code = 0
    try:
        node = NafAgentNode()
        executor = make_executor(node.executor_kind)
        executor.add_node(node)
        while rclpy.ok() and not node.finished and not stop_requested:
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ConfigError, CheckpointError, ValueError) as err:
        print(f'naf_agent_node: {err}', flush=True)
        code = 2
    finally:
        # A second SIGINT/SIGTERM (an impatient Ctrl-C, or one signal per thread from the
        # bringup's parent-death signal) must not abort the final checkpoint.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        if node is not None:
            node.shutdown()
            node.destroy_node()
        rclpy.try_shutdown()
    raise SystemExit(code)


if __name__ == '__main__':
    main()
