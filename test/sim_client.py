"""A plain rclpy client of muscle_sim_node for tests (not the agent): it speaks the lock-step
protocol by hand and collects what the node publishes."""
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from muscle_naf.ros_common import LATCHED_QOS, STREAM_QOS, VIEW_QOS
from muscle_naf_msgs.msg import EpisodeSummary, MuscleExcitation, MuscleLayout, StepFeedback
from muscle_naf_msgs.srv import ResetEpisode


class SimClient:
    def __init__(self, namespace: str = '', name: str = 'test_sim_client'):
        self.node = Node(name, namespace=namespace or None)
        self.feedback: list[StepFeedback] = []
        self.summaries: list[EpisodeSummary] = []
        self.layout: MuscleLayout | None = None
        self.diagnostics: dict[str, str] = {}
        self.node.create_subscription(StepFeedback, 'step_feedback', self.feedback.append, STREAM_QOS)
        self.node.create_subscription(EpisodeSummary, 'episode_summary', self.summaries.append,
                                      STREAM_QOS)
        self.node.create_subscription(MuscleLayout, 'muscle_layout',
                                      lambda m: setattr(self, 'layout', m), LATCHED_QOS)
        self.node.create_subscription(DiagnosticArray, 'diagnostics', self._on_diag, VIEW_QOS)
        self.pub = self.node.create_publisher(MuscleExcitation, 'excitation', STREAM_QOS)
        self.pub_array = self.node.create_publisher(Float64MultiArray, 'excitation_array', STREAM_QOS)
        self.reset_client = self.node.create_client(ResetEpisode, 'reset_episode')

    def _on_diag(self, msg):
        for status in msg.status:
            self.diagnostics = {kv.key: kv.value for kv in status.values}

    def spin_until(self, predicate, timeout: float, what: str):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            rclpy.spin_once(self.node, timeout_sec=0.02)
            value = predicate()
            if value:
                return value
        raise AssertionError(f'timed out after {timeout} s waiting for {what}')

    def spin_for(self, seconds: float):
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            rclpy.spin_once(self.node, timeout_sec=0.02)

    def wait_ready(self, timeout=30.0):
        """Layout received and our publisher matched by the sim's subscription."""
        self.spin_until(lambda: self.layout is not None and self.pub.get_subscription_count() > 0,
                        timeout, 'the simulator (muscle_layout + excitation subscription)')
        return self.layout

    def send(self, episode, step, excitation, controller='test_sim_client', success_threshold=0.0):
        self.pub.publish(MuscleExcitation(episode=episode, step=step,
                                          excitation=[float(a) for a in excitation],
                                          controller=controller,
                                          success_threshold=success_threshold))

    def next_feedback(self, after: int, timeout=10.0) -> StepFeedback:
        """Wait for the feedback message number `after` (0-based index into self.feedback)."""
        self.spin_until(lambda: len(self.feedback) > after, timeout, f'feedback #{after}')
        return self.feedback[after]

    def wait_step(self, episode: int, step: int, timeout=10.0) -> StepFeedback:
        """The feedback for (episode, step). Duplicates (republished on a timeout or when
        another subscriber matches) are fine: the first match is returned."""
        return self.spin_until(
            lambda: next((f for f in self.feedback if (f.episode, f.step) == (episode, step)),
                         None), timeout, f'feedback for episode {episode} step {step}')

    def reset(self, target=None, timeout=10.0):
        req = ResetEpisode.Request()
        if target is not None:
            req.use_target = True
            req.target.x, req.target.y, req.target.z = (float(v) for v in target)
        self.spin_until(lambda: self.reset_client.service_is_ready(), timeout, 'reset_episode')
        future = self.reset_client.call_async(req)
        self.spin_until(future.done, timeout, 'reset_episode response')
        return future.result()

    def destroy(self):
        self.node.destroy_node()
