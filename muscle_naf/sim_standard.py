"""The ROS 2 standard simulation interfaces (package simulation_interfaces) for muscle_sim_node.

Offered where the package is importable, as relative names in the node's namespace:
get_simulator_features, get_simulation_state, set_simulation_state, step_simulation,
reset_simulation (services) and simulate_steps (action). Without the package the node runs
without them (one info line) and always plays.

- A step is one control period with the current excitation: the last one the simulator
  accepted (zero before any), published as the normal StepFeedback; an episode that ends
  starts the next one, as when playing.
- Playing: the node steps as it does without these interfaces (lock-step commands, the
  realtime timer). Paused: only StepSimulation / SimulateSteps step. Paused or stopped, a
  lock-step command for the current step is held as the current excitation; if it is still
  for the current step when the simulation plays again, that step is taken at once. Stopped:
  paused after a reset (a new episode, point mass at rest); simulated time is not reset.
- Transitions: playing <-> paused, playing or paused -> stopped, stopped -> playing; stopped ->
  paused is INCORRECT_TRANSITION (as SetSimulationState.srv says), the current state again
  ALREADY_IN_TARGET_STATE, quitting, the world states and unknown values
  RESULT_FEATURE_UNSUPPORTED.
- Stepping while not paused, or while a SimulateSteps goal runs, is RESULT_INCORRECT_STATE
  (Result.msg's code for this case). StepSimulation steps inside its callback: the node
  answers nothing else meanwhile. SimulateSteps lets the executor run between steps (cancel,
  state changes, commands); playing or stopping aborts it.
- ResetSimulation supports SCOPE_STATE only (what reset_episode does, with the point mass at
  rest whatever reset_point_mass says); any other scope, SCOPE_DEFAULT / SCOPE_ALL included,
  is RESULT_FEATURE_UNSUPPORTED.
- While not playing the lock-step feedback timeout still republishes the last feedback (a
  controller does not take the simulator for gone), counted as republished_paused, not as
  republished; diagnostics carry simulation_state.
"""
from __future__ import annotations

import time

from rclpy.action import ActionServer, CancelResponse

PLAYING, PAUSED, STOPPED = 1, 2, 0      # SimulationState values
STATE_NAMES = {STOPPED: 'stopped', PLAYING: 'playing', PAUSED: 'paused'}


class _NextCycle:
    """Awaiting this resumes the coroutine on the executor's next cycle (rclpy runs a pending
    coroutine task again each cycle), after the callbacks that are ready meanwhile."""

    def __await__(self):
        yield


class SimulationStandard:
    """The standard interfaces on `node` (a MuscleSimNode), or none (always playing) where
    simulation_interfaces is missing or they are not `offered`. The node asks admit_step()
    before each step."""

    def __init__(self, node, offered: bool = True):
        self.node = node
        self.state = PLAYING
        self.held_for = None         # (episode, step) of a lock-step command held while paused
        self.goal_running = False
        self.available = False
        if not offered:
            return
        try:
            import simulation_interfaces.action as action
            import simulation_interfaces.msg as msg
            import simulation_interfaces.srv as srv
        except ImportError:
            node.get_logger().info('simulation_interfaces not found: the standard simulation '
                                   'services (get_simulator_features, ...) are not offered')
            return
        self.available = True
        self.msg, self.srv, self.action = msg, srv, action
        node.counts['republished_paused'] = 0
        self.wake = node.create_guard_condition(lambda: None)
        for name, kind, callback in (
                ('get_simulator_features', srv.GetSimulatorFeatures, self.on_features),
                ('get_simulation_state', srv.GetSimulationState, self.on_get_state),
                ('set_simulation_state', srv.SetSimulationState, self.on_set_state),
                ('step_simulation', srv.StepSimulation, self.on_step),
                ('reset_simulation', srv.ResetSimulation, self.on_reset)):
            node.create_service(kind, name, callback)
        self.action_server = ActionServer(node, action.SimulateSteps, 'simulate_steps',
                                          self.on_simulate_steps,
                                          cancel_callback=lambda goal: CancelResponse.ACCEPT)

    @property
    def playing(self) -> bool:
        return self.state == PLAYING

    @property
    def state_name(self) -> str:
        return STATE_NAMES[self.state]

    def admit_step(self) -> bool:
        """The node's gate: True while playing; otherwise False, and a lock-step command is
        remembered as held for the current step."""
        if self.playing:
            return True
        if self.node.mode == 'lockstep':
            self.held_for = (self.node.task.episode, self.node.task.step_index)
        return False

    def result(self, code: int, message: str = ''):
        return self.msg.Result(result=code, error_message=message)

    # --- services ---------------------------------------------------------------------------
    def on_features(self, request, response):
        f = self.msg.SimulatorFeatures
        response.features.features = [
            f.SIMULATION_RESET, f.SIMULATION_RESET_STATE, f.SIMULATION_STATE_GETTING,
            f.SIMULATION_STATE_SETTING, f.SIMULATION_STATE_PAUSE, f.STEP_SIMULATION_SINGLE,
            f.STEP_SIMULATION_MULTIPLE, f.STEP_SIMULATION_ACTION]
        response.features.custom_info = (
            f'muscle_sim_node ({self.node.mode} mode): a step is one control period '
            f'({self.node.layout.control_period} s) with the last accepted excitation; '
            'ResetSimulation SCOPE_STATE starts a new episode with the point mass at rest. '
            'See docs/NODES.md.')
        return response

    def on_get_state(self, request, response):
        response.state.state = self.state
        response.result = self.result(self.msg.Result.RESULT_OK)
        return response

    def on_set_state(self, request, response):
        target, R, S = request.state.state, self.msg.Result, self.srv.SetSimulationState.Response
        if target not in STATE_NAMES:
            response.result = self.result(R.RESULT_FEATURE_UNSUPPORTED, f'state {target}: only '
                                          'playing, paused and stopped can be set')
        elif target == self.state:
            response.result = self.result(S.ALREADY_IN_TARGET_STATE, f'already {self.state_name}')
        elif self.state == STOPPED and target == PAUSED:
            response.result = self.result(S.INCORRECT_TRANSITION,
                                          'a stopped simulation can be played, not paused')
        else:
            self.state = target
            if target == STOPPED:
                self.reset()
            elif target == PLAYING:
                self.resume()
            response.result = self.result(R.RESULT_OK)
        return response

    def on_step(self, request, response):
        refusal = self.step_refusal()
        if refusal is not None:
            response.result = refusal
            return response
        for _ in range(request.steps):
            self.node.step_held()
        response.result = self.result(self.msg.Result.RESULT_OK)
        return response

    def on_reset(self, request, response):
        R = self.msg.Result
        if request.scope != self.srv.ResetSimulation.Request.SCOPE_STATE:
            response.result = self.result(R.RESULT_FEATURE_UNSUPPORTED, (
                f'scope {request.scope}: only SCOPE_STATE (2) is supported (a new episode, point '
                'mass at rest); simulated time and the episode count are not reset'))
            return response
        self.reset()
        response.result = self.result(R.RESULT_OK)
        return response

    # --- the action -----------------------------------------------------------------------
    async def on_simulate_steps(self, goal):
        R, result = self.msg.Result, self.action.SimulateSteps.Result()
        total, done = goal.request.steps, 0
        refusal = self.step_refusal()
        if refusal is not None:
            result.result = refusal
            goal.abort()
            return result
        self.goal_running = True
        try:
            while done < total and not goal.is_cancel_requested and self.state == PAUSED:
                self.node.step_held()
                done += 1
                goal.publish_feedback(self.action.SimulateSteps.Feedback(
                    completed_steps=done, remaining_steps=total - done))
                self.wake.trigger()      # a cancel request or a state change is taken now
                await _NextCycle()
        finally:
            self.goal_running = False
        if goal.is_cancel_requested:
            result.result = self.result(R.RESULT_OK, f'canceled after {done} of {total} steps')
            goal.canceled()
        elif done < total:
            result.result = self.result(R.RESULT_INCORRECT_STATE, (
                f'the simulation was {self.state_name} after {done} of {total} steps'))
            goal.abort()
        else:
            result.result = self.result(R.RESULT_OK)
            goal.succeed()
        return result

    # --- helpers --------------------------------------------------------------------------
    def step_refusal(self):
        R = self.msg.Result
        if self.state != PAUSED:
            return self.result(R.RESULT_INCORRECT_STATE,
                               f'the simulation is {self.state_name}: stepping needs it paused')
        if self.goal_running:
            return self.result(R.RESULT_INCORRECT_STATE, 'a SimulateSteps goal is running')
        return None

    def reset(self):
        """A new episode with the point mass at rest (ResetSimulation SCOPE_STATE, stop)."""
        self.held_for = None
        self.node.start_episode(None, at_rest=True)

    def resume(self):
        """Playing again: a lock-step command held for the current step takes it now."""
        node = self.node
        node.last_progress = time.monotonic()
        if self.held_for == (node.task.episode, node.task.step_index):
            node.step_held()
        self.held_for = None
