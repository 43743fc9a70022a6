"""muscle_naf_stack: the stack's simulators and agent in one process, spun by one executor.

    muscle_naf_stack --node muscle_sim_node --ros-args -p env:=point2d_6 ... \
                     --node naf_agent_node --ros-args -p train_steps:=10000 ...

Each `--node EXECUTABLE` section creates one node of that executable with the arguments that
follow as its own (`ros2 run muscle_naf EXECUTABLE ARGS` would take the same), so each node
keeps its name, namespace and parameters; the process has no global ROS arguments. The
messages between the nodes still go through DDS; what the process saves is the scheduling:
on two cores the agent's update runs on the C++ kernel's thread (overlap_update) while the
one Python thread steps the simulators, instead of three processes taking turns
(docs/NODES.md, "Throughput"). The simulators here offer no standard simulation interfaces
(those need the classic executor; this process spins the EventsExecutor unless the agent
asks for the classic one). `muscle_naf_bringup --compose` and `train.launch.py
compose:=true` start it. Exits when the agent is finished (0), or 2 with one line for a bad
configuration, like the nodes it runs.
"""
from __future__ import annotations

import sys

MEMBER_EXECUTABLES = ('muscle_sim_node', 'naf_agent_node')
USAGE = ('usage: muscle_naf_stack --node muscle_sim_node [ARGS] ... --node naf_agent_node '
         '[ARGS]  (at most one agent)')


def parse(argv: list) -> list:
    """[(executable, its arguments)] of the `--node` sections; ValueError says what is wrong."""
    if not argv or argv[0] != '--node':
        raise ValueError(USAGE)
    sections = []
    for arg in argv:
        if arg == '--node':
            sections.append(None)
        elif sections[-1] is None:
            if arg not in MEMBER_EXECUTABLES:
                raise ValueError(f"--node {arg}: expected one of {', '.join(MEMBER_EXECUTABLES)}")
            sections[-1] = (arg, [])
        else:
            sections[-1][1].append(arg)
    if any(s is None for s in sections):
        raise ValueError('--node without an executable; ' + USAGE)
    if sum(exe == 'naf_agent_node' for exe, _ in sections) > 1:
        raise ValueError('more than one naf_agent_node; ' + USAGE)
    return sections


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    try:
        sections = parse(argv)
    except ValueError as err:
        print(f'muscle_naf_stack: {err}', flush=True)
        raise SystemExit(2)
    from rclpy.exceptions import ParameterException
    from muscle_naf.agent_node import NafAgentNode
    from muscle_naf.sim_node import MuscleSimNode
    from muscle_sim_node.layout import LayoutError
    from naf_agent_node.checkpoints import CheckpointError
    from naf_agent_node.config import ConfigError
    from rclpy.parameter import Parameter
    # constructor overrides win over the node's own arguments
    options = {'muscle_sim_node': (MuscleSimNode, [Parameter('standard_interfaces', value=False)]),
               'naf_agent_node': (NafAgentNode, [Parameter('overlap_update', value=True)])}
    makers = [lambda exe=exe, args=args: options[exe][0](cli_args=args,
                                                         parameter_overrides=options[exe][1])
              for exe, args in sections]

    def agents(nodes):
        return [n for n in nodes if isinstance(n, NafAgentNode)]

    def executor_kind(nodes):
        return next((a.executor_kind for a in agents(nodes)), 'events')

    from muscle_naf.ros_common import run_nodes
    run_nodes(makers, 'muscle_naf_stack', lambda nodes: any(a.finished for a in agents(nodes)),
              (LayoutError, ConfigError, CheckpointError, ValueError, ParameterException),
              executor_kind, args=sys.argv[:1])


if __name__ == '__main__':
    main()
