"""One source of defaults: train.launch.py and muscle_naf_bringup start the same stack (the same
processes, namespaces and parameters, composed or not) and default to the same run folder.
Nothing is started: the bringup's processes are recorded, the launch file's Node actions
substituted as launch_ros does before it executes them.

Skipped when `ros2` is not on PATH: launch and launch_ros come with the ros2 tools
(tools/test.sh puts them there when it can).
"""
import importlib.util
import pathlib
import re
import shutil

import pytest
import yaml

from ros_helpers import ROOT

pytestmark = pytest.mark.skipif(
    shutil.which('ros2') is None,
    reason='no ros2 command on PATH (a ROS 2 install, or source build/ros2tools/activate.sh '
           'made by ../shared/tools/ros2-cli-setup.sh; tools/test.sh does that when it can)')


def effective(argv):
    """What a node gets from its command line: (executable, namespace, parameters merged from
    the params files, then the -p values). A composed process (muscle_naf_stack): its
    executable, '/', and {'nodes': what each `--node` section's node gets}."""
    if '--node' in argv:
        starts = [i for i, a in enumerate(argv) if a == '--node'] + [len(argv)]
        return pathlib.Path(argv[0]).name, '/', {'nodes': [
            effective(argv[i + 1:j]) for i, j in zip(starts, starts[1:])]}
    values, namespace = {}, '/'
    for flag, value in zip(argv, argv[1:]):
        if flag == '--params-file':
            for section in (yaml.safe_load(pathlib.Path(value).read_text()) or {}).values():
                values.update(section.get('ros__parameters', {}))
        elif flag == '-p':
            name, text = value.split(':=', 1)
            values[name] = yaml.safe_load(text)
        elif flag == '-r' and value.startswith('__ns:='):
            namespace = value.split(':=', 1)[1]
    return pathlib.Path(argv[0]).name, namespace, values


def bringup_nodes(monkeypatch, cli):
    """The nodes muscle_naf_bringup starts for a command line (its Process recorded)."""
    from muscle_naf import bringup
    seen = []

    class Recorded:
        def __init__(self, name, argv, env, log_dir, echo=False, append=False):
            seen.append(effective(argv))
            self.name, self.proc = name, type('P', (), {'poll': lambda s: 0, 'returncode': 0})()

        def stop(self):
            return 0
    monkeypatch.setattr(bringup, 'Process', Recorded)
    monkeypatch.setattr(bringup, 'claim_domain_id', lambda preferred=None: 1)
    assert bringup.main([*cli, '--quiet']) == 0
    return seen


def launch_nodes(arguments):
    """The nodes train.launch.py's actions start for launch arguments (their command lines,
    substituted as launch_ros does before it executes a Node)."""
    from launch import LaunchContext
    from launch.substitutions import LocalSubstitution
    from launch.utilities import perform_substitutions
    from launch_ros.actions import Node
    spec = importlib.util.spec_from_file_location('train_launch',
                                                  ROOT / 'launch' / 'train.launch.py')
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    context = LaunchContext()
    context.launch_configurations.update({k: d for k, (d, _) in module.ARGUMENTS.items()})
    context.launch_configurations.update(arguments)
    seen = []
    for action in module.stack_nodes(context):
        if isinstance(action, Node):
            action._perform_substitutions(context)
            argv = [perform_substitutions(context, part) for part in action.cmd
                    if not any(isinstance(s, LocalSubstitution) for s in part)]
            name, _, values = effective(argv)
            namespace = action.expanded_node_namespace   # none given (a composed process): '/'
            seen.append((name, '/' if namespace == Node.UNSPECIFIED_NODE_NAMESPACE else namespace,
                         values))
    return seen


CASES = [  # (bringup command line, launch arguments)
    (['train'], {}),
    (['train', '--num-sims', '2', '--seed', '3', '--steps', '1234', '--eval-episodes', '4',
      '--record-split', 'episode', '--episodes-per-bag', '7', '--set', 'lr=0.001',
      '--set', 'batch_size=64', '--env', 'point2d_14'],
     {'num_sims': '2', 'seed': '3', 'train_steps': '1234', 'eval_episodes': '4',
      'record_split': 'episode', 'episodes_per_bag': '7', 'set': 'lr=0.001 batch_size=64',
      'env': 'point2d_14'}),
    (['evaluate', '--checkpoint', '{ckpt}', '--no-record', '--agent-config', '{paper}'],
     {'mode': 'evaluate', 'checkpoint': '{ckpt}', 'record': 'false', 'agent_config': '{paper}'}),
]


@pytest.mark.parametrize('cli, arguments', CASES)
def test_launch_file_and_bringup_start_the_same_nodes_with_the_same_parameters(
        cli, arguments, tmp_path, monkeypatch):
    from naf_agent_node.agent import NAFAgent
    NAFAgent(3, 6).save(tmp_path / 'ckpt.pt')
    fill = {'{ckpt}': str(tmp_path / 'ckpt.pt'),
            '{paper}': str(ROOT / 'config' / 'agent_paper.yaml')}
    cli = [fill.get(a, a) for a in cli] + ['--run-dir', str(tmp_path / 'run')]
    arguments = {k: fill.get(v, v) for k, v in arguments.items()}
    arguments['run_dir'] = str(tmp_path / 'run')
    from_bringup, from_launch = bringup_nodes(monkeypatch, cli), launch_nodes(arguments)
    assert from_launch == from_bringup
    assert len(from_launch) == (1 if '--no-record' in cli else 2) * \
        (2 if '--num-sims' in cli else 1) + 1


def test_launch_file_and_bringup_compose_the_same_nodes(tmp_path, monkeypatch):
    cli = ['train', '--compose', '--num-sims', '2', '--steps', '999', '--run-dir',
           str(tmp_path / 'run')]
    arguments = {'compose': 'true', 'num_sims': '2', 'train_steps': '999',
                 'run_dir': str(tmp_path / 'run')}
    from_bringup, from_launch = bringup_nodes(monkeypatch, cli), launch_nodes(arguments)
    assert from_launch == from_bringup
    *recorders, (exe, _, composed) = from_launch
    assert [r[0] for r in recorders] == ['episode_recorder'] * 2 and exe == 'muscle_naf_stack'
    assert [(n[0], n[1]) for n in composed['nodes']] == [
        ('muscle_sim_node', '/env_0'), ('muscle_sim_node', '/env_1'), ('naf_agent_node', '/')]
    assert composed['nodes'][2][2]['train_steps'] == 999


def test_launch_and_bringup_default_to_the_same_run_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (_, _, agent_b), = [n for n in bringup_nodes(monkeypatch, ['train', '--no-record'])
                        if n[0] == 'naf_agent_node']
    (_, _, agent_l), = [n for n in launch_nodes({'record': 'false'}) if n[0] == 'naf_agent_node']
    pattern = re.escape(str(tmp_path.resolve() / 'runs')) + r'/train_point2d_6_\d{8}_\d{6}'
    assert re.fullmatch(pattern, agent_b['run_dir']) and re.fullmatch(pattern, agent_l['run_dir'])
    for run in (agent_b['run_dir'], agent_l['run_dir']):
        assert (pathlib.Path(run) / 'logs' / 'ros').is_dir()
