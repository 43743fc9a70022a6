"""The stack's processes for one set of options: the single description that
`muscle_naf_bringup` (argv for subprocesses) and `launch/train.launch.py` (launch_ros Node
actions) both start. No rclpy import.

    opts = StackOptions(mode='train', env='point2d_6', steps=2000)
    run = run_folder(opts)
    for spec in node_specs(opts, run):
        spec.executable, spec.namespace, spec.ros_args()   # ['--ros-args', '--params-file', ...]

Run folder layout: <run>/bags/<namespace or 'env'> (one recorder per simulator namespace),
<run>/logs/ros (ROS_LOG_DIR of every node), checkpoints, CSV and JSON files of the agent.
"""
from __future__ import annotations

import dataclasses
import datetime
import json
import pathlib

MODES = ('train', 'evaluate', 'act')
RECORD_SPLITS = ('episode', 'episodes', 'run')
STOP_GRACE_S = 15.0   # after SIGINT, how long a node may take to stop (checkpoint, bags)
MAX_RESTARTS = 5      # restarts of a simulator or recorder (and, in the bringup, the agent)


@dataclasses.dataclass
class StackOptions:
    mode: str = 'train'            # the agent's: train | evaluate | act
    env: str = 'point2d_6'         # env id, layout YAML path or name, or a sim params file
    steps: int = 60000             # train: environment steps
    eval_episodes: int = 500
    seed: int = 0                  # the agent's; simulator i gets seed + i
    num_sims: int = 1              # simulators in namespaces env_0..env_k-1 (one: no namespace)
    record: bool = True            # one episode_recorder per simulator namespace
    # A trained agent ends an episode every 1-5 steps (~100 episodes/s): a bag per episode
    # is more files than the recorder can open and close, so runs group episodes by default.
    record_split: str = 'episodes'
    episodes_per_bag: int = 200
    checkpoint: str = ''           # evaluate/act: required; train: resume from it
    agent_config: str = ''         # '' = the installed config/agent.yaml
    overrides: list = dataclasses.field(default_factory=list)   # agent config key=value
    run_dir: str = ''              # '' = runs/<mode>_<env>_<time> below the working directory
    compose: bool = False          # simulators + agent in one muscle_naf_stack process


@dataclasses.dataclass(frozen=True)
class NodeSpec:
    """One process of the stack: executable of package muscle_naf and its ROS arguments, or
    (executable muscle_naf_stack) the nodes it runs in one process, as `members`."""
    label: str          # recorder<i>, sim<i>, agent (the bringup's log file <run>/logs/<label>.log)
    executable: str
    namespace: str = ''
    params_file: str = ''
    parameters: dict = dataclasses.field(default_factory=dict)
    members: tuple = ()

    def arguments(self) -> list:
        """The process's arguments after its executable."""
        if self.members:
            return [a for m in self.members for a in ('--node', m.executable, *m.ros_args())]
        return self.ros_args()

    def with_agent_parameters(self, **values) -> 'NodeSpec':
        """This spec with `values` added to the agent's parameters (a member's, composed)."""
        if self.members:
            return dataclasses.replace(self, members=tuple(
                m.with_agent_parameters(**values) if m.executable == 'naf_agent_node' else m
                for m in self.members))
        return dataclasses.replace(self, parameters={**self.parameters, **values})

    def ros_args(self) -> list:
        """`--ros-args ...` as `ros2 run muscle_naf <executable>` takes them."""
        remap = ['-r', f'__ns:=/{self.namespace}'] if self.namespace else []
        return ['--ros-args', *self.parameter_args(), *remap]

    def parameter_args(self) -> list:
        """The params file, then one `-p name:=value` per parameter. Values are written as
        JSON (a YAML subset): a string stays a string whatever it looks like."""
        args = ['--params-file', self.params_file] if self.params_file else []
        for name, value in self.parameters.items():
            args += ['-p', f'{name}:={json.dumps(value, ensure_ascii=False)}']
        return args


def share_dir() -> pathlib.Path:
    from ament_index_python.packages import get_package_share_directory
    return pathlib.Path(get_package_share_directory('muscle_naf'))


def env_name(env: str) -> str:
    return pathlib.Path(env).stem


def is_params_file(path: pathlib.Path) -> bool:
    """A ROS params file (a section with ros__parameters), as opposed to a layout YAML."""
    import yaml
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError):
        return path.suffix == '.yaml'   # unreadable: the bringup's check says why
    return isinstance(data, dict) and any(isinstance(v, dict) and 'ros__parameters' in v
                                          for v in data.values())


def sim_source(env: str) -> tuple:
    """(params file, parameters) that make the simulators run `env`: a sim params file given
    as a path; an environment id with a shipped params file (config/<env>.yaml); otherwise a
    layout, passed as the node's `env` parameter: a layout YAML path (made absolute), or a
    name the node resolves (muscle_sim_node.layout: $MUSCLE_NAF_LAYOUT_PATH, then the
    shipped layouts)."""
    path = pathlib.Path(env)
    if path.suffix == '.yaml' and (not path.is_file() or is_params_file(path)):
        return str(path.resolve()), {}
    shipped = share_dir() / 'config' / f'{env}.yaml'
    if path.suffix != '.yaml' and shipped.is_file():
        return str(shipped), {}
    return '', {'env': str(path.resolve()) if path.suffix == '.yaml' else env}


TASKS = ('auto', 'reaching', 'tracking')


def tracking_source(env: str, task: str = 'auto') -> tuple:
    """(tracking?, layout id or path) of the simulator's `env` and `task` parameters: task
    'auto' makes a tracking env id (<paper layout>_track, the ids muscle_sim_node.envs
    registers as tracking envs, without importing it: no PyBullet here) a tracking simulator on
    its layout; 'tracking' runs tracking episodes on any layout; 'reaching' never. What
    muscle_sim_node does, what the bringup checks and which agent config a run gets."""
    if task == 'reaching':
        return False, env
    from muscle_sim_node.layout import tracking_base
    base = tracking_base(env)
    if base is not None:
        return True, base
    return task == 'tracking', env


def skeleton_source(env: str) -> str | None:
    """The skeleton model file (config/models/<name>.yaml, docs/SKELETON.md) the simulator's
    `env` names, else None (a layout). A YAML path is a model file when its top-level mapping
    has `bodies` or `joints` (a layout file has neither key); a name is a model when no layout
    has it (muscle_sim_node.layout.layout_dirs: layouts win) and a model does
    (muscle_sim_node.skeleton.model.model_dirs: $MUSCLE_NAF_MODEL_PATH, the installed and the
    source tree's config/models). A path that does not exist or does not parse: None (the
    layout loader then names the file and the problem). No PyBullet here."""
    import os
    import yaml
    from muscle_sim_node.layout import LayoutError, resolve_layout_path
    text = str(env)
    path = pathlib.Path(text).expanduser()
    if path.suffix in ('.yaml', '.yml') or os.sep in text or path.is_file():
        try:
            data = yaml.safe_load(path.read_text(encoding='utf-8'))
        except (OSError, UnicodeDecodeError, yaml.YAMLError):
            return None
        return str(path) if isinstance(data, dict) and ('bodies' in data or 'joints' in data) \
            else None
    try:
        resolve_layout_path(text)
        return None
    except LayoutError:
        pass
    from muscle_sim_node.skeleton.model import ModelError, resolve_model_path
    try:
        return str(resolve_model_path(text))
    except ModelError:
        return None


def agent_config_path(opts: StackOptions) -> str:
    """The agent config: the given one, else the one the env takes by default (the rule of
    naf_agent_node.envutil.default_config_for, muscle_sim_node.layout.tracking_base): the
    installed config/agent_track.yaml for a tracking env, config/agent.yaml for any other."""
    if opts.agent_config:
        return opts.agent_config
    _, extra = sim_source(opts.env)
    if 'env' in extra and tracking_source(extra['env'])[0]:   # not for a sim params file
        from naf_agent_node.config import TRACK_CONFIG_PATH
        installed = share_dir() / 'config' / TRACK_CONFIG_PATH.name
        return str(installed if installed.is_file() else TRACK_CONFIG_PATH)
    return str(share_dir() / 'config' / 'agent.yaml')


def run_folder(opts: StackOptions, now: datetime.datetime | None = None) -> pathlib.Path:
    """The run folder, absolute (default runs/<mode>_<env>_<YYYYmmdd_HHMMSS>)."""
    stamp = (now or datetime.datetime.now()).strftime('%Y%m%d_%H%M%S')
    return pathlib.Path(opts.run_dir or f'runs/{opts.mode}_{env_name(opts.env)}_{stamp}').resolve()


def namespaces(opts: StackOptions) -> list:
    return [f'env_{i}' for i in range(opts.num_sims)] if opts.num_sims > 1 else ['']


def node_env(run: pathlib.Path) -> dict:
    """Environment variables every node gets: rcl's file logs in the run folder."""
    return {'PYTHONUNBUFFERED': '1', 'ROS_LOG_DIR': str(run / 'logs' / 'ros')}


def node_specs(opts: StackOptions, run: pathlib.Path) -> list:
    """Recorders first (they miss nothing), then the simulators, the agent last; composed,
    the simulators and the agent are one muscle_naf_stack process, labelled 'agent'."""
    run = pathlib.Path(run)
    ns_list = namespaces(opts)
    specs = []
    if opts.record:
        for i, ns in enumerate(ns_list):
            specs.append(NodeSpec(f'recorder{i}', 'episode_recorder', ns, parameters={
                'output_dir': str(run / 'bags' / (ns or 'env')), 'run_name': run.name,
                'split': opts.record_split, 'episodes_per_bag': opts.episodes_per_bag}))
    sim_params, sim_extra = sim_source(opts.env)
    for i, ns in enumerate(ns_list):
        specs.append(NodeSpec(f'sim{i}', 'muscle_sim_node', ns, sim_params,
                              {**sim_extra, 'seed': opts.seed + i, 'mode': 'lockstep',
                               'feedback_subscribers': 2 if opts.record else 1}))
    agent = {'mode': opts.mode, 'config': agent_config_path(opts), 'run_dir': str(run),
             'seed': opts.seed, 'train_steps': opts.steps, 'eval_episodes': opts.eval_episodes,
             'env_namespaces': ns_list, 'excitation_subscribers': 2 if opts.record else 1}
    if opts.overrides:
        agent['overrides'] = list(opts.overrides)
    if opts.checkpoint:
        agent['checkpoint'] = str(pathlib.Path(opts.checkpoint).resolve())
    agent_spec = NodeSpec('agent', 'naf_agent_node', parameters=agent)
    if opts.compose:
        sims = tuple(s for s in specs if s.executable == 'muscle_sim_node')
        specs = [s for s in specs if s not in sims]
        agent_spec = NodeSpec('agent', 'muscle_naf_stack', members=(*sims, agent_spec))
    specs.append(agent_spec)
    return specs


def options_from_strings(values: dict) -> StackOptions:
    """StackOptions from launch-argument strings (missing or '' keys keep the default);
    `overrides` is whitespace-separated key=value items. Raises ValueError."""
    opts = StackOptions()
    for f in dataclasses.fields(StackOptions):
        text = values.get(f.name, '')
        if text == '':
            continue
        default = getattr(opts, f.name)
        if isinstance(default, bool):
            if text.lower() not in ('true', 'false', '1', '0'):
                raise ValueError(f'{f.name}:={text}: expected true or false')
            value = text.lower() in ('true', '1')
        elif isinstance(default, int):
            try:
                value = int(text)
            except ValueError:
                raise ValueError(f'{f.name}:={text}: expected an integer') from None
        elif isinstance(default, list):
            value = text.split()
        else:
            value = text
        setattr(opts, f.name, value)
    if opts.mode not in MODES:
        raise ValueError(f'mode:={opts.mode}: expected one of {", ".join(MODES)}')
    if opts.record_split not in RECORD_SPLITS:
        raise ValueError(f'record_split:={opts.record_split}: expected one of '
                         f'{", ".join(RECORD_SPLITS)}')
    return opts
