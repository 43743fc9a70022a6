"""muscle_naf.layout_pin: the agent node's layout checks, on plain message objects (no
rclpy graph)."""
import math

from muscle_naf.layout_pin import layout_digest, layout_values
from muscle_naf.ros_common import to_point
from muscle_naf_msgs.msg import MuscleLayout


def layout(**change):
    msg = MuscleLayout(env_name='point2d_6', dimension=2, success_threshold=0.005,
                       muscle_names=[f'm{i}' for i in range(6)],
                       anchors=[to_point((math.cos(i), math.sin(i), 0.0)) for i in range(6)],
                       observation_min=to_point((-1, -1, -0.01)),
                       observation_max=to_point((1, 1, 0.01)))
    for key, value in change.items():
        setattr(msg, key, value)
    return msg


def test_a_valid_layout_gives_its_threshold_and_box():
    threshold, (low, high) = layout_values(layout())
    assert threshold == 0.005 and low.tolist() == [-1, -1, -0.01] and high.tolist() == [1, 1, 0.01]


def test_malformed_layouts_give_one_line():
    bad = [dict(muscle_names=[]), dict(anchors=[to_point((0, 0, 0))] * 5),
           dict(dimension=4), dict(success_threshold=0.0), dict(success_threshold=math.nan),
           dict(anchors=[to_point((math.inf, 0, 0))] * 6),
           dict(observation_max=to_point((1, -1, 0.01))),           # zero / negative extent
           dict(observation_min=to_point((math.nan, -1, -0.01)))]
    for change in bad:
        problem = layout_values(layout(**change))
        assert isinstance(problem, str) and '\n' not in problem, change


def test_the_digest_ignores_the_header_and_sees_every_field():
    a, b = layout(), layout()
    b.header.stamp.sec, b.header.frame_id = 12, 'world'
    assert layout_digest(a) == layout_digest(b) and b.header.stamp.sec == 12
    c = layout(success_threshold=0.005 + 1e-12)
    assert layout_digest(c) != layout_digest(a)
