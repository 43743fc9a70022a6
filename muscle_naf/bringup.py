"""muscle_naf_bringup: start the stack's nodes as separate processes (ros2 launch stand-in).

    muscle_naf_bringup train --env point2d_6 --steps 60000
    muscle_naf_bringup evaluate --env point2d_6 --checkpoint runs/x/checkpoint_final.pt
    muscle_naf_bringup act --env point2d_6 --checkpoint ...   (drive until Ctrl-C)

Each run gets a folder (checkpoints, CSV, logs, bags, plots). Traffic is isolated by default:
a ROS_DOMAIN_ID of its own and ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (--network opts out).
Ctrl-C (or SIGTERM) stops every node cleanly: the agent saves a checkpoint, bags are closed.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import signal
import subprocess
import sys
import threading
import time

from muscle_naf.isolation import claim_domain_id

STOP_GRACE_S = 15.0


def share_dir() -> pathlib.Path:
    from ament_index_python.packages import get_package_share_directory
    return pathlib.Path(get_package_share_directory('muscle_naf'))


def executable(name: str) -> str:
    """Resolve an executable the way `ros2 run muscle_naf <name>` does."""
    from ament_index_python.packages import get_package_prefix
    return str(pathlib.Path(get_package_prefix('muscle_naf'), 'lib', 'muscle_naf', name))


def params_file(env: str) -> pathlib.Path:
    """The sim node's params file for an environment id, or a path given directly."""
    path = pathlib.Path(env if env.endswith('.yaml') else share_dir() / 'config' / f'{env}.yaml')
    if not path.is_file():
        known = sorted(p.stem for p in (share_dir() / 'config').glob('point*.yaml'))
        raise SystemExit(f'muscle_naf_bringup: no params file for env {env!r} ({path}); '
                         f'known: {", ".join(known)}')
    return path


class Process:
    """A child node; its output goes to <run>/logs/<name>.log and, if echo, to our stdout."""

    def __init__(self, name, argv, env, log_dir: pathlib.Path, echo=False):
        self.name = name
        self.log = open(log_dir / f'{name}.log', 'w')
        self.proc = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, bufsize=1,
                                     start_new_session=True)  # Ctrl-C reaches us only: we stop the agent first
        self.lines: list[str] = []
        self.thread = threading.Thread(target=self._pump, args=(echo,), daemon=True)
        self.thread.start()

    def _pump(self, echo):
        for line in self.proc.stdout:
            self.log.write(line)
            self.log.flush()
            self.lines.append(line)
            if echo:
                sys.stdout.write(f'[{self.name}] {line}')
                sys.stdout.flush()

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            print(f'muscle_naf_bringup: {self.name} did not stop in {STOP_GRACE_S} s; killing it')
            self.proc.kill()
            self.proc.wait()
        self.thread.join(timeout=2)
        self.log.close()
        return self.proc.returncode


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog='muscle_naf_bringup', description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('mode', choices=['train', 'evaluate', 'act'])
    ap.add_argument('--env', default='point2d_6', help='environment id or sim params file')
    ap.add_argument('--steps', type=int, default=60000, help='train: environment steps')
    ap.add_argument('--eval-episodes', type=int, default=500)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--num-sims', type=int, default=1,
                    help='simulator nodes (namespaces env_0..env_k-1) feeding one agent')
    ap.add_argument('--checkpoint', default='', help='evaluate/act: checkpoint; train: resume')
    ap.add_argument('--agent-config', default='', help='agent YAML (default config/agent.yaml)')
    ap.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                    help='agent config override (repeatable)')
    ap.add_argument('--run-dir', default='', help='run folder (default runs/<mode>_<env>_<time>)')
    ap.add_argument('--no-record', action='store_true', help='do not start episode_recorder')
    ap.add_argument('--domain-id', type=int, default=0, help='ROS_DOMAIN_ID (default: a free one)')
    ap.add_argument('--network', action='store_true',
                    help='keep the environment\'s ROS_DOMAIN_ID / discovery range (multi-machine)')
    ap.add_argument('--quiet', action='store_true', help='do not echo the agent\'s log')
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.mode != 'train' and not args.checkpoint:
        print(f'muscle_naf_bringup: {args.mode} needs --checkpoint', file=sys.stderr)
        return 2
    if args.checkpoint and not pathlib.Path(args.checkpoint).is_file():
        print(f'muscle_naf_bringup: checkpoint not found: {args.checkpoint}', file=sys.stderr)
        return 2
    sim_params = params_file(args.env)
    agent_config = args.agent_config or str(share_dir() / 'config' / 'agent.yaml')
    if not pathlib.Path(agent_config).is_file():
        print(f'muscle_naf_bringup: agent config not found: {agent_config}', file=sys.stderr)
        return 2
    env_name = pathlib.Path(args.env).stem
    stamp = datetime.datetime.now().strftime('%Y%m%d_%H%M%S')
    run_dir = pathlib.Path(args.run_dir or f'runs/{args.mode}_{env_name}_{stamp}').resolve()
    (run_dir / 'logs').mkdir(parents=True, exist_ok=True)

    if not args.network:
        domain = claim_domain_id(args.domain_id or None)
    else:
        domain = int(os.environ.get('ROS_DOMAIN_ID', '0'))
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    print(f'muscle_naf_bringup: {args.mode} {env_name}, ROS_DOMAIN_ID={domain}'
          f"{'' if args.network else ' (loopback only)'}, run folder {run_dir}")

    namespaces = [f'env_{i}' for i in range(args.num_sims)] if args.num_sims > 1 else ['']
    procs: list[Process] = []
    try:
        if not args.no_record:  # one recorder per namespace, first: it misses nothing
            for i, ns in enumerate(namespaces):
                rec = ['--ros-args', '-p', f'output_dir:={run_dir / "bags" / (ns or "env")}',
                       '-p', f'run_name:={run_dir.name}']
                if ns:
                    rec += ['-r', f'__ns:=/{ns}']
                procs.append(Process(f'recorder{i}', [executable('episode_recorder'), *rec], env,
                                     run_dir / 'logs'))
        for i, ns in enumerate(namespaces):
            ros = ['--ros-args', '--params-file', str(sim_params), '-p', f'seed:={args.seed + i}',
                   '-p', 'mode:=lockstep']
            if ns:
                ros += ['-r', f'__ns:=/{ns}']
            procs.append(Process(f'sim{i}', [executable('muscle_sim_node'), *ros], env,
                                 run_dir / 'logs'))
        agent_ros = ['--ros-args', '-p', f'mode:={args.mode}', '-p', f'config:={agent_config}',
                     '-p', f'run_dir:={run_dir}', '-p', f'seed:={args.seed}',
                     '-p', f'train_steps:={args.steps}',
                     '-p', f'eval_episodes:={args.eval_episodes}',
                     '-p', 'env_namespaces:=' + json.dumps(namespaces)]
        if args.set:
            agent_ros += ['-p', 'overrides:=' + json.dumps(args.set)]
        if args.checkpoint:
            agent_ros += ['-p', f'checkpoint:={pathlib.Path(args.checkpoint).resolve()}']
        agent = Process('agent', [executable('naf_agent_node'), *agent_ros], env,
                        run_dir / 'logs', echo=not args.quiet)
        procs.append(agent)
        while agent.proc.poll() is None:
            for p in procs:
                if p is not agent and p.proc.poll() is not None:
                    raise RuntimeError(f'{p.name} exited with code {p.proc.returncode}; '
                                       f'see {run_dir / "logs" / (p.name + ".log")}')
            time.sleep(0.2)
        code = agent.proc.returncode
    except KeyboardInterrupt:
        print('muscle_naf_bringup: stopping (Ctrl-C)')
        code = 130
    except RuntimeError as err:
        print(f'muscle_naf_bringup: {err}', file=sys.stderr)
        code = 1
    finally:
        for p in reversed(procs):  # agent first: it checkpoints while the sims still run
            p.stop()
    result = run_dir / 'evaluation.json'
    if result.is_file():
        stats = json.loads(result.read_text())
        print(f"muscle_naf_bringup: evaluation over {stats['n']} episodes: "
              f"RMSE {stats['rmse'] * 1000:.2f} mm, success rate {stats['success_rate'] * 100:.1f} %")
    print(f'muscle_naf_bringup: run folder {run_dir}')
    return code


def entry():
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    sys.exit(main())


if __name__ == '__main__':
    entry()
