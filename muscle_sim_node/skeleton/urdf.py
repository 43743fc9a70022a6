"""URDF text of a skeleton model: a fixed 'world' link, one link per body, one revolute joint
per body. Links carry their inertial (centre of mass, mass, principal inertia about the centre
of mass, body axes) and, when the model gives a shape, a visual (a capsule is drawn as a
cylinder of the same length plus radius caps: URDF has no standard capsule). No collision
geometry: the bones touch nothing, so PyBullet does no collision work. Joint limits go into
<limit>, damping into <dynamics damping>, which PyBullet applies as joint damping.
"""
from __future__ import annotations

import math
from xml.sax.saxutils import quoteattr

from .model import WORLD, Model

_AXIS_RPY = {'x': (0.0, math.pi / 2, 0.0), 'y': (math.pi / 2, 0.0, 0.0), 'z': (0.0, 0.0, 0.0)}


def _v(values) -> str:
    return ' '.join(repr(float(v)) for v in values)


def _visual(body) -> list:
    shape = body.shape
    if shape is None:
        return []
    kind = shape['type']
    rpy = (0.0, 0.0, 0.0)
    if kind == 'sphere':
        geom = f'<sphere radius="{float(shape["radius"])!r}"/>'
    elif kind == 'box':
        geom = f'<box size="{_v(shape["size"])}"/>'
    else:
        length = shape['length'] + (2 * shape['radius'] if kind == 'capsule' else 0.0)
        geom = f'<cylinder radius="{float(shape["radius"])!r}" length="{float(length)!r}"/>'
        rpy = _AXIS_RPY[shape.get('axis', 'z')]
    return ['    <visual>',
            f'      <origin xyz="{_v(body.com)}" rpy="{_v(rpy)}"/>',
            f'      <geometry>{geom}</geometry>',
            '    </visual>']


def model_urdf(model: Model) -> str:
    """The URDF document (str) of the model."""
    lines = ['<?xml version="1.0"?>', f'<robot name={quoteattr(model.name)}>',
             f'  <link name="{WORLD}"/>']
    for body in model.bodies:
        ixx, iyy, izz = (float(v) for v in body.inertia)
        lines += [f'  <link name="{body.name}">',
                  '    <inertial>',
                  f'      <origin xyz="{_v(body.com)}" rpy="0 0 0"/>',
                  f'      <mass value="{float(body.mass)!r}"/>',
                  f'      <inertia ixx="{ixx!r}" ixy="0" ixz="0" iyy="{iyy!r}" iyz="0" '
                  f'izz="{izz!r}"/>',
                  '    </inertial>',
                  *_visual(body),
                  '  </link>']
    for j in model.joints:
        lines += [f'  <joint name="{j.name}" type="revolute">',
                  f'    <parent link="{j.parent}"/>',
                  f'    <child link="{j.child}"/>',
                  f'    <origin xyz="{_v(j.origin)}" rpy="0 0 0"/>',
                  f'    <axis xyz="{_v(j.axis)}"/>',
                  f'    <limit lower="{float(j.lower)!r}" upper="{float(j.upper)!r}" '
                  f'effort="0" velocity="1000"/>',
                  f'    <dynamics damping="{float(j.damping)!r}" friction="0"/>',
                  '  </joint>']
    lines.append('</robot>')
    return '\n'.join(lines) + '\n'
