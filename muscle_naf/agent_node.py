"""naf_agent_node: the ROS 2 adapter of the NAF learner (naf_agent_node.agent) and its episode
driver (naf_agent_node.episode), which decides what to do with each StepFeedback(e, k) of the
simulators in `env_namespaces`; this node maps parameters, topics, timers and files onto it.
The excitation (e, k) is published before the gradient update runs, so the update overlaps
with the simulator's step.

Each simulator's layout is pinned: the first valid muscle_layout of a namespace configures
it; a different one later (a restarted simulator with another layout, another publisher) is
refused and counted in `diagnostics`, so observation scaling and evaluation thresholds come
from the pinned layout only. Excitations carry this node's controller id (the simulator obeys
one controller at a time) and the d_thres it asks for.

Tracking simulators (MuscleLayout.tracking) are observed through
muscle_naf.tracking_server.TrackingStream; with `serve` the node serves TrackTrajectory goals
after its run (muscle_naf.tracking_server.TrackServer)."""
from __future__ import annotations

import csv
import json
import os
import pathlib
import secrets
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.exceptions import ParameterException
from rclpy.node import Node

from muscle_naf.layout_pin import Link, layout_digest, layout_values
from muscle_naf.tracking_server import (TrackServer, finish_tracking_evaluation,
                                       stream_observation)
from muscle_naf.ros_common import (EXECUTORS, FRAME_ID, LATCHED_QOS, STARTUP_WAIT_S,
                                   STREAM_QOS, VIEW_QOS, ThrottledCounter, declare,
                                   from_point, on_parameter_change, run_node)
from muscle_naf_msgs.msg import EpisodeSummary, MuscleExcitation, MuscleLayout, StepFeedback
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
                               f'recorders) to wait for, at most {STARTUP_WAIT_S:g} s after '
                               'start-up, before the first answer: a recorder started with '
                               'the stack then has the first episode complete.',
                               {'low': 0, 'high': 100}),
    'serve': (False, 'After training and evaluation (evaluate mode: after the evaluation; at '
              'once with eval_episodes 0), stay up and serve track_trajectory goals '
              '(TrackTrajectory action, tracking simulators) until shutdown. Uses the '
              'single_threaded executor.', {}),
    'overlap_update': (False, 'Run each update on the C++ update kernel\'s own thread while the '
                       'executor goes on (a simulator in the same process: '
                       'muscle_naf_stack); with the simulator in another process on two '
                       'cores this is slower (docs/NODES.md).', {}),
    'progress_period': (5.0, 'Wall time (s) between progress log lines; 0 disables. Can be '
                        'set at run time.', {'low': 0.0, 'high': 3600.0, 'read_only': False}),
}

# the in-process trainer's names where the concept is the same (naf_agent_node.plots reads both)
EPISODE_COLUMNS = ['mode', 'namespace', 'episode', 'length', 'return', 'final_distance',
                   'success', 'total_steps']


class NafAgentNode(Node):

    def __init__(self, **node_options):
        super().__init__('naf_agent_node', **node_options)
        p = {name: declare(self, name, default, text, **options)
             for name, (default, text, options) in PARAMETERS.items()}
        self.mode, self.checkpoint, self.seed = p['mode'], p['checkpoint'], p['seed']
        self.run_dir, self.eval_episodes = pathlib.Path(p['run_dir']), p['eval_episodes']
        self.sim_timeout, self.executor_kind = p['simulator_timeout'], p['executor']
        self.excitation_subscribers = p['excitation_subscribers']
        self.serve = p['serve']
        self.overlap_update = p['overlap_update']
        if self.serve and self.executor_kind != 'single_threaded':
            # Jazzy's EventsExecutor does not resume the action's coroutine (a goal's result
            # never came in a probe); the classic executor does
            self.executor_kind = 'single_threaded'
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
        self.controller_id = f'{self.get_fully_qualified_name()}#{secrets.token_hex(4)}'
        self.refused = ThrottledCounter(self.get_logger(), self.get_clock())
        self.logged_threshold = None
        self.ended_from_copy = 0      # episodes closed from a step 0's copy of their end
        self.eval_path_errors = []    # tracking: per evaluation episode, |P - r_k| per step
        self.links = []
        for i, ns in enumerate(namespaces):
            prefix = f'{ns}/' if ns else ''
            # Summaries go to the simulator's namespace, so each namespace holds a complete
            # record of its episodes (one recorder per namespace).
            s = Link(i, ns, *(self.create_publisher(t, prefix + name, STREAM_QOS) for t, name in (
                (MuscleExcitation, 'excitation'), (EpisodeSummary, 'episode_summary'))),
                layout_topic=prefix + 'muscle_layout')
            self.create_subscription(MuscleLayout, prefix + 'muscle_layout',
                                     lambda m, s=s: self.on_layout(s, m), LATCHED_QOS)
            self.create_subscription(StepFeedback, prefix + 'step_feedback',
                                     lambda m, s=s: self.on_feedback(s, m), STREAM_QOS)
            self.links.append(s)
        self.create_timer(min(1.0, self.sim_timeout / 4),
                          lambda: self.driver.check_timeouts(time.monotonic(), self.sim_timeout))
        self.progress_timer = None
        self.set_progress_period(p['progress_period'])
        on_parameter_change(self, {'progress_period': self.set_progress_period})
        self.pub_diag = self.create_publisher(DiagnosticArray, 'diagnostics', VIEW_QOS)
        self.create_timer(1.0, self.publish_diagnostics)
        self.started = time.monotonic()
        self.progress_mark = (time.monotonic(), 0)
        self.train_clock = None  # (wall time, agent steps) when this process started stepping
        log = self.run_dir / f'episodes_{self.mode}.csv'
        new_log = not log.is_file() or log.stat().st_size == 0
        self.episode_log = open(log, 'a', newline='')
        self.episode_csv = csv.writer(self.episode_log)
        if new_log:                     # a resumed run appends to its log, under one header
            self.episode_csv.writerow(EPISODE_COLUMNS)
            self.episode_log.flush()
        self.server = TrackServer(self) if self.serve else None
        self.get_logger().info(f'{self.mode} mode, driving {len(self.links)} simulator(s): '
                               f'{[ns or "/" for ns in namespaces]}; run dir {self.run_dir}'
                               + ('; serving track_trajectory goals after the run'
                                  if self.serve else ''))

    @property
    def serving(self) -> bool:
        """Serving TrackTrajectory goals: with `serve`, once the run is done (at once in
        evaluate mode with eval_episodes 0)."""
        return self.serve and (self.driver.finished or
                               (self.mode == 'evaluate' and self.eval_episodes == 0))

    @property
    def finished(self) -> bool:
        return self.driver.finished and not self.serve

    def set_agent(self, agent: NAFAgent):
        self.agent = self.driver.agent = agent
        self.last_checkpoint_step = agent.total_steps

    def set_progress_period(self, period: float):
        if self.progress_timer is not None:
            self.destroy_timer(self.progress_timer)
        self.progress_timer = self.create_timer(period, self.log_progress) if period > 0 else None

    # --- set-up once a layout is known -----------------------------------------------------
    def on_layout(self, s: Link, msg: MuscleLayout):
        where = f"muscle_layout of '{s.namespace or '/'}'"
        digest = layout_digest(msg)
        s.layout_fresh = True
        if s.digest is not None:
            if digest == s.digest:      # the same layout again (a restarted simulator)
                if s.mismatched:
                    s.mismatched = False
                    self.get_logger().info(f'{where}: the pinned layout is back; driving it')
                return
            # Refused either way. If the topic has no other publisher, the simulator itself
            # (restarted) presents another layout: it is not driven until the pinned one is
            # back. Otherwise another publisher sent it, and the simulator is driven on.
            alone = self.count_publishers(s.layout_topic) <= 1
            self.refused.add('refused_layout_changed',
                             f"{where}: '{msg.env_name}' differs from the pinned "
                             f"'{s.layout.env_name}' (digest {digest} != {s.digest})"
                             + ('; not driving this simulator until it presents the pinned '
                                'layout' if alone else '; from another publisher'))
            s.mismatched = s.mismatched or alone
            return
        values = layout_values(msg)
        if isinstance(values, str):
            self.refused.add('refused_layout_malformed', f'{where}: {values}')
            return
        threshold, box = values
        n = len(msg.muscle_names)
        if self.agent is not None and self.agent.act_dim != n:
            self.refused.add('refused_layout_muscles',
                             f'{where}: {n} muscles, the agent has {self.agent.act_dim}')
            return
        tracking = stream_observation(where, msg, self.config if self.agent is None else
                                      self.agent.config)   # None: a reaching simulator
        obs_dim = 3 if tracking is None else tracking.observation.size
        if self.agent is not None and self.agent.obs_dim != obs_dim:
            self.refused.add('refused_layout_observation',
                             f'{where}: {obs_dim} observation values, the agent has '
                             f'{self.agent.obs_dim}')
            return
        # the simulator's own observation box (its Gymnasium env's), so a fresh agent scales
        # targets exactly as the in-process trainer does
        s.layout, s.digest = msg, digest
        s.obs_box = (box[0].astype(np.float32), box[1].astype(np.float32))
        s.tracking = tracking
        if tracking is not None:
            s.obs_box = (tracking.observation.low, tracking.observation.high)
        self.get_logger().info(f"{where}: pinned '{msg.env_name}' ({n} muscles, digest {digest}"
                               + (', tracking' if tracking is not None else '') + ')')
        if self.agent is None:
            if self.mode != 'train':
                raise ConfigError(f'mode {self.mode} needs the checkpoint parameter')
            low, high = s.obs_box
            self.set_agent(NAFAgent(obs_dim, n, self.config, seed=self.seed, obs_low=low,
                                    obs_high=high))
        if tracking is None:
            self.driver.configure(s.index, self.relabel_rule(msg, s.obs_box), threshold)
        elif self.config.hindsight:   # the episode relabelled with the path P took (the env's rule)
            self.driver.configure(s.index, None, threshold, relabel_path=tracking.relabel_path)
        else:
            self.driver.configure(s.index, None, threshold)
        if self.logged_threshold is None:   # the curriculum starts from the first layout's d_thres
            self.logged_threshold = threshold
            self.agent.set_success_threshold(threshold)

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
        if self.agent is None or s.layout is None or s.mismatched:
            return      # not heard: a mismatched simulator's partial episode times out
        if self.serving:
            if self.server is not None:
                self.server.on_feedback(s, fb)
            return
        stream = self.driver.streams[s.index]
        if fb.step == 0 and fb.episode <= s.last_episode and not s.layout_fresh and \
                (fb.episode, fb.step) != (stream.episode, stream.step):
            # A restarted simulator (its episodes count from 0 again): driven only once its
            # layout, published before its first feedback, has been checked against the pin.
            # It republishes this feedback after its feedback_timeout.
            return
        now = time.monotonic()
        self.driver.heard(s.index, now)
        if self.driver.streams[s.index].episode < 0 and \
                now - self.started < STARTUP_WAIT_S and (
                s.publisher.get_subscription_count() < self.excitation_subscribers
                or any(o.layout is None for o in self.links)):
            # Not everyone listens yet, or not every simulator is up (one that starts late
            # would get only a small share of a short run): the simulator republishes the
            # feedback, and after STARTUP_WAIT_S the agent starts with whoever is there.
            return
        # taken from here on: what the restart check above compares with
        s.layout_fresh = False
        s.last_episode = fb.episode if fb.step == 0 else max(s.last_episode, fb.episode)
        if fb.step == 0 and fb.ended_step > 0 and s.tracking is None:
            # the previous episode's last step, in case its own feedback was lost (not for
            # tracking: the copy lacks what the last observation needs; the episode is
            # discarded instead)
            ended = StepReport(fb.ended_episode, fb.ended_step, None,
                               from_point(fb.ended_point_mass), fb.ended_reward,
                               bool(fb.ended_terminal), bool(fb.ended_truncated),
                               float(fb.ended_distance), bool(fb.ended_terminal))
            out = self.driver.close_from_copy(s.index, ended)
            if out is not None and out.kind == END:
                self.ended_from_copy += 1
                self.on_episode_end(s, out.end)
        if s.tracking is None:
            obs = from_point(fb.reachable_target if self.agent.config.observe_reachable
                             else fb.target).astype(np.float32)
        else:
            obs = s.tracking.observe(fb)
        report = StepReport(fb.episode, fb.step, obs,
                            from_point(fb.point_mass), fb.reward, bool(fb.terminal),
                            bool(fb.truncated), float(fb.distance), bool(fb.terminal))
        if s.tracking is not None:
            report.state = s.tracking.state     # what relabel_path reads
        counted = len(self.driver.eval_distances)
        out = self.driver.handle(s.index, report)
        if out.kind == RESEND:      # a republished feedback: our excitation was lost
            s.publisher.publish(s.last_sent)
        elif out.kind == END:
            if s.tracking is not None and len(self.driver.eval_distances) > counted:
                self.eval_path_errors.append(np.array(s.tracking.errors))
            self.on_episode_end(s, out.end)
        elif out.kind == ACT:
            if self.train_clock is None:
                self.train_clock = (time.monotonic(), self.agent.total_steps)
            overlap = self.overlap_update and self.driver.learning
            if overlap:     # started before the publish, which then runs while it runs
                self.agent.update_end()     # the previous step's (act waited for it)
                self.agent.update_begin()
            self.publish_excitation(s, fb, out.action)
            if self.driver.learning:
                if not overlap:
                    self.agent.update()  # overlaps with the simulator stepping on the action sent
                interval = self.config.checkpoint_interval
                if interval and self.agent.total_steps - self.last_checkpoint_step >= interval:
                    self.save_checkpoint('latest')

    def publish_excitation(self, s: Link, fb: StepFeedback, action):
        msg = MuscleExcitation(episode=fb.episode, step=fb.step, excitation=action.tolist(),
                               controller=self.controller_id,
                               success_threshold=self.threshold_request(s),
                               out_of_domain_share=self.agent.config.out_of_domain_share
                               if self.driver.learning else 0.0)
        msg.header.frame_id = FRAME_ID
        msg.header.stamp = self.get_clock().now().to_msg()
        s.publisher.publish(msg)
        s.last_sent = msg

    def on_episode_end(self, s: Link, end):
        if end.learned and self.agent.success_threshold not in (None, self.logged_threshold):
            self.logged_threshold = self.agent.success_threshold
            self.get_logger().info(f'curriculum: success threshold now '
                                   f'{self.logged_threshold * 1000:.2f} mm')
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
                 'faults': self.driver.faults, 'episodes_ended_from_copy': self.ended_from_copy}
        (self.run_dir / 'training.json').write_text(json.dumps(stats, indent=2))

    def finish_training(self):
        self.agent.update_end()     # the last overlapped update (overlap_update), if any
        self.write_training_stats()
        path = self.save_checkpoint('final')
        self.get_logger().info(f'training done at {self.agent.total_steps} steps; saved {path}')

    def finish_evaluation(self):
        if any(s.tracking is not None for s in self.links):
            finish_tracking_evaluation(self)
            return self.write_plots()
        stats = self.driver.evaluation_summary()
        (self.run_dir / 'evaluation.json').write_text(json.dumps(stats, indent=2))
        self.get_logger().info(
            f"evaluation over {stats['n']} episodes: RMSE {stats['rmse'] * 1000:.2f} mm, "
            f"success rate {stats['success_rate'] * 100:.1f} %")
        print(f"EVALUATION n={stats['n']} rmse_mm={stats['rmse'] * 1000:.3f} "
              f"success_rate={stats['success_rate']:.3f}", flush=True)
        self.write_plots()

    def write_plots(self):
        """The run folder's plots, as the in-process trainer writes them (plots.write_run_plots);
        a plot that fails is logged, not fatal."""
        # matplotlib's font cache and config in the run folder, not in the user's home
        os.environ.setdefault('MPLCONFIGDIR', str(self.run_dir.resolve() / 'logs' / 'matplotlib'))
        from naf_agent_node import plots
        first = next((s for s in self.links if s.layout is not None), None)
        if first is None:
            return
        self.episode_log.flush()
        plots.write_run_plots(
            self.run_dir, title=first.layout.env_name,
            anchors=np.array([from_point(p) for p in first.layout.anchors]),
            threshold=float(first.layout.success_threshold),
            final_distances=self.driver.eval_distances, paths=self.driver.eval_paths,
            path_errors=self.eval_path_errors if first.tracking is not None else None,
            learning_csv=self.run_dir / 'episodes_train.csv' if self.mode == 'train' else None,
            warn=self.get_logger().warning)

    def threshold_request(self, s: Link) -> float:
        """The d_thres this simulator is asked to apply from its next episode on: the
        curriculum's while learning; the pinned layout's own otherwise, so evaluation judges
        as the in-process evaluation does (the driver does not count episodes that started
        under the curriculum)."""
        if self.driver.learning and self.agent.success_threshold is not None:
            return float(self.agent.success_threshold)
        return float(s.layout.success_threshold)

    def publish_diagnostics(self):
        counts = {**self.refused.counts, 'episodes_ended_from_copy': self.ended_from_copy,
                  **(self.server.counts if self.server is not None else {}),
                  **({'track_trajectory_ready': self.server.ready} if self.server else {}),
                  **{f'faults_{k}': v for k, v in self.driver.faults.items()
                     if not isinstance(v, list)}}
        pinned = ', '.join(f"{s.namespace or '/'}: {s.layout.env_name}" for s in self.links
                           if s.layout is not None) or 'no layout yet'
        status = DiagnosticStatus(level=DiagnosticStatus.OK, name=self.get_fully_qualified_name(),
                                  message=f'{self.driver.phase}; controller {self.controller_id}; '
                                          f'pinned {pinned}', hardware_id='naf_agent_node',
                                  values=[KeyValue(key=k, value=str(v))
                                          for k, v in sorted(counts.items())])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(msg)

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
        if self.serving:
            return self.get_logger().info(self.server.progress_line())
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
    run_node(NafAgentNode, 'naf_agent_node', lambda node: node.finished,
             (ConfigError, CheckpointError, ValueError, ParameterException))


if __name__ == '__main__':
    main()
