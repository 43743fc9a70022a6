"""muscle_naf_bringup: start the stack's nodes as separate processes (ros2 launch stand-in).

    muscle_naf_bringup train --env point2d_6 --steps 60000
    muscle_naf_bringup evaluate --env point2d_6 --checkpoint runs/x/checkpoint_final.pt
    muscle_naf_bringup act --env point2d_6 --checkpoint ...   (drive until Ctrl-C)

Each run gets a folder (checkpoints, CSV, logs, bags, plots). Traffic is isolated by default:
a ROS_DOMAIN_ID of its own and ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (--network opts out).
Ctrl-C (or SIGTERM) stops every node cleanly: the agent saves a checkpoint, bags are closed.

Everything is validated before any node starts (environment and its layout, agent config
with the --set overrides, checkpoint, numbers): a problem gives one line
`muscle_naf_bringup: error: ...` and exit code 2. A simulator or recorder that dies is
restarted (--max-restarts times each); the agent notices the simulator's absence, discards
the partial episode and goes on. An agent that dies (not exit 0 or 2) is restarted too, in
train mode resuming from <run>/checkpoint_latest.pt (or checkpoint_previous.pt). Files are written only under the run folder (ROS logs in
<run>/logs/ros); the exception is the domain-id lock in /tmp/muscle_naf_ros_domains/.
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


class BringupError(Exception):
    """A problem found before any node started (one line; exit code 2)."""


def params_file(env: str) -> pathlib.Path:
    """The sim node's params file for an environment id, or a path given directly."""
    path = pathlib.Path(env if env.endswith('.yaml') else share_dir() / 'config' / f'{env}.yaml')
    if not path.is_file():
        known = sorted(p.stem for p in (share_dir() / 'config').glob('point*.yaml'))
        raise BringupError(f'no params file for env {env!r} ({path}); known: {", ".join(known)}')
    return path


SIM_OVERRIDES = ('control_period', 'max_episode_steps', 'success_threshold')


def check_sim_params(path: pathlib.Path):
    """The sim params file parses and its layout loads (what muscle_sim_node will do)."""
    import yaml
    from muscle_sim_node.layout import LayoutError, load_layout
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as err:
        raise BringupError(f'{path}: not a readable params file ({type(err).__name__})') from None
    params = {}
    if isinstance(data, dict):
        for section in data.values():
            if isinstance(section, dict) and isinstance(section.get('ros__parameters'), dict):
                params.update(section['ros__parameters'])
    if not params:
        raise BringupError(f'{path}: no ros__parameters section (a muscle_sim_node params file?)')
    env = params.get('env', 'point2d_6')
    if not isinstance(env, str):
        raise BringupError(f'{path}: env must be a string, got {env!r}')
    overrides = {}
    for key in SIM_OVERRIDES:
        value = params.get(key, 0)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0:
            raise BringupError(f'{path}: {key} must be a number >= 0, got {value!r}')
        if value > 0:
            overrides[key] = value
    try:
        return load_layout(env, **overrides)
    except LayoutError as err:
        raise BringupError(f'{path}: {err}') from None
    except (TypeError, ValueError) as err:
        raise BringupError(f'{path}: layout {env!r}: {err}') from None


def check_args(args):
    """Numbers in range, files present and usable. Returns (sim params, agent config path,
    layout). Raises BringupError before anything is started."""
    def need(cond, text):
        if not cond:
            raise BringupError(text)
    need(args.steps >= 0, f'--steps {args.steps}: must be >= 0')
    need(args.eval_episodes >= 0, f'--eval-episodes {args.eval_episodes}: must be >= 0')
    need(1 <= args.num_sims <= 64, f'--num-sims {args.num_sims}: must be in 1..64')
    need(0 <= args.seed <= 2**31 - 1 - args.num_sims, f'--seed {args.seed}: must be in 0..2^31-65')
    need(0 <= args.domain_id <= 101, f'--domain-id {args.domain_id}: must be in 1..101 (0: a free one)')
    need(args.max_restarts >= 0, f'--max-restarts {args.max_restarts}: must be >= 0')
    need(args.episodes_per_bag >= 1, f'--episodes-per-bag {args.episodes_per_bag}: must be >= 1')
    need(args.mode == 'train' or args.checkpoint, f'{args.mode} needs --checkpoint')
    sim_params = params_file(args.env)
    layout = check_sim_params(sim_params)
    agent_config = args.agent_config or str(share_dir() / 'config' / 'agent.yaml')
    need(pathlib.Path(agent_config).is_file(), f'agent config not found: {agent_config}')
    from naf_agent_node.config import ConfigError, load_agent_config
    try:
        load_agent_config(agent_config, args.set)
    except ConfigError as err:
        raise BringupError(str(err)) from None
    if args.checkpoint:
        from naf_agent_node.checkpoints import CheckpointError, load_with_fallback, read_checkpoint
        try:
            st, used, _ = load_with_fallback(
                args.checkpoint, fallback=args.mode == 'train', load=read_checkpoint,
                warn=lambda text: print(f'muscle_naf_bringup: warning: {text}'))
        except CheckpointError as err:
            raise BringupError(str(err)) from None
        need(int(st['act_dim']) == layout.num_muscles,
             f'{used}: checkpoint is for {st["act_dim"]} muscles, env {layout.name!r} has '
             f'{layout.num_muscles}')
    return sim_params, agent_config, layout


def _parent_death_signal():
    """preexec_fn: the child gets SIGINT if the bringup dies (even by SIGKILL), so no node
    outlives it (the agent still saves its checkpoint). Linux prctl(PR_SET_PDEATHSIG)."""
    try:
        import ctypes
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None

    def set_signal():
        prctl(1, int(signal.SIGINT), 0, 0, 0)  # PR_SET_PDEATHSIG
    return set_signal


_PDEATHSIG = _parent_death_signal()


class Process:
    """A child node; its output goes to <run>/logs/<name>.log and, if echo, to our stdout."""

    def __init__(self, name, argv, env, log_dir: pathlib.Path, echo=False, append=False):
        self.name, self.argv, self.env, self.log_dir, self.echo = name, argv, env, log_dir, echo
        self.log = open(log_dir / f'{name}.log', 'a' if append else 'w')
        self.proc = subprocess.Popen(argv, env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, bufsize=1,
                                     start_new_session=True,  # Ctrl-C reaches us only: we stop the agent first
                                     preexec_fn=_PDEATHSIG)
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
    # A trained agent ends an episode every 1-5 steps (~100 episodes/s): a bag per episode
    # is more files than the recorder can open and close, so runs group episodes by default.
    ap.add_argument('--record-split', choices=['episode', 'episodes', 'run'], default='episodes',
                    help='recorder bag split (default: episodes, see --episodes-per-bag)')
    ap.add_argument('--episodes-per-bag', type=int, default=200,
                    help='episodes per bag with --record-split episodes (default 200)')
    ap.add_argument('--domain-id', type=int, default=0, help='ROS_DOMAIN_ID (default: a free one)')
    ap.add_argument('--network', action='store_true',
                    help='keep the environment\'s ROS_DOMAIN_ID / discovery range (multi-machine)')
    ap.add_argument('--quiet', action='store_true', help='do not echo the agent\'s log')
    ap.add_argument('--max-restarts', type=int, default=5,
                    help='restarts of a simulator, recorder or agent that died, each (default 5)')
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        sim_params, agent_config, _ = check_args(args)
        env_name = pathlib.Path(args.env).stem
        stamp = datetime.datetime.now().strftime('%Y%m%d_%H%M%S')
        run_dir = pathlib.Path(args.run_dir or f'runs/{args.mode}_{env_name}_{stamp}').resolve()
        try:
            (run_dir / 'logs' / 'ros').mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise BringupError(f'cannot create the run folder {run_dir}: {err.strerror}') from None
    except BringupError as err:
        print(f'muscle_naf_bringup: error: {err}', file=sys.stderr)
        return 2

    if not args.network:
        domain = claim_domain_id(args.domain_id or None)
    else:
        domain = int(os.environ.get('ROS_DOMAIN_ID', '0'))
    # rcl's file logging goes to the run folder, not ~/.ros/log.
    env = dict(os.environ, PYTHONUNBUFFERED='1', ROS_LOG_DIR=str(run_dir / 'logs' / 'ros'))
    print(f'muscle_naf_bringup: {args.mode} {env_name}, ROS_DOMAIN_ID={domain}'
          f"{'' if args.network else ' (loopback only)'}, run folder {run_dir}")

    namespaces = [f'env_{i}' for i in range(args.num_sims)] if args.num_sims > 1 else ['']
    procs: list[Process] = []
    try:
        if not args.no_record:  # one recorder per namespace, first: it misses nothing
            for i, ns in enumerate(namespaces):
                rec = ['--ros-args', '-p', f'output_dir:={run_dir / "bags" / (ns or "env")}',
                       '-p', f'run_name:={run_dir.name}', '-p', f'split:={args.record_split}',
                       '-p', f'episodes_per_bag:={args.episodes_per_bag}']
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
                     '-p', 'env_namespaces:=' + json.dumps(namespaces),
                     '-p', f'excitation_subscribers:={1 if args.no_record else 2}']
        if args.set:
            agent_ros += ['-p', 'overrides:=' + json.dumps(args.set)]
        first_checkpoint = ['-p', f'checkpoint:={pathlib.Path(args.checkpoint).resolve()}'] \
            if args.checkpoint else []
        agent = Process('agent', [executable('naf_agent_node'), *agent_ros, *first_checkpoint],
                        env, run_dir / 'logs', echo=not args.quiet)
        procs.append(agent)
        restarts: dict[str, int] = {}
        while True:
            code = agent.proc.poll()
            if code is not None:
                # 0: done; 2: configuration refused (a restart would not help).
                if code in (0, 2) or restarts.get('agent', 0) >= args.max_restarts:
                    break
                restarts['agent'] = restarts.get('agent', 0) + 1
                resume = first_checkpoint
                latest = run_dir / 'checkpoint_latest.pt'
                if args.mode == 'train' and (latest.is_file() or
                                             (run_dir / 'checkpoint_previous.pt').is_file()):
                    resume = ['-p', f'checkpoint:={latest}']  # falls back to the previous one
                print(f'muscle_naf_bringup: agent exited with code {code}; restarting it '
                      f'({restarts["agent"]}/{args.max_restarts})'
                      + (f', resuming from {latest}' if resume and resume != first_checkpoint
                         else ''), flush=True)
                agent.thread.join(timeout=2)
                agent.log.close()
                old_agent = agent
                agent = Process('agent', [executable('naf_agent_node'), *agent_ros, *resume], env,
                                run_dir / 'logs', echo=not args.quiet, append=True)
                procs[procs.index(old_agent)] = agent
                continue
            for k, p in enumerate(procs):
                if p is agent or p.proc.poll() is None:
                    continue
                log = run_dir / 'logs' / (p.name + '.log')
                if restarts.get(p.name, 0) >= args.max_restarts:
                    raise RuntimeError(f'{p.name} exited with code {p.proc.returncode} '
                                       f'({restarts.get(p.name, 0)} restarts already); see {log}')
                restarts[p.name] = restarts.get(p.name, 0) + 1
                print(f'muscle_naf_bringup: {p.name} exited with code {p.proc.returncode}; '
                      f'restarting it ({restarts[p.name]}/{args.max_restarts}), see {log}',
                      flush=True)
                p.thread.join(timeout=2)
                p.log.close()
                procs[k] = Process(p.name, p.argv, p.env, p.log_dir, p.echo, append=True)
            time.sleep(0.2)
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
    # Ctrl-C / SIGINT always stops the run cleanly, also when the bringup was started from a
    # non-interactive shell's background job (which starts programs with SIGINT ignored, and
    # Python then keeps it ignored): what the tests and users expect of a launcher.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    sys.exit(main())


if __name__ == '__main__':
    entry()
