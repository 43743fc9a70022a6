"""The agent node's tracking parts: what a tracking agent observes from a simulator's
StepFeedback (TrackingStream), and the TrackTrajectory action server (TrackServer).

A simulator is a tracking one when its MuscleLayout says so (`tracking`). Each step's
observation is muscle_sim_node.tracking_obs.TrackingObservation.observe (the one
implementation, shared with TrackingEnv) of the episode's reference (StepFeedback.reference,
kept from step 0), the step index, and the feedback's point_mass, velocity and activation, with
the agent config's observation components and lookahead.

TrackServer (only with the node's `serve` parameter): once the node is done training and
evaluating (or at once in evaluate mode with eval_episodes 0), it serves `track_trajectory`
goals on the first simulator of env_namespaces, one at a time (a goal arriving while one runs
is rejected): the path is checked and resampled (naf_agent_node.track_goal), sent to the
simulator through reset_episode, and the policy (noise off, no learning) runs the episode in
lock-step through an EpisodeDriver in 'act' mode; feedback every step; the result has the
RMSE, the maximum error and the excitations. A cancel stops the episode (result: success
false, message 'canceled') and the simulator starts a fresh one. Between goals the simulator
is not answered (it waits, republishing its feedback).
"""
from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.task import Future

from muscle_naf.ros_common import from_point, to_point
from muscle_naf_msgs.action import TrackTrajectory
from muscle_naf_msgs.srv import ResetEpisode
from muscle_sim_node.tracking_obs import TrackingObservation
from naf_agent_node.episode import ACT, END, RESEND, EpisodeDriver, StepReport
from naf_agent_node.track_goal import GoalError, GoalRun, exact_period, goal_trajectory


class TrackingStream:
    """One tracking simulator's observation state: the running episode's reference."""

    def __init__(self, layout_msg, config):
        anchors = np.array([from_point(p) for p in layout_msg.anchors], dtype=np.float64)
        shape = SimpleNamespace(anchors=anchors, dimension=int(layout_msg.dimension),
                                num_muscles=len(layout_msg.muscle_names))
        self.observation = TrackingObservation(shape, list(config.observation), config.lookahead)
        self.period = exact_period(layout_msg.control_period)
        self.num_muscles = shape.num_muscles
        self.episode = -1
        self.reference: np.ndarray | None = None    # (K + 1, 3), r_0 .. r_K
        self.errors: list[float] = []               # |P - r_k| of this episode's steps 1..
        self.state: dict | None = None              # the last feedback's, for relabel_path

    def observe(self, fb) -> np.ndarray:
        """The observation at the feedback's step. Step 0 of a tracking episode carries the
        reference; without one (joined mid-episode) the current target is held. A target that
        differs from the reference's (a realtime simulator steered by target_command) replaces
        it from this step on."""
        k = int(fb.step)
        target = from_point(fb.target)
        if k == 0 and fb.reference:
            self.reference = np.array([from_point(p) for p in fb.reference], dtype=np.float64)
            self.episode, self.errors = int(fb.episode), []
        elif self.reference is None or int(fb.episode) != self.episode:
            self.reference, self.episode, self.errors = target[None].copy(), int(fb.episode), []
        ref = self.reference
        if k >= len(ref):
            ref = np.vstack([ref, np.repeat(ref[-1:], k + 1 - len(ref), axis=0)])
        if not np.array_equal(ref[k], target):
            ref = ref.copy()
            ref[k:] = target
        self.reference = ref
        p = from_point(fb.point_mass)
        if k > 0 and k == len(self.errors) + 1:
            self.errors.append(float(np.linalg.norm(p - target)))
        v = np.array([fb.velocity.x, fb.velocity.y, fb.velocity.z], dtype=np.float64)
        a = np.asarray(fb.activation, dtype=np.float64)
        if a.size != self.num_muscles:
            a = np.zeros(self.num_muscles)
        # what relabel_path reads (the keys of TrackingEnv's info)
        self.state = {'point_mass': p, 'velocity': v, 'activations': a}
        return self.observation.observe(ref, k, self.period, p, v, a)

    def relabel_path(self, states) -> list:
        """The episode driver's hindsight rule of a tracking stream (TrackingEnv.relabel_path):
        the observations of steps 0..K-1 with the path P took as the reference."""
        return self.observation.along_path([st['point_mass'] for st in states],
                                           [st['velocity'] for st in states],
                                           [st['activations'] for st in states], self.period)


class _Goal:
    def __init__(self, handle, run: GoalRun, link):
        self.handle, self.run, self.link = handle, run, link
        self.episode: int | None = None
        self.done = Future()             # (success, message) when the episode is over
        self.last_heard = time.monotonic()

    def finish(self, success: bool, message: str):
        if not self.done.done():
            self.done.set_result((success, message))


class TrackServer:
    """The `track_trajectory` action of the agent node (module doc)."""

    def __init__(self, node):
        self.node = node
        self.driver: EpisodeDriver | None = None
        self.goal: _Goal | None = None
        self.pending = None               # the accepted goal's trajectory
        self.counts = {'goals_accepted': 0, 'goals_rejected': 0, 'goals_succeeded': 0,
                       'goals_aborted': 0, 'goals_canceled': 0}
        link = node.links[0]
        prefix = f'{link.namespace}/' if link.namespace else ''
        self.reset_client = node.create_client(ResetEpisode, prefix + 'reset_episode')
        self.server = ActionServer(node, TrackTrajectory, 'track_trajectory',
                                   execute_callback=self.execute, goal_callback=self.on_goal,
                                   cancel_callback=self.on_cancel)
        node.create_timer(0.25, self.check_timeout)

    @property
    def link(self):
        return self.node.links[0]

    @property
    def ready(self) -> bool:
        """A goal sent now would be taken if valid (diagnostics: track_trajectory_ready): the
        node serves, a tracking simulator's layout is pinned, no goal runs."""
        node, s = self.node, self.link
        return bool(node.serving and node.agent is not None and s.layout is not None and
                    not s.mismatched and s.tracking is not None and self.goal is None and
                    self.pending is None)

    def progress_line(self) -> str:
        c = self.counts
        return (f"serving track_trajectory: {c['goals_succeeded']} goals done, "
                f"{c['goals_canceled']} canceled, {c['goals_aborted']} aborted, "
                f"{c['goals_rejected']} rejected" + ('; one running' if self.goal else ''))

    # --- goals ------------------------------------------------------------------------------
    def refuse(self, why: str) -> GoalResponse:
        self.counts['goals_rejected'] += 1
        self.node.refused.add('track_goal_rejected', f'track_trajectory goal rejected: {why}')
        return GoalResponse.REJECT

    def on_goal(self, goal) -> GoalResponse:
        node, s = self.node, self.link
        if not node.serving:
            return self.refuse(f'the node is not serving ({node.driver.phase} phase)')
        if self.goal is not None or self.pending is not None:
            return self.refuse('a goal is running (one at a time)')
        if node.agent is None or s.layout is None or s.mismatched:
            return self.refuse('no simulator layout pinned')
        if s.tracking is None:
            return self.refuse(f"'{s.layout.env_name}' is a reaching simulator")
        path = goal.path
        try:
            traj = goal_trajectory(
                [from_point(p.pose.position) for p in path.poses],
                [p.header.stamp.sec + 1e-9 * p.header.stamp.nanosec for p in path.poses],
                [p.header.frame_id for p in path.poses], path.header.frame_id,
                goal.control_period, s.tracking.period, int(s.layout.dimension),
                from_point(s.layout.domain_min), from_point(s.layout.domain_max))
        except GoalError as err:
            return self.refuse(str(err))
        self.pending = traj
        self.counts['goals_accepted'] += 1
        return GoalResponse.ACCEPT

    def on_cancel(self, handle) -> CancelResponse:
        if self.goal is not None and self.goal.handle is handle:
            self.goal.finish(False, 'canceled')
        return CancelResponse.ACCEPT

    async def execute(self, handle):
        node, s = self.node, self.link
        traj, self.pending = self.pending, None
        run = GoalRun(len(traj) - 1)
        goal = self.goal = _Goal(handle, run, s)
        if self.driver is None:
            self.driver = EpisodeDriver(node.agent, node.config, 'act', node.seed,
                                        [s.namespace or '/'])
        self.driver.stop(0)
        try:
            if not self.reset_client.service_is_ready():
                return self.end(goal, False, 'the simulator offers no reset_episode service')
            req = ResetEpisode.Request(trajectory=[to_point(p) for p in traj.positions])
            response = await self.reset_client.call_async(req)
            if not response.success:
                return self.end(goal, False, f'the simulator refused the trajectory: '
                                             f'{response.message}')
            goal.episode = int(response.feedback.episode)
            self.on_feedback(s, response.feedback)   # step 0 (it also comes on step_feedback)
            success, message = await goal.done
            if message == 'canceled':
                # the simulator starts a fresh episode (a random trajectory) and waits
                self.driver.stop(0)
                if self.reset_client.service_is_ready():
                    await self.reset_client.call_async(ResetEpisode.Request())
            return self.end(goal, success, message)
        finally:
            self.goal = None

    def end(self, goal: _Goal, success: bool, message: str):
        s = goal.link
        fields = goal.run.result(success, message, list(s.layout.muscle_names))
        result = TrackTrajectory.Result(**fields)
        if success:
            goal.handle.succeed()
            self.counts['goals_succeeded'] += 1
        elif message == 'canceled' and goal.handle.is_cancel_requested:
            goal.handle.canceled()
            self.counts['goals_canceled'] += 1
        else:
            goal.handle.abort()
            self.counts['goals_aborted'] += 1
        self.node.get_logger().info(
            f"track_trajectory: {message}, {fields['steps']} steps, RMSE "
            f"{fields['rmse'] * 1e3:.3f} mm, max {fields['max_error'] * 1e3:.3f} mm")
        return result

    # --- the goal's episode, in lock-step ----------------------------------------------------
    def on_feedback(self, s, fb):
        goal = self.goal
        if goal is None or goal.link is not s or goal.episode is None or \
                int(fb.episode) != goal.episode or goal.done.done():
            return      # between goals the simulator is not answered
        goal.last_heard = time.monotonic()
        obs = s.tracking.observe(fb)
        report = StepReport(fb.episode, fb.step, obs,
                            from_point(fb.point_mass), fb.reward, bool(fb.terminal),
                            bool(fb.truncated), float(fb.distance), None)
        out = self.driver.handle(0, report)
        run = goal.run
        if out.kind in (ACT, END) and fb.step == len(run.targets):
            error = run.add(int(fb.step), from_point(fb.target), from_point(fb.point_mass))
            if fb.step > 0:
                goal.handle.publish_feedback(TrackTrajectory.Feedback(
                    index=int(fb.step), steps=run.steps, error=error))
        if out.kind == RESEND and s.last_sent is not None:
            s.publisher.publish(s.last_sent)
        elif out.kind == ACT:
            if int(fb.step) == len(run.excitations):
                run.sent(out.action)
            self.node.publish_excitation(s, fb, out.action)
        elif out.kind == END:
            goal.finish(True, 'done')

    def check_timeout(self):
        goal = self.goal
        if goal is not None and goal.episode is not None and not goal.done.done() and \
                time.monotonic() - goal.last_heard > self.node.sim_timeout:
            goal.finish(False, f'no feedback from the simulator for {self.node.sim_timeout} s')


def stream_observation(where: str, layout_msg, config) -> TrackingStream | None:
    """The TrackingStream of a tracking simulator's layout, None for a reaching one. config:
    the agent's (a loaded checkpoint's own: its observation components and lookahead). A
    config that cannot drive the simulator raises ConfigError."""
    from naf_agent_node.config import ConfigError
    if not layout_msg.tracking:
        if list(config.observation) != ['target']:
            raise ConfigError(f'{where}: a reaching simulator observes the target only, but '
                              f'the config observes {list(config.observation)}')
        return None
    return TrackingStream(layout_msg, config)


def finish_tracking_evaluation(node):
    """The node's evaluation of tracking episodes: the error at every step (the in-process
    evaluation's metric 'tracking', naf_agent_node.evaluation.summarize_path_errors), into
    evaluation.json and one EVALUATION line on stdout."""
    import json
    from naf_agent_node.evaluation import summarize_path_errors
    stats = {'metric': 'tracking', 'n': len(node.eval_path_errors),
             **summarize_path_errors(node.eval_path_errors),
             'skipped_episodes': int(node.driver.eval_skipped)}
    (node.run_dir / 'evaluation.json').write_text(json.dumps(stats, indent=2))
    node.get_logger().info(
        f"evaluation over {stats['n']} tracking episodes ({stats['steps']} steps): RMSE "
        f"{stats['rmse'] * 1000:.3f} mm, max {stats['max'] * 1000:.3f} mm"
        + ('; serving track_trajectory goals' if node.serve else ''))
    print(f"EVALUATION n={stats['n']} rmse_mm={stats['rmse'] * 1000:.3f} "
          f"max_mm={stats['max'] * 1000:.3f} metric=tracking", flush=True)
    return stats
