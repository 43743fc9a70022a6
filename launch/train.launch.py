"""The stack of `muscle_naf_bringup`, for `ros2 launch`: the same processes, parameters and
run folder (muscle_naf.stack), validated by the same checks before any node starts.

    ros2 launch muscle_naf train.launch.py env:=point2d_6 steps:=60000
    ros2 launch muscle_naf train.launch.py mode:=evaluate checkpoint:=runs/<run>/checkpoint_final.pt
    ros2 launch muscle_naf train.launch.py -s        (every argument, with its default)

When the agent exits 0 (training and evaluation done, or evaluate mode done) the launch stops
the simulators and recorders and exits 0; an agent exiting with another code (2: bad
configuration) makes `ros2 launch` exit 1, as does a configuration refused before start-up.
Ctrl-C stops every node; the agent saves <run_dir>/checkpoint_latest.pt (train mode).
A simulator or recorder that dies is restarted (at most stack.MAX_RESTARTS times); the agent
is not. Unlike the bringup, the launch uses the shell's ROS_DOMAIN_ID and the nodes' console
output goes to ros2 launch's log folder; their rcl logs go to <run_dir>/logs/ros.
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, OpaqueFunction, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from muscle_naf import stack
from muscle_naf.bringup import BringupError, check_options

_D = stack.StackOptions()
ARGUMENTS = {  # launch argument: (default, description); `set` fills StackOptions.overrides
    'mode': (_D.mode, 'agent mode: train, evaluate or act'),
    'env': (_D.env, 'environment id (<layout>_track: trajectory tracking), layout YAML path '
                    'or name, skeleton model name (arm2d_6) or YAML path, or sim params file'),
    'steps': (str(_D.steps), 'train: environment steps'),
    'train_steps': ('', 'alias of steps (wins when given)'),
    'eval_episodes': (str(_D.eval_episodes), 'evaluation episodes (after training)'),
    'seed': (str(_D.seed), "the agent's seed; simulator i gets seed + i"),
    'num_sims': (str(_D.num_sims), 'simulators (namespaces env_0..env_k-1) feeding one agent'),
    'record': (str(_D.record).lower(), 'start one episode_recorder per simulator'),
    'record_split': (_D.record_split, 'recorder bag split: episode, episodes or run'),
    'episodes_per_bag': (str(_D.episodes_per_bag), 'episodes per bag with record_split episodes'),
    'checkpoint': (_D.checkpoint, 'evaluate/act: checkpoint; train: resume'),
    'agent_config': (_D.agent_config, 'agent YAML (default: the installed config/agent.yaml; '
                     'config/agent_track.yaml for a tracking env)'),
    'set': ('', 'agent config overrides, whitespace-separated key=value items'),
    'run_dir': (_D.run_dir, 'run folder (default runs/<mode>_<env>_<time>)'),
    'compose': (str(_D.compose).lower(), 'simulators and agent in one process (muscle_naf_stack)'),
}


def agent_exited(event, context):
    if event.returncode != 0:  # an exception in the launch loop: ros2 launch exits 1
        raise RuntimeError(f'naf_agent_node exited with code {event.returncode}')
    return EmitEvent(event=Shutdown(reason='naf_agent_node finished'))


def stack_nodes(context):
    """The stack's Node actions for the launch arguments (an OpaqueFunction: their values are
    known only once the launch runs)."""
    values = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
    values['steps'] = values.pop('train_steps') or values['steps']
    values['overrides'] = values.pop('set')
    try:
        opts = stack.options_from_strings(values)
        check_options(opts)
        run = stack.run_folder(opts)
        (run / 'logs' / 'ros').mkdir(parents=True, exist_ok=True)
    except (ValueError, BringupError, OSError) as err:
        raise RuntimeError(f'train.launch.py: {err}') from None
    nodes = []
    for spec in stack.node_specs(opts, run):
        agent = spec.label == 'agent'
        # the bringup's argv: no temporary files; a composed process gets its nodes' sections
        where = {'arguments': spec.arguments()} if spec.members else {
            'namespace': spec.namespace, 'ros_arguments': spec.parameter_args()}
        nodes.append(Node(
            package='muscle_naf', executable=spec.executable, **where,
            additional_env=stack.node_env(run), output='both' if agent else 'log',
            sigterm_timeout=str(stack.STOP_GRACE_S), respawn=not agent,
            respawn_max_retries=stack.MAX_RESTARTS, respawn_delay=1.0))
    return nodes + [RegisterEventHandler(OnProcessExit(target_action=nodes[-1],
                                                       on_exit=agent_exited))]


def generate_launch_description():
    return LaunchDescription(
        [DeclareLaunchArgument(name, default_value=default, description=text)
         for name, (default, text) in ARGUMENTS.items()] + [OpaqueFunction(function=stack_nodes)])
