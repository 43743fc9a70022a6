"""naf_agent_node: the ROS 2 adapter of the NAF learner (naf_agent_node.agent) and its episode
driver (naf_agent_node.episode), which decides what to do with each StepFeedback(e, k) of the
simulators in `env_namespaces`; this node maps parameters, topics, timers and files onto it.
The excitation (e, k) is published before the gradient update runs, so the update overlaps
with the simulator's step."""
from __future__ import annotations

import csv
import json
import pathlib
import time
from dataclasses import dataclass

import numpy as np
from rclpy.node import Node
from std_msgs.msg import Float64

from muscle_naf.ros_common import (EXECUTORS, FRAME_ID, LATCHED_QOS, STREAM_QOS, declare,
                                   from_point, run_node)
from muscle_naf_msgs.msg import EpisodeSummary, MuscleExcitation, MuscleLayout, StepFeedback
from muscle_sim_node.layout import observation_box
from muscle_sim_node.task import hindsight_observation
from naf_agent_node.agent import NAFAgent
from naf_agent_node.checkpoints import PREVIOUS, CheckpointError, load_with_fallback, rotate
from naf_agent_node.config import ConfigError, load_agent_config
from naf_agent_node.episode import (ACT, END, EVALUATION_DONE, MODES, RESEND, TRAINING_DONE,
                                    EpisodeDriver, StepReport)

PARAMETERS = {  # name: (default, description, declare() options)
    'mode': ('train', 'train: act with noise and learn; evaluate: noise off, N episodes, report '
             'and exit; act: noise off, drive simulators indefinitely.', {'choices': list(MODES)}),
    'config': ('', 'Agent hyper-parameter YAML (config/agent.yaml); empty: the installed '
               'default.', {}),
    'overrides': ([''], 'key=value overrides of the agent config.', {'array_of': str}),
    'env_namespaces': ([''], "Simulator namespaces to drive, relative to this node's ('' = same).",
                       {'array_of': str}),
    'checkpoint': ('', 'Checkpoint to load (required in evaluate/act mode; resumes in train mode, '
                   'falling back to checkpoint_previous.pt next to it if the file is bad).', {}),
    'run_dir': ('runs/latest', 'Folder for checkpoints, CSV logs and evaluation results.', {}),
    'train_steps': (0, 'Train mode: environment steps after which training stops (then '
                    'evaluation if eval_episodes > 0); 0 = until shutdown.',
                    {'low': 0, 'high': 10**10}),
    'eval_episodes': (500, 'Evaluation episodes (evaluate mode, or after training).',
                      {'low': 0, 'high': 10**7}),
    'seed': (0, 'Seed of the network initialisation and noise.', {'low': 0, 'high': 2**31 - 1}),
    'simulator_timeout': (5.0, 'Wall time (s) without feedback after which a simulator is '
                          'considered gone and its partial episode discarded.',
                          {'low': 0.1, 'high': 3600.0}),
    'executor': ('events', 'rclpy executor.', {'choices': list(EXECUTORS)}),
    'excitation_subscribers': (1, 'Subscribers of each excitation topic (the simulator + '
                               'recorders) to wait for, at most 10 s after start-up, before the '
                               'first answer: a recorder started with the stack then has the '
                               'first episode complete.', {'low': 0, 'high': 100}),
    'progress_period': (5.0, 'Wall time (s) between progress log lines; 0 disables.',
                        {'low': 0.0, 'high': 3600.0}),
}


@dataclass
class Link:
    """The ROS side of one simulator (a namespace); its episode state is the driver's."""
    index: int
    namespace: str
    publisher: object
    summary_publisher: object
    threshold_publisher: object
    layout: MuscleLayout | None = None
    obs_box: tuple | None = None            # (low, high) of the target observation
    last_sent: MuscleExcitation | None = None


class NafAgentNode(Node):

    def __init__(self):
        super().__init__('naf_agent_node')
        p = {name: declare(self, name, default, text, **options)
             for name, (default, text, options) in PARAMETERS.items()}
        self.mode, self.checkpoint, self.seed = p['mode'], p['checkpoint'], p['seed']
        self.run_dir, self.eval_episodes = pathlib.Path(p['run_dir']), p['eval_episodes']
        self.sim_timeout, self.executor_kind = p['simulator_timeout'], p['executor']
        self.excitation_subscribers = p['excitation_subscribers']
        self.config = load_agent_config(p['config'] or None, [o for o in p['overrides'] if o])
        self.run_dir.mkdir(parents=True, exist_ok=True)
        namespaces = [ns.strip('/') for ns in p['env_namespaces']]
        self.driver = EpisodeDriver(None, self.config, self.mode, self.seed,
                                    [ns or '/' for ns in namespaces], p['train_steps'],
                                    self.eval_episodes, info=self.get_logger().info,
                                    warn=self.get_logger().warning)
        # False while checkpoint_latest.pt in run_dir is known to be bad: it is then not
        # rotated into checkpoint_previous.pt (which may be the only good one).
        self.latest_is_good = True
        self.last_checkpoint_step = 0
        self.agent: NAFAgent | None = None
        if self.checkpoint:  # before any traffic: a bad file ends the node at once (exit 2)
            self.set_agent(self.load_checkpoint())
        self.threshold_started, self.published_threshold = False, None
        self.links = []
        for i, ns in enumerate(namespaces):
            prefix = f'{ns}/' if ns else ''
            # Summaries go to the simulator's namespace, so each namespace holds a complete
            # record of its episodes (one recorder per namespace). The d_thres curriculum:
            # the agent decides, the simulator applies (latched).
            s = Link(i, ns, *(self.create_publisher(t, prefix + name, qos) for t, name, qos in (
                (MuscleExcitation, 'excitation', STREAM_QOS),
                (EpisodeSummary, 'episode_summary', STREAM_QOS),
                (Float64, 'success_threshold', LATCHED_QOS))))
            self.create_subscription(MuscleLayout, prefix + 'muscle_layout',
                                     lambda m, s=s: self.on_layout(s, m), LATCHED_QOS)
            self.create_subscription(StepFeedback, prefix + 'step_feedback',
                                     lambda m, s=s: self.on_feedback(s, m), STREAM_QOS)
            self.links.append(s)
        self.create_timer(min(1.0, self.sim_timeout / 4),
                          lambda: self.driver.check_timeouts(time.monotonic(), self.sim_timeout))
        if p['progress_period'] > 0:
            self.create_timer(p['progress_period'], self.log_progress)
        self.started = time.monotonic()
        self.progress_mark = (time.monotonic(), 0)
        self.train_clock = None  # (wall time, agent steps) when this process started stepping
        self.episode_log = open(self.run_dir / f'episodes_{self.mode}.csv', 'a', newline='')
        self.episode_csv = csv.writer(self.episode_log)
        self.get_logger().info(f'{self.mode} mode, driving {len(self.links)} simulator(s): '
                               f'{[ns or "/" for ns in namespaces]}; run dir {self.run_dir}')

    def set_agent(self, agent: NAFAgent):
        self.agent = self.driver.agent = agent
        self.last_checkpoint_step = agent.total_steps

    # --- set-up once a layout is known -----------------------------------------------------
    def on_layout(self, s: Link, msg: MuscleLayout):
        anchors = np.array([from_point(p) for p in msg.anchors], dtype=np.float64).reshape(-1, 3)
        n = len(msg.muscle_names)
        if not n or len(anchors) != n or msg.dimension not in (2, 3) or \
                not np.all(np.isfinite(anchors)):
            self.get_logger().error(f"simulator '{s.namespace}' sent a malformed muscle_layout "
                                    f'({n} names, {len(anchors)} anchors, dimension '
                                    f'{msg.dimension}): ignoring it')
            return
        # the same observation box as the Gymnasium env (muscle_sim_node.layout), so a fresh
        # agent scales targets exactly as the in-process trainer does
        s.layout, s.obs_box = msg, observation_box(anchors, msg.dimension)
        if self.agent is None:
            if self.mode != 'train':
                raise ConfigError(f'mode {self.mode} needs the checkpoint parameter')
            low, high = s.obs_box
            self.set_agent(NAFAgent(3, n, self.config, seed=self.seed, obs_low=low, obs_high=high))
        if self.agent.act_dim != n:
            self.get_logger().error(f"simulator '{s.namespace}' has {n} muscles, the agent "
                                    f'{self.agent.act_dim}: ignoring it')
            s.layout = None
            return
        self.driver.configure(s.index, self.relabel_rule(msg, s.obs_box),
                              float(msg.success_threshold))
        if not self.threshold_started:   # the curriculum starts from the first layout's d_thres
            self.threshold_started = True
            self.agent.set_success_threshold(float(msg.success_threshold))
            self.publish_threshold()

    def relabel_rule(self, lay: MuscleLayout, box):
        """The stream's hindsight rule: MuscleEnv.relabel's, with the curriculum's threshold."""
        def relabel(point_mass, step, goal=None, previous_point_mass=None):
            threshold = self.agent.success_threshold or float(lay.success_threshold)
            return hindsight_observation(box, point_mass, step, threshold,
                                         float(lay.success_reward), lay.dimension, goal,
                                         previous_point_mass)
        return relabel

    def load_checkpoint(self) -> NAFAgent:
        """The `checkpoint` parameter; in train mode a bad file falls back to the
        checkpoint_previous.pt next to it (one clear warning, no traceback)."""
        agent, used, bad = load_with_fallback(self.checkpoint, fallback=self.mode == 'train',
                                              load=NAFAgent.load, warn=self.get_logger().warning)
        latest = (self.run_dir / 'checkpoint_latest.pt').resolve()
        if any(pathlib.Path(b).resolve() == latest for b in bad):
            self.latest_is_good = False
        self.get_logger().info(f'loaded {used} ({agent.total_steps} steps, '
                               f'{agent.episodes} episodes, sigma {agent.sigma():.4f})')
        return agent

    # --- the lock-step loop ---------------------------------------------------------------
    def on_feedback(self, s: Link, fb: StepFeedback):
        now = time.monotonic()
        self.driver.heard(s.index, now)
        if self.agent is None or s.layout is None:
            return
        if self.driver.streams[s.index].episode < 0 and now - self.started < 10.0 and (
                s.publisher.get_subscription_count() < self.excitation_subscribers
                or any(o.layout is None for o in self.links)):
            # Not everyone listens yet, or not every simulator is up (one that starts late
            # would get only a small share of a short run): the simulator republishes the
            # feedback, and after 10 s the agent starts with whoever is there.
            return
        report = StepReport(fb.episode, fb.step, from_point(fb.target).astype(np.float32),
                            from_point(fb.point_mass), fb.reward, bool(fb.terminal),
                            bool(fb.truncated), float(fb.distance), bool(fb.terminal))
        out = self.driver.handle(s.index, report)
        if out.kind == RESEND:      # a republished feedback: our excitation was lost
            s.publisher.publish(s.last_sent)
        elif out.kind == END:
            self.on_episode_end(s, out.end)
        elif out.kind == ACT:
            if self.train_clock is None:
                self.train_clock = (time.monotonic(), self.agent.total_steps)
            msg = MuscleExcitation(episode=fb.episode, step=fb.step, excitation=out.action.tolist())
            msg.header.frame_id = FRAME_ID
            msg.header.stamp = self.get_clock().now().to_msg()
            s.publisher.publish(msg)
            s.last_sent = msg
            if self.driver.learning:
                self.agent.update()  # overlaps with the simulator stepping on the action just sent
                interval = self.config.checkpoint_interval
                if interval and self.agent.total_steps - self.last_checkpoint_step >= interval:
                    self.save_checkpoint('latest')

    def on_episode_end(self, s: Link, end):
        if end.learned:
            self.publish_threshold()
        summary = EpisodeSummary(episode=end.episode, mode=end.mode, env_namespace=s.namespace,
                                 steps=end.steps, total_reward=end.total_reward,
                                 final_distance=end.final_distance, success=bool(end.success),
                                 total_steps=end.total_steps)
        summary.header.frame_id = FRAME_ID
        summary.header.stamp = self.get_clock().now().to_msg()
        s.summary_publisher.publish(summary)
        self.episode_csv.writerow([end.mode, s.namespace, end.episode, end.steps,
                                   f'{end.total_reward:.4f}', f'{end.final_distance:.6f}',
                                   int(bool(end.success)), end.total_steps])
        self.episode_log.flush()  # once per episode: a killed run keeps its log
        if end.phase == TRAINING_DONE:
            self.finish_training()
        elif end.phase == EVALUATION_DONE:
            self.finish_evaluation()

    # --- phase changes ---------------------------------------------------------------------
    def write_training_stats(self):
        if self.train_clock is None:
            return
        wall = time.monotonic() - self.train_clock[0]
        steps = self.agent.total_steps - self.train_clock[1]
        stats = {'steps': steps, 'total_steps': self.agent.total_steps, 'wall_s': wall,
                 'steps_per_s': steps / max(wall, 1e-9), 'simulators': len(self.links),
                 'updates': self.agent.updates, 'episodes': self.agent.episodes,
                 'faults': self.driver.faults}
        (self.run_dir / 'training.json').write_text(json.dumps(stats, indent=2))

    def finish_training(self):
        self.write_training_stats()
        path = self.save_checkpoint('final')
        self.get_logger().info(f'training done at {self.agent.total_steps} steps; saved {path}')
        if self.driver.evaluating and self.published_threshold is not None:
            # Evaluate with the layout's own d_thres, as the in-process evaluation does: undo
            # the curriculum (the driver does not count the episodes already started with it).
            for s in (s for s in self.links if s.layout is not None):
                s.threshold_publisher.publish(Float64(data=float(s.layout.success_threshold)))

    def finish_evaluation(self):
        stats = self.driver.evaluation_summary()
        (self.run_dir / 'evaluation.json').write_text(json.dumps(stats, indent=2))
        self.get_logger().info(
            f"evaluation over {stats['n']} episodes: RMSE {stats['rmse'] * 1000:.2f} mm, "
            f"success rate {stats['success_rate'] * 100:.1f} %")
        print(f"EVALUATION n={stats['n']} rmse_mm={stats['rmse'] * 1000:.3f} "
              f"success_rate={stats['success_rate']:.3f}", flush=True)

    def publish_threshold(self):
        threshold = self.agent.success_threshold
        if self.mode != 'train' or threshold is None or threshold == self.published_threshold:
            return
        for s in self.links:
            s.threshold_publisher.publish(Float64(data=float(threshold)))
        if self.published_threshold is not None:
            self.get_logger().info(f'curriculum: success threshold now {threshold * 1000:.2f} mm')
        self.published_threshold = threshold

    def save_checkpoint(self, name: str) -> pathlib.Path:
        path = self.run_dir / f'checkpoint_{name}.pt'
        # The last good 'latest' stays as checkpoint_previous.pt: a hard link (latest exists at
        # every moment) made once the new file is complete, just before it replaces latest,
        # so a kill during the write still leaves an older checkpoint.
        keep = name == 'latest' and self.latest_is_good
        self.latest_is_good = self.latest_is_good or name == 'latest'
        self.agent.save(path, before_replace=(lambda: rotate(path, self.run_dir / PREVIOUS))
                        if keep else None)
        self.last_checkpoint_step = self.agent.total_steps
        return path

    def log_progress(self):
        if self.agent is None:
            return self.get_logger().info('waiting for a simulator (muscle_layout)')
        (t, n), self.progress_mark = self.progress_mark, (time.monotonic(), self.driver.steps_acted)
        rate = (self.progress_mark[1] - n) / max(self.progress_mark[0] - t, 1e-9)
        line = f'{self.driver.phase}: {self.agent.total_steps} training steps, {rate:.0f} steps/s'
        if self.driver.evaluating:
            line += f', {len(self.driver.eval_distances)}/{self.eval_episodes} episodes'
        if self.driver.recent:
            d, ok = zip(*self.driver.recent)
            line += (f', last {len(d)} episodes: success {100 * np.mean(ok):.0f} %, '
                     f'mean final distance {1000 * np.mean(d):.1f} mm')
        self.get_logger().info(line)

    def shutdown(self):
        if self.agent is not None and self.driver.learning:
            self.write_training_stats()
            self.get_logger().info(f"saved {self.save_checkpoint('latest')}")
        self.episode_log.close()


def main():
    run_node(NafAgentNode, 'naf_agent_node', lambda node: node.driver.finished,
             (ConfigError, CheckpointError, ValueError))


if __name__ == '__main__':
    main()
