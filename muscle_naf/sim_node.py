"""muscle_sim_node: ROS 2 adapter around the ROS-free simulation core (task.MuscleTask).

Lock-step mode (training, reproducible): StepFeedback(episode e, step k) is answered by a
MuscleExcitation tagged (e, k), which advances exactly one control period and yields
StepFeedback(e, k + 1). Realtime mode: a timer steps at the control rate with the latest
excitation (zero-order hold). In both modes one command source at a time is obeyed
(muscle_naf.command_claim); untagged commands only with accept_untagged. Where the package
simulation_interfaces is installed, its standard services pause, stop, step and reset the
simulation (muscle_naf.sim_standard); all of the above is what it does while playing. See
docs/ARCHITECTURE.md for the topics, docs/NODES.md for the command-source policy.

Tracking (a tracking env id such as point2d_6_track, or task:=tracking): the node runs a
tracking.TrackingTask instead: each episode follows a trajectory (a random one drawn from the
node's seeded rng, or the one given to reset_episode), StepFeedback carries r_k, the velocity
and the activations, and at step 0 the whole reference; in realtime mode target_command steers
the target point by point.

Skeleton models (env: a model name found as config/models/<name>.yaml, or a model YAML path;
muscle_naf.stack.skeleton_source): the node runs muscle_sim_node.skeleton.sim.SkeletonSim's
reaching episodes in the same protocol (StepFeedback's point mass is the hand) and publishes
joint_states, robot_description, skeleton_model and path markers (muscle_naf.sim_skeleton).
"""
from __future__ import annotations

import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped, PoseStamped, Vector3
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from std_msgs.msg import ColorRGBA, Float64MultiArray
from visualization_msgs.msg import Marker, MarkerArray

from muscle_naf.command_claim import UNTAGGED, CommandClaim
from muscle_naf.ros_common import (FRAME_ID, LATCHED_QOS, STARTUP_WAIT_S, STREAM_QOS,
                                   VIEW_QOS, ThrottledCounter, declare, from_point,
                                   is_finite_point, on_parameter_change, run_node, to_point)
from muscle_naf.sim_standard import SimulationStandard
from muscle_naf.stack import TASKS, skeleton_source, tracking_source
from muscle_naf_msgs.msg import MuscleExcitation, MuscleLayout, StepFeedback
from muscle_naf_msgs.srv import ResetEpisode
from muscle_sim_node.layout import LayoutError, load_layout
from muscle_sim_node.muscles import ExcitationError, validate_excitation
from muscle_sim_node.requests import ControllerRequests
from muscle_sim_node.task import MuscleTask
from muscle_sim_node.trajectories import Trajectory, check_domain


class MuscleSimNode(Node):

    def __init__(self, **node_options):
        super().__init__('muscle_sim_node', **node_options)
        env = declare(self, 'env', 'point2d_6',
                      'Layout: an environment id (config/layouts/<id>.yaml; <layout>_track: '
                      'tracking on that layout) or a layout YAML path; or a skeleton model: '
                      'a name (config/models/<name>.yaml) or a model YAML path.')
        task_kind = declare(self, 'task', 'auto',
                            'auto: tracking for a tracking env id (<layout>_track), else '
                            'reaching; reaching; tracking (any layout).', choices=list(TASKS))
        seed = declare(self, 'seed', -1, 'Random seed of target sampling; -1 draws one.',
                       low=-1, high=2**31 - 1)
        period = declare(self, 'control_period', 0.0,
                         'Simulated time per control step (s); 0 keeps the layout value '
                         '(tracking: 0.01 s).',
                         low=0.0, high=10.0)
        max_steps = declare(self, 'max_episode_steps', 0,
                            'Control steps before an episode is truncated; 0 keeps the layout value.',
                            low=0, high=10**6)
        threshold = declare(self, 'success_threshold', 0.0,
                            'Success distance d_thres (m); 0 keeps the layout value.',
                            low=0.0, high=1.0)
        reset_mode = declare(self, 'reset_point_mass', 'layout',
                             'Whether the point mass returns to rest at a new episode.',
                             choices=['layout', 'true', 'false'])
        self.mode = declare(self, 'mode', 'lockstep',
                            'lockstep: one step per tagged excitation; realtime: timer at the control rate.',
                            choices=['lockstep', 'realtime'])
        self.feedback_timeout = declare(
            self, 'feedback_timeout', 1.0,
            'Lock-step: wall time (s) without a valid excitation before the last feedback is '
            'republished, so one lost message never deadlocks the loop.', low=0.01, high=3600.0)
        self.feedback_subscribers = declare(
            self, 'feedback_subscribers', 0,
            'Readers of step_feedback (controller + recorders) to wait for, at most '
            f'{STARTUP_WAIT_S:g} s after start-up, before the first step: a recorder started '
            'with the stack then has the first episode whole. 0: do not wait.', low=0, high=100)
        standard = declare(
            self, 'standard_interfaces', True,
            'Offer the standard simulation interfaces where simulation_interfaces is installed '
            '(they need the classic executor; muscle_naf_stack, which spins the '
            'EventsExecutor, turns them off).')
        self.realtime_factor = declare(self, 'realtime_factor', 1.0,
                                       'Realtime mode: simulated seconds per wall second.',
                                       low=0.001, high=1000.0)
        self.visualization_period = declare(
            self, 'visualization_period', 0.1,
            'Minimum wall time (s) between muscle_markers / pose messages; 0 publishes every '
            'step. Can be set at run time.', low=0.0, high=60.0, read_only=False)
        self.accept_untagged = declare(
            self, 'accept_untagged', False,
            'Also obey commands without a controller id (excitation_array, and MuscleExcitation '
            'with an empty controller): they claim the simulator as one source, "untagged".')
        self.claim = CommandClaim(declare(
            self, 'claim_timeout', 2.0,
            'Wall time (s) without a command from the controller that claimed this simulator '
            'after which another source may claim it.', low=0.01, high=3600.0))
        on_parameter_change(self, {'visualization_period':
                                   lambda v: setattr(self, 'visualization_period', v)})

        self.tracking, env = tracking_source(env, task_kind)
        overrides = {}
        if period > 0 and not self.tracking:
            overrides['control_period'] = period
        if max_steps > 0:
            overrides['max_episode_steps'] = max_steps
        if threshold > 0:
            overrides['success_threshold'] = threshold
        if reset_mode != 'layout':
            overrides['reset_point_mass'] = reset_mode == 'true'
        self.rng = np.random.default_rng(None if seed < 0 else seed)
        self.skeleton = None    # the skeleton's publishers (muscle_naf.sim_skeleton)
        model = skeleton_source(env)
        if model is not None:
            from muscle_naf.sim_skeleton import SkeletonOutputs, skeleton_task
            self.task = skeleton_task(model, self.tracking, overrides, seed)
            self.layout = self.task.layout
        elif self.tracking:
            from muscle_sim_node.tracking import TRACK_PERIOD, TrackingTask
            self.task = TrackingTask(load_layout(env, **overrides), seed=None if seed < 0 else seed,
                                     control_period=period if period > 0 else TRACK_PERIOD)
            self.layout = self.task.layout
        else:
            self.layout = load_layout(env, **overrides)
            self.task = MuscleTask(self.layout, seed=None if seed < 0 else seed)
        # ResetEpisode targets outside the motion domain are accepted (the paper's
        # out-of-domain test), but not absurd ones: at most this far from the origin (m).
        self.max_target_radius = 10.0 * float(np.max(np.linalg.norm(self.layout.anchors, axis=1)))
        self.bad_input = ThrottledCounter(self.get_logger(), self.get_clock())

        # A controller that joins late gets the current feedback at once (not after the
        # timeout): the step-0 message of the first episode is usually published before
        # anyone has matched.
        self.pub_feedback = self.create_publisher(
            StepFeedback, 'step_feedback', STREAM_QOS,
            event_callbacks=PublisherEventCallbacks(matched=self.on_feedback_matched))
        self.pub_layout = self.create_publisher(MuscleLayout, 'muscle_layout', LATCHED_QOS)
        self.pub_target = self.create_publisher(PoseStamped, 'target_pose', VIEW_QOS)
        self.pub_point = self.create_publisher(PoseStamped, 'point_mass_pose', VIEW_QOS)
        self.pub_markers = self.create_publisher(MarkerArray, 'muscle_markers', VIEW_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, 'diagnostics', VIEW_QOS)
        if model is not None:
            self.skeleton = SkeletonOutputs(self, self.task)
        self.create_subscription(MuscleExcitation, 'excitation', self.on_excitation, STREAM_QOS)
        self.create_subscription(Float64MultiArray, 'excitation_array', self.on_excitation_array,
                                 STREAM_QOS)
        self.create_service(ResetEpisode, 'reset_episode', self.on_reset_episode)
        self.commanded_target = None    # realtime tracking: the latest target_command point
        if self.tracking:
            self.create_subscription(PointStamped, 'target_command', self.on_target_command,
                                     VIEW_QOS)
        self.requests = ControllerRequests(self.task, self.tracking, self.bad_input.add)

        self.last_feedback: StepFeedback | None = None
        self.started = time.monotonic()
        self.last_progress = time.monotonic()
        self.last_view = -float('inf')
        self.held_excitation = np.zeros(self.task.num_muscles)
        self.counts = {'steps': 0, 'episodes': 0, 'stale_or_duplicate': 0, 'republished': 0}
        # the standard simulation interfaces (play / pause / stop, stepping), where installed
        self.standard = SimulationStandard(self, offered=standard)

        self.pub_layout.publish(self.layout_message())
        if self.mode == 'lockstep':
            self.create_timer(min(0.05, self.feedback_timeout / 2), self.check_timeout)
        else:
            self.create_timer(self.layout.control_period / self.realtime_factor, self.realtime_tick)
        self.create_timer(1.0, self.publish_diagnostics)
        self.start_episode(None)
        self.get_logger().info(
            f"env '{self.layout.name}'{' (tracking)' if self.tracking else ''}: "
            f"{self.task.num_muscles} muscles, {self.mode} mode, "
            f'control period {self.layout.control_period} s, d_thres {self.layout.success_threshold} m')

    # --- episode flow -------------------------------------------------------------------
    def start_episode(self, target, at_rest: bool | None = None, ended=None, trajectory=None):
        """at_rest None: the point mass returns to rest as reset_point_mass says. ended: the
        last step of the episode that just ended, repeated in this episode's step 0.
        Tracking: follow `trajectory` (a Trajectory; None: a random one from the node's rng)."""
        if self.tracking:
            self.commanded_target = None
            self.publish_result(self.task.reset(trajectory, self.rng), ended)
            self.counts['episodes'] += 1
            return
        self.requests.before_episode()  # never change the rule mid-episode
        self.publish_result(self.task.reset(target, reset_point_mass=at_rest), ended)
        self.counts['episodes'] += 1

    def advance(self, excitation: np.ndarray):
        """Stepping's one gate: `excitation` becomes the current excitation and takes one
        control step, unless the simulation is paused or stopped (muscle_naf.sim_standard),
        which only holds it."""
        if self.awaiting_listeners():
            # dropped, not held: the match republishes the step-0 feedback and the controller
            # answers it again (after STARTUP_WAIT_S the first step goes ahead regardless)
            self.counts['awaiting_listeners'] = self.counts.get('awaiting_listeners', 0) + 1
            return
        self.held_excitation = excitation
        if self.standard.admit_step():
            self.step_held()

    def awaiting_listeners(self) -> bool:
        return (self.counts['steps'] == 0
                and time.monotonic() - self.started < STARTUP_WAIT_S
                and self.pub_feedback.get_subscription_count() < self.feedback_subscribers)

    def step_held(self):
        """One control step with the current excitation, whatever the simulation state."""
        if self.commanded_target is not None:
            self.task.steer(self.commanded_target)
        result = self.task.step(self.held_excitation)
        self.counts['steps'] += 1
        self.publish_result(result)
        if result.terminal or result.truncated:  # the next episode starts by itself
            self.start_episode(None, ended=result)

    def publish_result(self, r, ended=None):
        reachable = r.target if self.tracking or self.skeleton is not None else \
            self.task.reachable_target
        msg = StepFeedback(episode=r.episode, step=r.step, target=to_point(r.target),
                           reachable_target=to_point(reachable),
                           point_mass=to_point(r.point_mass), distance=float(r.distance),
                           reward=float(r.reward), terminal=bool(r.terminal),
                           truncated=bool(r.truncated),
                           excitation=np.asarray(r.excitation, np.float32).tolist(),
                           muscle_force=np.asarray(r.muscle_force, np.float32).tolist(),
                           activation=np.asarray(r.activation, np.float32).tolist())
        v = getattr(r, 'velocity', None)
        v = self.task.world.velocity if v is None else v
        msg.velocity = Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))
        if self.tracking and r.step == 0:
            msg.reference = [to_point(x) for x in self.task.targets]
        if ended is not None:
            msg.ended_episode, msg.ended_step = ended.episode, ended.step
            msg.ended_point_mass = to_point(ended.point_mass)
            msg.ended_distance, msg.ended_reward = float(ended.distance), float(ended.reward)
            msg.ended_terminal, msg.ended_truncated = bool(ended.terminal), bool(ended.truncated)
        msg.header.frame_id = FRAME_ID
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_feedback.publish(msg)
        if self.skeleton is not None:
            self.skeleton.publish_state(r, msg.header.stamp)
        self.last_feedback = msg
        self.last_progress = time.monotonic()
        self.publish_view(r, msg.header.stamp)

    # --- inputs ---------------------------------------------------------------------------
    def checked(self, values, source: str):
        try:
            return validate_excitation(values, self.task.num_muscles)
        except ExcitationError as err:
            kind = 'rejected_wrong_length' if 'length' in str(err) else 'rejected_non_finite'
            self.bad_input.add(kind, f'{source}: {err}')
            return None

    def count_clipped(self, raw, source):
        raw = np.asarray(raw, dtype=np.float64)
        if raw.size and (raw.min() < 0.0 or raw.max() > 1.0):
            self.bad_input.add('clipped_out_of_range', f'{source}: values outside [0, 1] clipped')

    def admitted(self, source: str, topic: str, values):
        """The command's excitation if the command-source policy lets `source` command now,
        else None (counted): untagged sources only with accept_untagged; a valid command, then
        one claimed source at a time (muscle_naf.command_claim), so garbage claims nothing."""
        if source == UNTAGGED and not self.accept_untagged:
            self.bad_input.add('refused_untagged', f'{topic}: a command without a controller id '
                               '(start the simulator with accept_untagged:=true to obey these)')
            return None
        excitation = self.checked(values, topic)
        if excitation is None:
            return None
        if not self.claim.admit(source, time.monotonic()):
            self.bad_input.add('refused_not_claimant',
                               f"{topic}: from '{source}', but '{self.claim.owner}' drives this "
                               'simulator')
            return None
        self.count_clipped(values, topic)
        return excitation

    def on_excitation(self, msg: MuscleExcitation):
        excitation = self.admitted(msg.controller or UNTAGGED, 'excitation', msg.excitation)
        if excitation is None:
            return
        if msg.success_threshold != 0.0:
            self.requests.threshold(msg.success_threshold)
        self.requests.share(msg.out_of_domain_share)
        if self.mode == 'realtime':
            self.held_excitation = excitation
            return
        if msg.episode != self.task.episode or msg.step != self.task.step_index:
            self.counts['stale_or_duplicate'] += 1
            return
        self.advance(excitation)

    def on_excitation_array(self, msg: Float64MultiArray):
        # ros2_control forward-command convention: untagged, so in lock-step mode each
        # message advances the current step.
        excitation = self.admitted(UNTAGGED, 'excitation_array', msg.data)
        if excitation is None:
            return
        if self.mode == 'realtime':
            self.held_excitation = excitation
        else:
            self.advance(excitation)

    def refuse_reset(self, response, problem: str, kind: str = 'rejected_reset_trajectory'):
        self.bad_input.add(kind, f'reset_episode: {problem}')
        response.success = False
        response.message = problem
        response.feedback = self.last_feedback or StepFeedback()
        return response

    def on_reset_episode(self, request, response):
        target = None
        if self.tracking:
            if request.use_target:
                return self.refuse_reset(response, 'use_target: this simulator tracks '
                                         'trajectories (give trajectory instead)',
                                         'rejected_reset_target')
            trajectory = None
            if request.trajectory:
                try:
                    trajectory = self.task.trajectory_from_points(
                        [from_point(q) for q in request.trajectory], 'reset_episode trajectory')
                except ValueError as err:
                    return self.refuse_reset(response, str(err))
            self.start_episode(None, trajectory=trajectory)
            response.success = True
            response.message = (f'episode {self.task.episode} started: {self.task.num_steps} '
                                f'steps of {self.task.period:g} s')
            response.feedback = self.last_feedback
            return response
        if request.trajectory:
            return self.refuse_reset(response, 'trajectory: this simulator runs reaching '
                                     'episodes (start it with a tracking env, e.g. '
                                     'point2d_6_track)')
        if request.use_target:
            problem = None
            if not is_finite_point(request.target):
                problem = 'target has a non-finite coordinate'
            elif np.linalg.norm(from_point(request.target)) > self.max_target_radius:
                problem = (f'target is {np.linalg.norm(from_point(request.target)):.3g} m from the '
                           f'origin, more than {self.max_target_radius:.3g} m (10x the anchors)')
            if problem is not None:
                self.bad_input.add('rejected_reset_target', f'reset_episode: {problem}')
                response.success = False
                response.message = problem
                response.feedback = self.last_feedback or StepFeedback()
                return response
            target = from_point(request.target)
        self.start_episode(target)
        response.success = True
        response.message = f'episode {self.task.episode} started'
        response.feedback = self.last_feedback
        return response

    # --- timers ---------------------------------------------------------------------------
    def on_feedback_matched(self, info):
        if info.current_count_change > 0 and self.last_feedback is not None:
            self.pub_feedback.publish(self.last_feedback)

    def check_timeout(self):
        if self.last_feedback is not None and \
                time.monotonic() - self.last_progress > self.feedback_timeout:
            self.pub_feedback.publish(self.last_feedback)
            # while paused this only says "still here" (muscle_naf.sim_standard)
            self.counts['republished' if self.standard.playing else 'republished_paused'] += 1
            self.last_progress = time.monotonic()

    def realtime_tick(self):
        self.advance(self.held_excitation)

    def on_target_command(self, msg: PointStamped):
        """Realtime tracking: from the next control step on, the target is this point (and
        stays it until the next command), the rest of the episode's trajectory is dropped and
        the episode lasts while commands come."""
        x = from_point(msg.point)
        problem = None
        if self.mode != 'realtime':
            kind, problem = 'refused_target_command_lockstep', 'target_command is for realtime mode'
        elif msg.header.frame_id != FRAME_ID:
            kind, problem = 'rejected_target_command_frame', \
                f"frame '{msg.header.frame_id}', expected '{FRAME_ID}'"
        elif not np.all(np.isfinite(x)):
            kind, problem = 'rejected_target_command_non_finite', 'a non-finite coordinate'
        else:
            if self.layout.dimension == 2:
                x[1] = 0.0
            try:
                check_domain(Trajectory([0.0, 1.0], [x, x], 'target_command'), self.task.domain)
            except ValueError as err:
                kind, problem = 'rejected_target_command_domain', str(err)
        if problem is not None:
            self.bad_input.add(kind, f'target_command: {problem}')
            return
        self.commanded_target = x
        self.counts['target_commands'] = self.counts.get('target_commands', 0) + 1

    # --- outputs --------------------------------------------------------------------------
    def layout_message(self) -> MuscleLayout:
        lay = self.layout
        msg = MuscleLayout(env_name=lay.name, dimension=lay.dimension,
                           muscle_names=list(lay.muscle_names),
                           anchors=[to_point(a) for a in lay.anchors],
                           muscle_models=list(lay.muscle_models),
                           max_force=[float(f) for f in lay.max_forces],
                           success_threshold=float(lay.success_threshold),
                           success_reward=float(lay.success_reward), mass=float(lay.mass),
                           control_period=float(lay.control_period),
                           max_episode_steps=int(lay.max_episode_steps),
                           tracking=bool(self.tracking),
                           domain_min=to_point(self.task.domain.bounds[0]),
                           domain_max=to_point(self.task.domain.bounds[1]),
                           observation_min=to_point(self.task.box[0]),
                           observation_max=to_point(self.task.box[1]))
        msg.header.frame_id = FRAME_ID
        msg.header.stamp = self.get_clock().now().to_msg()
        return msg

    def publish_view(self, r, stamp):
        now = time.monotonic()
        if now - self.last_view < self.visualization_period:
            return
        self.last_view = now
        for pub, xyz in ((self.pub_target, r.target), (self.pub_point, r.point_mass)):
            pose = PoseStamped()
            pose.header.frame_id, pose.header.stamp = FRAME_ID, stamp
            pose.pose.position = to_point(xyz)
            pose.pose.orientation.w = 1.0
            pub.publish(pose)
        self.pub_markers.publish(self.markers(r, stamp) if self.skeleton is None else
                                 self.skeleton.markers(r, stamp))

    def markers(self, r, stamp) -> MarkerArray:
        def marker(mid, mtype, scale, rgba):
            m = Marker(ns='muscle_naf', id=mid, type=mtype, action=Marker.ADD)
            m.header.frame_id, m.header.stamp = FRAME_ID, stamp
            m.pose.orientation.w = 1.0
            m.scale.x = m.scale.y = m.scale.z = scale
            m.color = ColorRGBA(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])
            return m
        anchors = marker(0, Marker.SPHERE_LIST, 0.006, (0.6, 0.6, 0.6, 1.0))
        anchors.points = [to_point(a) for a in self.layout.anchors]
        muscles = marker(1, Marker.LINE_LIST, 0.002, (1.0, 0.0, 0.0, 1.0))
        excitation = r.excitation if len(r.excitation) else np.zeros(self.task.num_muscles)
        for anchor, a in zip(self.layout.anchors, excitation):
            color = ColorRGBA(r=float(a), g=0.2, b=float(1.0 - a), a=1.0)  # blue idle, red excited
            muscles.points += [to_point(anchor), to_point(r.point_mass)]
            muscles.colors += [color, color]
        target = marker(2, Marker.SPHERE, 2 * self.layout.success_threshold, (0.0, 0.8, 0.0, 0.6))
        target.pose.position = to_point(r.target)
        point = marker(3, Marker.SPHERE, 0.005, (0.0, 0.3, 1.0, 1.0))
        point.pose.position = to_point(r.point_mass)
        return MarkerArray(markers=[anchors, muscles, target, point])

    executor_kind = 'single_threaded'

    def shutdown(self):
        self.publish_diagnostics()     # the final counts

    def publish_diagnostics(self):
        counts = {**self.counts, **self.bad_input.counts, 'claim_handovers': self.claim.handovers,
                  'simulation_state': self.standard.state_name}
        owner = self.claim.owner or 'none'
        status = DiagnosticStatus(level=DiagnosticStatus.OK, name=self.get_fully_qualified_name(),
                                  message=f'{self.mode}, episode {self.task.episode}, '
                                          f'commanded by {owner}',
                                  hardware_id=self.layout.name,
                                  values=[KeyValue(key=k, value=str(v)) for k, v in sorted(counts.items())])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(msg)


def main():
    # The classic executor: Jazzy's EventsExecutor raises 'Guard conditions not supported'
    # on the one the standard simulation interfaces' action wakes the node with.
    # Signals only set a flag (muscle_naf.ros_common.run_node), so a second Ctrl-C during the
    # shutdown cannot abort it.
    run_node(MuscleSimNode, 'muscle_sim_node', lambda node: False,
             errors=(LayoutError, ValueError, ParameterException))


if __name__ == '__main__':
    main()
