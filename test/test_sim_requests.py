"""ControllerRequests (muscle_sim_node/requests.py): what a controller's commands may change
in a simulator's task, and when. No ROS."""
import math

from muscle_sim_node.layout import load_layout
from muscle_sim_node.requests import ControllerRequests
from muscle_sim_node.task import MuscleTask


def make(tracking=False):
    task = MuscleTask(load_layout('point2d_6'), seed=0)
    refused = []
    return task, ControllerRequests(task, tracking, lambda kind, text: refused.append(kind)), \
        refused


def test_threshold_applies_at_the_next_episode_only():
    task, req, refused = make()
    shipped = task.layout.success_threshold
    req.threshold(0.02)
    assert task.layout.success_threshold == shipped     # not mid-episode
    req.before_episode()
    assert task.layout.success_threshold == 0.02
    req.threshold(shipped)                              # back to the layout's own
    req.before_episode()
    assert task.layout.success_threshold == shipped and refused == []


def test_bad_values_are_refused_and_change_nothing():
    task, req, refused = make()
    shipped = task.layout.success_threshold
    for bad in (math.nan, math.inf, -0.01, 0.0, 1.5):
        req.threshold(bad)
        req.before_episode()
    assert task.layout.success_threshold == shipped
    assert refused == ['rejected_threshold'] * 5
    refused.clear()
    for bad in (math.nan, -0.1, 1.0, 2.0):
        req.share(bad)
    assert task.out_of_domain_share == 0.0 and refused == ['rejected_out_of_domain_share'] * 4
    req.share(0.2)
    assert task.out_of_domain_share == 0.2 and len(refused) == 4


def test_tracking_ignores_the_threshold_and_refuses_a_share():
    task, req, refused = make(tracking=True)
    shipped = task.layout.success_threshold
    req.threshold(0.02)
    req.before_episode()
    assert task.layout.success_threshold == shipped and refused == []
    req.share(0.0)       # the default: nothing asked
    req.share(0.1)
    assert refused == ['rejected_out_of_domain_share']
