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
import time
from dataclasses import dataclass, field

import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from std_msgs.msg import Float64

from muscle_naf.ros_common import (EXECUTORS, FRAME_ID, LATCHED_QOS, STREAM_QOS, declare, from_point, make_executor,
                                   sigterm_as_keyboard_interrupt)
from muscle_naf_msgs.msg import EpisodeSummary, MuscleExcitation, MuscleLayout, StepFeedback
from naf_agent_node.agent import CheckpointError, NAFAgent
from naf_agent_node.config import ConfigError, load_agent_config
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
    action: np.ndarray | None = None
    last_sent: MuscleExcitation | None = None
    total_reward: float = 0.0
    last_message: float = field(default_factory=time.monotonic)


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
                                  'Checkpoint to load (required in evaluate/act mode; resumes in train mode).')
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

        self.agent: NAFAgent | None = None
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
        self.create_timer(1.0, self.check_simulators)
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
        self.eval_successes: list[bool] = []
        self.finished = False
        self.last_checkpoint_step = 0
        self.episode_log = open(self.run_dir / f'episodes_{self.mode}.csv', 'a', newline='')
        self.episode_csv = csv.writer(self.episode_log)
        self.get_logger().info(f'{self.mode} mode, driving {len(self.streams)} simulator(s): '
                               f'{[s.namespace or "/" for s in self.streams]}; run dir {self.run_dir}')

    # --- set-up once a layout is known -----------------------------------------------------
    def on_layout(self, stream: Stream, msg: MuscleLayout):
        stream.layout = msg
        if self.agent is None:
            self.agent = self.make_agent(obs_dim=3, act_dim=len(msg.muscle_names))
            self.agent.set_success_threshold(float(msg.success_threshold))
            self.published_threshold = None
            self.publish_threshold()
        elif self.agent.act_dim != len(msg.muscle_names):
            self.get_logger().error(
                f"simulator '{stream.namespace}' has {len(msg.muscle_names)} muscles, the agent "
                f'{self.agent.act_dim}: ignoring it')
            stream.layout = None

    def make_agent(self, obs_dim, act_dim) -> NAFAgent:
        if self.checkpoint:
            agent = NAFAgent.load(self.checkpoint)
            self.get_logger().info(f'loaded {self.checkpoint} ({agent.total_steps} steps)')
        elif self.mode != 'train':
            raise ConfigError(f'mode {self.mode} needs the checkpoint parameter')
        else:
            agent = NAFAgent(obs_dim, act_dim, self.config, seed=self.seed)
        self.last_checkpoint_step = agent.total_steps
        return agent

    # --- the lock-step loop ---------------------------------------------------------------
    def on_feedback(self, s: Stream, fb: StepFeedback):
        s.last_message = time.monotonic()
        if self.agent is None or s.layout is None or self.finished:
            return
        if fb.episode == s.episode and fb.step <= s.step:
            # A republished feedback: our excitation was lost, send it again.
            if fb.step == s.step and s.last_sent is not None:
                s.publisher.publish(s.last_sent)
            return
        learning = self.mode == 'train' and not self.evaluating
        obs = from_point(fb.target).astype(np.float32)
        if fb.step == 0:
            if s.obs is not None and learning:
                self.agent.discard_episode(s.index)  # never saw its end (lost or reset)
            s.episode, s.total_reward = fb.episode, 0.0
        elif fb.episode != s.episode or fb.step != s.step + 1:
            return  # a gap (we joined mid-episode): wait for the next step 0
        else:
            s.total_reward += fb.reward
            if learning:
                self.agent.observe(s.obs, s.action, fb.reward, obs, bool(fb.terminal), s.index)
            if fb.terminal or fb.truncated:
                self.end_episode(s, fb)
                return
        if self.train_clock is None:
            self.train_clock = (time.monotonic(), self.agent.total_steps)
        self.steps_acted += 1
        s.step, s.obs = fb.step, obs
        s.action = self.agent.act(obs, explore=learning, stream=s.index)
        out = MuscleExcitation(episode=fb.episode, step=fb.step, excitation=s.action.tolist())
        out.header.frame_id = FRAME_ID
        out.header.stamp = self.get_clock().now().to_msg()
        s.publisher.publish(out)
        s.last_sent = out
        if learning:
            self.agent.update()  # overlaps with the simulator stepping on the action just sent
            self.maybe_checkpoint()

    def end_episode(self, s: Stream, fb: StepFeedback):
        learning = self.mode == 'train' and not self.evaluating
        if learning:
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
        if self.evaluating:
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
                 'updates': self.agent.updates, 'episodes': self.agent.episodes}
        (self.run_dir / 'training.json').write_text(json.dumps(stats, indent=2))

    def finish_training(self):
        self.write_training_stats()
        path = self.save_checkpoint('final')
        self.get_logger().info(f'training done at {self.agent.total_steps} steps; saved {path}')
        if self.eval_episodes > 0:
            # The simulators have already started their next episodes: those are evaluated.
            self.evaluating = True
            self.recent.clear()
        else:
            self.finished = True

    def finish_evaluation(self):
        threshold = self.streams[0].layout.success_threshold
        stats = summarize_final_distances(self.eval_distances, threshold)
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
        if self.agent.total_steps - self.last_checkpoint_step >= self.config.checkpoint_interval:
            self.save_checkpoint('latest')

    def save_checkpoint(self, name: str) -> pathlib.Path:
        path = self.run_dir / f'checkpoint_{name}.pt'
        self.agent.save(path)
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
        now = time.monotonic()
        for s in self.streams:
            if s.obs is not None and now - s.last_message > self.sim_timeout:
                self.get_logger().warning(
                    f"no feedback from '{s.namespace or '/'}' for {self.sim_timeout} s: "
                    'discarding its partial episode')
                if self.mode == 'train' and not self.evaluating:
                    self.agent.discard_episode(s.index)
                s.obs, s.episode, s.step = None, -1, -1

    def shutdown(self):
        if self.agent is not None and self.mode == 'train' and not self.evaluating:
            self.write_training_stats()
            path = self.save_checkpoint('latest')
            self.get_logger().info(f'saved {path}')
        self.episode_log.close()


def main(args=None):
    sigterm_as_keyboard_interrupt()
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = NafAgentNode()
        executor = make_executor(node.executor_kind)
        executor.add_node(node)
        while rclpy.ok() and not node.finished:
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ConfigError, CheckpointError, ValueError) as err:
        print(f'naf_agent_node: {err}', flush=True)
        code = 2
    finally:
        if node is not None:
            node.shutdown()
            node.destroy_node()
        rclpy.try_shutdown()
    raise SystemExit(code)


if __name__ == '__main__':
    main()
