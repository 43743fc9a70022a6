"""The simulator node's outputs for a skeleton model (docs/SKELETON.md, section ROS).

The node runs a skeleton (muscle_sim_node.skeleton.sim.SkeletonSim) in place of a MuscleTask
when its `env` names one (muscle_naf.stack.skeleton_source); this module builds and publishes
what only a skeleton has, all relative topic names, frame world:

- `joint_states` (sensor_msgs/JointState, every step while it has a subscriber, stamped like
  the step's StepFeedback; the latest state, if skipped for want of one, goes to the first
  reader that matches): the model's joint names, q (rad), qd (rad/s), effort = the
  muscles' joint torques (N m);
- `robot_description` (std_msgs/String, transient-local, as robot_state_publisher offers it):
  the URDF of muscle_sim_node/skeleton/urdf.py, so robot_state_publisher + RViz's RobotModel
  draw the arm;
- `skeleton_model` (muscle_naf_msgs/SkeletonModel, transient-local): bodies, joints, paths;
- `markers()`: the MarkerArray published on muscle_markers: one LINE_STRIP per muscle (ns
  `muscle_paths`, id = muscle index) through its path, coloured by its activation (blue idle,
  red active, as the point-mass markers), the bones (ns `muscle_naf`, id 0, LINE_LIST), the
  target (id 2) and the hand (id 3).
"""
from __future__ import annotations

import pathlib

import numpy as np
from geometry_msgs.msg import Vector3
from rclpy.event_handler import PublisherEventCallbacks
from sensor_msgs.msg import JointState
from std_msgs.msg import ColorRGBA, String
from visualization_msgs.msg import Marker, MarkerArray

from muscle_naf.ros_common import FRAME_ID, LATCHED_QOS, STREAM_QOS, to_point
from muscle_naf_msgs.msg import (SkeletonBody, SkeletonJoint, SkeletonModel, SkeletonMuscle,
                                 SkeletonPathPoint)
from muscle_sim_node.skeleton.sim import SkeletonSim
from muscle_sim_node.skeleton.urdf import model_urdf


def skeleton_task(model_file: str, tracking: bool, overrides: dict, seed: int) -> SkeletonSim:
    """The node's task for a skeleton model file, with the node's parameter overrides
    (control_period, max_episode_steps, success_threshold). Raises ValueError (the node exits
    2) for what a skeleton does not do: tracking, and reset_point_mass false (the arm starts
    every episode at its start posture); a bad model raises ModelError ('<file>: <field>: ...')."""
    name = pathlib.Path(model_file).stem
    if tracking:
        raise ValueError(f"task: skeleton model '{name}' runs reaching episodes only")
    overrides = dict(overrides)
    if overrides.pop('reset_point_mass', True) is False:
        raise ValueError(f"reset_point_mass: skeleton model '{name}' starts every episode at "
                         'its start posture (use layout or true)')
    return SkeletonSim(model_file, seed=None if seed < 0 else seed, **overrides)


def _vector(v) -> Vector3:
    return Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def skeleton_model_message(model, start_posture) -> SkeletonModel:
    """The SkeletonModel message of a muscle_sim_node.skeleton Model (header left to the caller)."""
    bodies = []
    for b in model.bodies:
        shape = b.shape or {}
        kind = shape.get('type', '')
        dims = {'capsule': ('length', 'radius'), 'cylinder': ('length', 'radius'),
                'sphere': ('radius',)}.get(kind, ())
        sizes = [float(shape[k]) for k in dims] if kind != 'box' else \
            [float(v) for v in shape['size']]
        bodies.append(SkeletonBody(name=b.name, mass=float(b.mass), center_of_mass=to_point(b.com),
                                   inertia=_vector(b.inertia), shape=kind,
                                   shape_dimensions=sizes,
                                   shape_axis=shape.get('axis', 'z') if kind in
                                   ('capsule', 'cylinder') else ''))
    joints = [SkeletonJoint(name=j.name, type='revolute', parent=j.parent, child=j.child,
                            origin=to_point(j.origin), axis=_vector(j.axis), lower=float(j.lower),
                            upper=float(j.upper), damping=float(j.damping))
              for j in model.joints]
    muscles = []
    for name, path, law, fmax in zip(model.muscle_names, model.paths, model.muscles.models,
                                     model.max_forces):
        radii = path.radii if path.radii is not None else np.zeros(len(path.bodies))
        sides = path.sides if path.sides is not None else np.zeros(len(path.bodies))
        points = [SkeletonPathPoint(body=body, position=to_point(pos), wrap_radius=float(r),
                                    wrap_side=int(s) if r > 0 else 0)
                  for body, pos, r, s in zip(path.bodies, path.positions, radii, sides)]
        muscles.append(SkeletonMuscle(name=name, model=law, max_force=float(fmax), path=points))
    ee_name, ee_body, ee_pos = model.end_effector
    ws = np.asarray(model.workspace, dtype=np.float64)
    return SkeletonModel(name=model.name, dimension=model.dimension,
                         gravity=_vector(model.gravity), bodies=bodies, joints=joints,
                         muscles=muscles, end_effector_name=ee_name, end_effector_body=ee_body,
                         end_effector_position=to_point(ee_pos),
                         start_posture=[float(v) for v in start_posture],
                         workspace_lower=[float(v) for v in ws[:, 0]],
                         workspace_upper=[float(v) for v in ws[:, 1]])


def joint_state_message(joint_names, r, torques, stamp) -> JointState:
    """JointState of a SkeletonStep r (q, qd) and the muscles' joint torques, frame world."""
    msg = JointState(name=list(joint_names), position=[float(v) for v in r.joint_positions],
                     velocity=[float(v) for v in r.joint_velocities],
                     effort=[float(v) for v in torques])
    msg.header.frame_id, msg.header.stamp = FRAME_ID, stamp
    return msg


def activation_color(a: float) -> ColorRGBA:
    a = float(np.clip(a, 0.0, 1.0))
    return ColorRGBA(r=a, g=0.2, b=1.0 - a, a=1.0)      # blue idle, red active


def markers(sim: SkeletonSim, r, stamp) -> MarkerArray:
    """The muscle paths (one LINE_STRIP each), the bones, the target and the hand at the state
    of result r (module doc)."""
    def marker(ns, mid, mtype, scale, rgba=(1.0, 1.0, 1.0, 1.0)):
        m = Marker(ns=ns, id=mid, type=mtype, action=Marker.ADD)
        m.header.frame_id, m.header.stamp = FRAME_ID, stamp
        m.pose.orientation.w = 1.0
        m.scale.x = m.scale.y = m.scale.z = scale
        m.color = ColorRGBA(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])
        return m
    activation = r.activation if len(r.activation) else np.zeros(sim.num_muscles)
    out = []
    for i, (line, a) in enumerate(zip(sim.path_polylines(), activation)):
        strip = marker('muscle_paths', i, Marker.LINE_STRIP, 0.004)
        strip.color = activation_color(a)
        strip.points = [to_point(p) for p in line]
        out.append(strip)
    bones = marker('muscle_naf', 0, Marker.LINE_LIST, 0.012, (0.85, 0.85, 0.8, 1.0))
    bones.points = [to_point(p) for seg in sim.bones() for p in seg]
    target = marker('muscle_naf', 2, Marker.SPHERE, 2 * sim.layout.success_threshold,
                    (0.0, 0.8, 0.0, 0.6))
    target.pose.position = to_point(r.target)
    hand = marker('muscle_naf', 3, Marker.SPHERE, 0.01, (0.0, 0.3, 1.0, 1.0))
    hand.pose.position = to_point(r.point_mass)
    return MarkerArray(markers=out + [bones, target, hand])


class SkeletonOutputs:
    """The node's skeleton publishers: robot_description and skeleton_model once (latched),
    joint_states per step."""

    def __init__(self, node, sim: SkeletonSim):
        self.node, self.sim = node, sim
        self.joint_names = sim.model.joint_names
        self.pub_joints = node.create_publisher(
            JointState, 'joint_states', STREAM_QOS,
            event_callbacks=PublisherEventCallbacks(matched=self.on_joints_matched))
        self.unsent = None  # (result, stamp) of the latest state, skipped for want of readers
        self.pub_urdf = node.create_publisher(String, 'robot_description', LATCHED_QOS)
        self.pub_model = node.create_publisher(SkeletonModel, 'skeleton_model', LATCHED_QOS)
        self.pub_urdf.publish(String(data=model_urdf(sim.model)))
        msg = skeleton_model_message(sim.model, sim.start_posture)
        msg.header.frame_id = FRAME_ID
        msg.header.stamp = node.get_clock().now().to_msg()
        self.pub_model.publish(msg)

    def publish_state(self, r, stamp):
        """joint_states of result r (the latest), when someone listens: the torques cost a
        pass of the paths."""
        if self.pub_joints.get_subscription_count() > 0:
            self.unsent = None
            self.pub_joints.publish(joint_state_message(self.joint_names, r,
                                                        self.sim.joint_torques(), stamp))
        else:
            self.unsent = (r, stamp)

    def on_joints_matched(self, info):
        """The first reader gets the latest state if it was skipped: the step-0 state of a
        lock-step run, published before anyone listened (its feedback is republished on match
        too), so a recorder has the joint state of every step it has the feedback of."""
        if info.current_count_change > 0 and self.unsent is not None:
            self.publish_state(*self.unsent)

    def markers(self, r, stamp) -> MarkerArray:
        return markers(self.sim, r, stamp)
