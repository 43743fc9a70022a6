"""Validation of a skeleton model mapping (as read from YAML): model_from_dict, the checks
listed in model.py's docstring; every problem raises ModelError naming the file and field."""
from __future__ import annotations

import math

import numpy as np

from ..muscles import LINEAR, MODELS, OPTIONAL_PARAMS, PARAM_DEFAULTS, MuscleParams, _frozen
from .model import (BODY_KEYS, GRAVITY, JOINT_KEYS, MIN_SEGMENT, MUSCLE_KEYS, NAME_RE, REQUIRED,
                    SHAPES, TOP_KEYS, WORLD, WORLD_ALIASES, Body, Joint, Model, ModelError,
                    MusclePath)

#: keys of a wrap point {wrap: {...}}
WRAP_KEYS = {'body', 'position', 'radius', 'side'}


# --- field checks -----------------------------------------------------------------------------
class _Checker:
    def __init__(self, source):
        self.source = source

    def fail(self, name, problem):
        raise ModelError(self.source, name, problem)

    def number(self, name, value, *, positive=False, nonneg=False, integer=False):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(name, f'expected a number, got {value!r}')
        v = float(value)
        if not math.isfinite(v):
            self.fail(name, f'must be finite, got {value!r}')
        if integer and not v.is_integer():
            self.fail(name, f'expected an integer, got {value!r}')
        if positive and v <= 0:
            self.fail(name, f'must be > 0, got {value!r}')
        if nonneg and v < 0:
            self.fail(name, f'must be >= 0, got {value!r}')
        return int(v) if integer else v

    def vector(self, name, value, n=3, **kw):
        if not isinstance(value, (list, tuple)) or len(value) != n:
            self.fail(name, f'expected a list of {n} numbers, got {value!r}')
        return [self.number(f'{name}[{j}]', v, **kw) for j, v in enumerate(value)]

    def mapping(self, name, value, allowed, required=()):
        if not isinstance(value, dict):
            self.fail(name, f'expected a mapping, got {value!r}')
        unknown = set(value) - set(allowed)
        if unknown:
            self.fail(f'{name}.{sorted(map(str, unknown))[0]}',
                      f'unknown key (allowed: {sorted(allowed)})')
        for k in required:
            if k not in value:
                self.fail(f'{name}.{k}', 'missing')
        return value

    def seq(self, name, value, min_len=1):
        if not isinstance(value, list) or len(value) < min_len:
            self.fail(name, f'expected a list of at least {min_len} entries, got {value!r}')
        return value

    def ident(self, name, value):
        if not isinstance(value, str) or not NAME_RE.match(value):
            self.fail(name, f'expected a lowercase identifier [a-z][a-z0-9_]*, got {value!r}')
        return value


def shape_inertia(shape: dict, mass: float) -> np.ndarray:
    """Principal moments (about the centre, shape axes) of a uniform solid of this mass."""
    kind = shape['type']
    if kind == 'sphere':
        return np.full(3, 0.4 * mass * shape['radius'] ** 2)
    if kind == 'box':
        sx, sy, sz = shape['size']
        return mass / 12.0 * np.array([sy * sy + sz * sz, sx * sx + sz * sz, sx * sx + sy * sy])
    r, h = shape['radius'], shape['length']
    if kind == 'cylinder':
        along, across = 0.5 * mass * r * r, mass * (3 * r * r + h * h) / 12.0
    else:   # capsule: cylinder of length h plus two hemispheres, mass by volume
        vc, vs = math.pi * r * r * h, 4.0 / 3.0 * math.pi * r ** 3
        mc, ms = mass * vc / (vc + vs), mass * vs / (vc + vs)
        along = 0.5 * mc * r * r + 0.4 * ms * r * r
        across = (mc * (3 * r * r + h * h) / 12.0
                  + ms * (0.4 * r * r + h * h / 4.0 + 3.0 * h * r / 8.0))
    out = np.full(3, across)
    out['xyz'.index(shape.get('axis', 'z'))] = along
    return out


def _shape(chk, name, value):
    if not isinstance(value, dict) or value.get('type') not in SHAPES:
        chk.fail(f'{name}.type', f'expected one of {sorted(SHAPES)}, got '
                 f'{value.get("type") if isinstance(value, dict) else value!r}')
    kind = value['type']
    chk.mapping(name, value, SHAPES[kind], required=sorted(SHAPES[kind] - {'axis'}))
    out = {'type': kind}
    if kind == 'box':
        out['size'] = chk.vector(f'{name}.size', value['size'], positive=True)
        return out
    out['radius'] = chk.number(f'{name}.radius', value['radius'], positive=True)
    if kind in ('capsule', 'cylinder'):
        out['length'] = chk.number(f'{name}.length', value['length'], positive=True)
        axis = value.get('axis', 'z')
        if axis not in ('x', 'y', 'z'):
            chk.fail(f'{name}.axis', f'expected x, y or z, got {axis!r}')
        out['axis'] = axis
    return out


#: the muscle-law keys a skeleton model accepts: muscles.PARAM_DEFAULTS and the opt-in
#: muscles.OPTIONAL_PARAMS (activation_damping), which the point-mass layouts refuse
LAW_KEYS = {**PARAM_DEFAULTS, **OPTIONAL_PARAMS}


def _muscle_params(chk, name, value):
    out = {}
    for k, v in value.items():
        if k not in LAW_KEYS:
            continue
        if k == 'model':
            if v not in MODELS:
                chk.fail(f'{name}.model', f'unknown model {v!r} (one of {list(MODELS)})')
            out[k] = v
        elif k in ('damping', 'passive_fraction', 'activation_damping'):
            out[k] = chk.number(f'{name}.{k}', v, nonneg=True)
        else:
            out[k] = chk.number(f'{name}.{k}', v, positive=True)
    return out


# --- the model --------------------------------------------------------------------------------
def model_from_dict(data: dict, source: str = '<dict>', default_name: str = 'custom') -> Model:
    """Validate a model mapping (as read from YAML) and build the Model."""
    chk = _Checker(source)
    if not isinstance(data, dict):
        chk.fail('<top>', 'a model must be a mapping')
    unknown = set(data) - TOP_KEYS
    if unknown:
        chk.fail(sorted(map(str, unknown))[0], f'unknown key (allowed: {sorted(TOP_KEYS)})')
    for key in REQUIRED:
        if data.get(key) is None:
            chk.fail(key, 'missing')
    name = data.get('name', default_name)
    if not isinstance(name, str) or not name:
        chk.fail('name', f'expected a non-empty string, got {name!r}')
    plane = data.get('plane')
    if plane not in (None, 'xz'):
        chk.fail('plane', f"expected 'xz' or null, got {plane!r}")
    grav = data.get('gravity', False)
    if grav is True:
        gravity = list(GRAVITY)
    elif grav is False or grav is None:
        gravity = [0.0, 0.0, 0.0]
    else:
        gravity = chk.vector('gravity', grav)

    # bodies
    bodies = {}
    for i, b in enumerate(chk.seq('bodies', data['bodies'])):
        where = f'bodies[{i}]'
        chk.mapping(where, b, BODY_KEYS, required=('name', 'mass'))
        bname = chk.ident(f'{where}.name', b['name'])
        if bname in WORLD_ALIASES or bname in bodies:
            chk.fail(f'{where}.name', f'{bname!r} is reserved or already used')
        mass = chk.number(f'{where}.mass', b['mass'], positive=True)
        com = chk.vector(f'{where}.center_of_mass', b.get('center_of_mass', [0.0, 0.0, 0.0]))
        shape = _shape(chk, f'{where}.shape', b['shape']) if b.get('shape') is not None else None
        if b.get('inertia') is not None:
            inertia = chk.vector(f'{where}.inertia', b['inertia'], positive=True)
        elif shape is not None:
            inertia = shape_inertia(shape, mass).tolist()
        else:
            chk.fail(f'{where}.inertia', 'missing: give inertia [ixx, iyy, izz] or a shape')
        bodies[bname] = Body(bname, mass, _frozen(com), _frozen(inertia), shape)

    def body_ref(where, value, allow_world=True):
        if not isinstance(value, str):
            chk.fail(where, f'expected a body name, got {value!r}')
        if value in WORLD_ALIASES:
            if not allow_world:
                chk.fail(where, f'{value!r} is the fixed ground: it cannot be a child')
            return WORLD
        if value not in bodies:
            chk.fail(where, f'unknown body {value!r} (bodies: {sorted(bodies)} or world)')
        return value

    # joints: exactly one parent joint per body, a tree rooted at the world
    joints, child_of = [], {}
    for i, j in enumerate(chk.seq('joints', data['joints'])):
        where = f'joints[{i}]'
        chk.mapping(where, j, JOINT_KEYS, required=('name', 'parent', 'child', 'axis', 'limits'))
        jname = chk.ident(f'{where}.name', j['name'])
        if any(x.name == jname for x in joints) or jname in bodies:
            chk.fail(f'{where}.name', f'{jname!r} is already used')
        if j.get('type', 'revolute') != 'revolute':
            chk.fail(f'{where}.type', f"only 'revolute' joints are supported, got {j['type']!r}")
        parent = body_ref(f'{where}.parent', j['parent'])
        child = body_ref(f'{where}.child', j['child'], allow_world=False)
        if child in child_of:
            chk.fail(f'{where}.child', f'body {child!r} already has a parent joint '
                     f'({child_of[child]!r})')
        child_of[child] = jname
        origin = chk.vector(f'{where}.origin', j.get('origin', [0.0, 0.0, 0.0]))
        axis = np.array(chk.vector(f'{where}.axis', j['axis']))
        norm = float(np.linalg.norm(axis))
        if norm < 1e-9:
            chk.fail(f'{where}.axis', 'must not be zero')
        lim = chk.vector(f'{where}.limits', j['limits'], n=2)
        if not lim[0] < lim[1]:
            chk.fail(f'{where}.limits', f'lower must be < upper, got {lim}')
        damping = chk.number(f'{where}.damping', j.get('damping', 0.0), nonneg=True)
        joints.append(Joint(jname, parent, child, _frozen(origin), _frozen(axis / norm),
                            lim[0], lim[1], damping))
    for bname in bodies:
        if bname not in child_of:
            chk.fail('joints', f'body {bname!r} has no parent joint')
    if plane == 'xz':
        for i, j in enumerate(joints):
            if abs(abs(j.axis[1]) - 1.0) > 1e-9 or abs(j.origin[1]) > 1e-12:
                chk.fail(f'joints[{i}].axis', "a planar ('xz') model needs joints about the "
                         "y axis with origins at y = 0")
    # tree order (parents first); a loop leaves bodies unplaced
    order, placed = [], {WORLD}
    while len(order) < len(joints):
        ready = [j for j in joints if j.parent in placed and j.child not in placed]
        if not ready:
            loop = sorted(j.child for j in joints if j.child not in placed)
            chk.fail('joints', f'bodies {loop} are not connected to the world (a loop?)')
        for j in ready:
            order.append(j.child)
            placed.add(j.child)
    jidx = {j.name: k for k, j in enumerate(joints)}

    # muscles
    defaults = data.get('muscle_defaults') or {}
    chk.mapping('muscle_defaults', defaults, LAW_KEYS)
    defaults = _muscle_params(chk, 'muscle_defaults', defaults)
    names, paths, params = [], [], []
    for i, m in enumerate(chk.seq('muscles', data['muscles'])):
        where = f'muscles[{i}]'
        chk.mapping(where, m, MUSCLE_KEYS | set(OPTIONAL_PARAMS), required=('name', 'path'))
        mname = chk.ident(f'{where}.name', m['name'])
        if mname in names:
            chk.fail(f'{where}.name', f'{mname!r} is already used')
        pts = chk.seq(f'{where}.path', m['path'], min_len=2)
        pbodies, ppos, pradii, psides = [], [], [], []
        for k, pt in enumerate(pts):
            pw = f'{where}.path[{k}]'
            if isinstance(pt, dict) and 'wrap' in pt:
                chk.mapping(pw, pt, {'wrap'}, required=('wrap',))
                ww = f'{pw}.wrap'
                wrap = chk.mapping(ww, pt['wrap'], WRAP_KEYS, required=sorted(WRAP_KEYS))
                if plane != 'xz':
                    chk.fail(ww, "wrapping cylinders need a planar model (plane: xz): the "
                             "cylinder axis is the plane's normal")
                if k == 0 or k == len(pts) - 1:
                    chk.fail(ww, 'a wrap cannot be the first or last point of a path (it '
                             'lies between two fixed points)')
                if pradii and pradii[-1] > 0:
                    chk.fail(ww, f'two wraps in a row (path[{k - 1}] is one) are not '
                             f'supported: put a fixed (via) point between them')
                pbodies.append(body_ref(f'{ww}.body', wrap['body']))
                ppos.append(chk.vector(f'{ww}.position', wrap['position']))
                pradii.append(chk.number(f'{ww}.radius', wrap['radius'], positive=True))
                side = wrap['side']
                if isinstance(side, bool) or side not in (1, -1):
                    chk.fail(f'{ww}.side', f'expected +1 or -1 (the sense round the cylinder '
                             f'about +y, from the previous point to the next), got {side!r}')
                psides.append(float(side))
                if abs(ppos[-1][1]) > 1e-12:
                    chk.fail(f'{ww}.position[1]', 'must be 0 in a planar model')
                continue
            chk.mapping(pw, pt, {'body', 'position'}, required=('body', 'position'))
            pbodies.append(body_ref(f'{pw}.body', pt['body']))
            ppos.append(chk.vector(f'{pw}.position', pt['position']))
            pradii.append(0.0)
            psides.append(0.0)
            if plane == 'xz' and abs(ppos[-1][1]) > 1e-12:
                chk.fail(f'{pw}.position[1]', 'must be 0 in a planar model')
        if len(set(pbodies)) < 2:
            chk.fail(f'{where}.path', f'all points are on {pbodies[0]!r}: the muscle crosses '
                     f'no joint')
        merged = {**PARAM_DEFAULTS, **defaults, **_muscle_params(chk, where, m)}
        if merged['model'] == LINEAR and merged['max_length'] <= merged['rest_length']:
            chk.fail(f'{where}.max_length', f'l_max must be > l_0 (rest_length), got '
                     f'{merged["max_length"]} <= {merged["rest_length"]}')
        names.append(mname)
        wraps = any(r > 0 for r in pradii)
        paths.append(MusclePath(mname, tuple(pbodies), _frozen(ppos),
                                _frozen(pradii) if wraps else None,
                                _frozen(psides) if wraps else None))
        params.append(merged)

    ee = chk.mapping('end_effector', data['end_effector'], {'name', 'body', 'position'},
                     required=('body', 'position'))
    ee_name = chk.ident('end_effector.name', ee.get('name', 'hand'))
    ee_body = body_ref('end_effector.body', ee['body'], allow_world=False)
    ee_pos = chk.vector('end_effector.position', ee['position'])
    if plane == 'xz' and abs(ee_pos[1]) > 1e-12:
        chk.fail('end_effector.position[1]', 'must be 0 in a planar model')

    kw = {}
    for key, opts in (('control_period', dict(positive=True)), ('substep', dict(positive=True)),
                      ('success_threshold', dict(positive=True)), ('success_reward', {})):
        if key in data:
            kw[key] = chk.number(key, data[key], **opts)
    if 'max_episode_steps' in data:
        kw['max_episode_steps'] = chk.number('max_episode_steps', data['max_episode_steps'],
                                             positive=True, integer=True)
    period, sub = kw.get('control_period', 0.02), kw.get('substep', 0.005)
    if sub > period + 1e-12:
        chk.fail('substep', f'{sub} s is longer than the control period {period} s')
    if abs(period / sub - round(period / sub)) > 1e-6:
        chk.fail('substep', f'{sub} s does not divide the control period {period} s')
    act = data.get('activation_dynamics')
    if act is True:
        act = {}
    if act is not None and act is not False:
        chk.mapping('activation_dynamics', act, {'tau_act', 'tau_deact'})
        kw['activation_dynamics'] = tuple(
            chk.number(f'activation_dynamics.{k}', act.get(k, d), positive=True)
            for k, d in (('tau_act', 0.01), ('tau_deact', 0.04)))

    def joint_values(name, value, pairs):
        chk.mapping(name, value, jidx, required=tuple(jidx))
        out = []
        for jn, k in jidx.items():
            j = joints[k]
            if pairs:
                lo, hi = chk.vector(f'{name}.{jn}', value[jn], n=2)
                if not (j.lower <= lo < hi <= j.upper):
                    chk.fail(f'{name}.{jn}', f'must satisfy {j.lower} <= low < high <= '
                             f'{j.upper} (the joint limits), got {[lo, hi]}')
                out.append([lo, hi])
            else:
                v = chk.number(f'{name}.{jn}', value[jn])
                if not j.lower <= v <= j.upper:
                    chk.fail(f'{name}.{jn}', f'{v} is outside the joint limits '
                             f'[{j.lower}, {j.upper}]')
                out.append(v)
        return out

    init = data.get('initial_posture', 'rest')
    initial = None if init in ('rest', None) else _frozen(joint_values('initial_posture', init,
                                                                       False))
    ws = data.get('workspace')
    if ws is None:
        workspace = _frozen([[j.lower, j.upper] for j in joints])
    else:
        chk.mapping('workspace', ws, {'joints'}, required=('joints',))
        workspace = _frozen(joint_values('workspace.joints', ws['joints'], True))
    desc = data.get('description', '')
    if not isinstance(desc, str):
        chk.fail('description', 'expected a string')
    raw = dict(data)
    raw.setdefault('name', name)
    model = Model(name=name, bodies=tuple(bodies[b] for b in order), joints=tuple(joints),
                  muscle_names=tuple(names), paths=tuple(paths),
                  muscles=MuscleParams.from_dicts(params),
                  end_effector=(ee_name, ee_body, _frozen(ee_pos)), gravity=_frozen(gravity),
                  plane=plane, initial_posture=initial, workspace=workspace, description=desc,
                  source=source, raw=raw, **kw)
    _check_segments(chk, model)
    return model


def _check_segments(chk, model: Model):
    """At the reference pose (q = 0): two consecutive fixed path points that coincide (the unit
    vector of that segment is undefined); a wrap's neighbouring point inside its circle."""
    from .kinematics import Kinematics
    kin = Kinematics(model)
    frames = kin.frames(np.zeros(model.num_joints))
    for i, path in enumerate(model.paths):
        pts = kin.world_points(frames, path.bodies, path.positions)
        wrap = path.is_wrap
        for k in range(len(pts) - 1):
            if wrap[k] or wrap[k + 1]:
                continue
            if np.linalg.norm(pts[k + 1] - pts[k]) < MIN_SEGMENT:
                chk.fail(f'muscles[{i}].path[{k + 1}]', f'coincides with path[{k}] at the '
                         f'reference pose (all joint angles 0): zero-length segment')
        for k in np.flatnonzero(wrap):
            radius = float(path.radii[k])
            for nb in (k - 1, k + 1):
                d = pts[nb] - pts[k]
                dist = float(np.hypot(d[0], d[2]))
                if dist <= radius * (1.0 + 1e-9):
                    chk.fail(f'muscles[{i}].path[{k}].wrap.radius', f'path[{nb}] lies inside '
                             f'the cylinder at the reference pose (all joint angles 0): '
                             f'{dist:.6g} m from its centre, radius {radius:g} m')
