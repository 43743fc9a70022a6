"""muscle_naf_bringup: start the stack's nodes as separate processes (ros2 launch stand-in;
the processes and their parameters are muscle_naf.stack's, which launch/train.launch.py uses too).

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
import dataclasses
import json
import os
import pathlib
import signal
import subprocess
import sys
import threading
import time

from muscle_naf import stack
from muscle_naf.isolation import claim_domain_id
from muscle_naf.stack import STOP_GRACE_S, StackOptions

DEFAULTS = StackOptions()


def executable(name: str) -> str:
    """Resolve an executable the way `ros2 run muscle_naf <name>` does."""
    from ament_index_python.packages import get_package_prefix
    return str(pathlib.Path(get_package_prefix('muscle_naf'), 'lib', 'muscle_naf', name))


class BringupError(Exception):
    """A problem found before any node started (one line; exit code 2)."""


def load_sim_env(env: str, **overrides):
    """The layout, or the skeleton model (stack.skeleton_source), that muscle_sim_node loads
    for its `env` parameter; raises LayoutError / ModelError (one line naming file and field)."""
    from muscle_sim_node.layout import load_layout
    model = stack.skeleton_source(env)
    if model is not None:
        from muscle_sim_node.skeleton.model import load_model
        return load_model(model, **overrides)
    return load_layout(env, **overrides)


def check_sim_source(env: str):
    """The simulators' layout (or skeleton model) for --env (what muscle_sim_node will load),
    checked."""
    from muscle_sim_node.layout import LayoutError
    from muscle_sim_node.skeleton.model import ModelError
    params, extra = stack.sim_source(env)
    if params:
        if not pathlib.Path(params).is_file():
            raise BringupError(f'{params}: no such file (a layout or a sim params file)')
        return params, check_sim_params(pathlib.Path(params))
    from muscle_sim_node.skeleton import TRACK_ENV_IDS
    if extra['env'] in TRACK_ENV_IDS:
        raise BringupError(f"{extra['env']}: a skeleton's tracking task runs in-process only "
                           f"(python -m naf_agent_node.train --env {extra['env']}); the simulator "
                           f"node has none")
    try:
        return '', load_sim_env(stack.tracking_source(extra['env'])[1])
    except (LayoutError, ModelError) as err:
        raise BringupError(str(err)) from None
    except (TypeError, ValueError) as err:
        raise BringupError(f'env {env!r}: {err}') from None


SIM_OVERRIDES = ('control_period', 'max_episode_steps', 'success_threshold')


def check_sim_params(path: pathlib.Path):
    """The sim params file parses and its layout loads (what muscle_sim_node will do)."""
    import yaml
    from muscle_sim_node.layout import LayoutError
    from muscle_sim_node.skeleton.model import ModelError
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
        return load_sim_env(env, **overrides)
    except (LayoutError, ModelError) as err:
        raise BringupError(f'{path}: {err}') from None
    except (TypeError, ValueError) as err:
        raise BringupError(f'{path}: layout {env!r}: {err}') from None


def stack_options(args) -> StackOptions:
    """The parsed command line as the stack's options (muscle_naf.stack)."""
    return StackOptions(mode=args.mode, env=args.env, steps=args.steps,
                        eval_episodes=args.eval_episodes, seed=args.seed, num_sims=args.num_sims,
                        record=not args.no_record, record_split=args.record_split,
                        episodes_per_bag=args.episodes_per_bag, checkpoint=args.checkpoint,
                        agent_config=args.agent_config, overrides=list(args.set),
                        run_dir=args.run_dir, compose=args.compose)


def check_args(args):
    """check_options() plus the bringup's own options."""
    if not 0 <= args.domain_id <= 101:
        raise BringupError(f'--domain-id {args.domain_id}: must be in 1..101 (0: a free one)')
    if args.max_restarts < 0:
        raise BringupError(f'--max-restarts {args.max_restarts}: must be >= 0')
    return check_options(stack_options(args))


def check_options(opts: StackOptions):
    """Numbers in range, files present and usable. Returns (sim params, agent config path,
    layout). Raises BringupError before anything is started (also used by the launch file)."""
    def need(cond, text):
        if not cond:
            raise BringupError(text)
    need(opts.steps >= 0, f'--steps {opts.steps}: must be >= 0')
    need(opts.eval_episodes >= 0, f'--eval-episodes {opts.eval_episodes}: must be >= 0')
    need(1 <= opts.num_sims <= 64, f'--num-sims {opts.num_sims}: must be in 1..64')
    need(0 <= opts.seed <= 2**31 - 1 - opts.num_sims, f'--seed {opts.seed}: must be in 0..2^31-65')
    need(opts.episodes_per_bag >= 1, f'--episodes-per-bag {opts.episodes_per_bag}: must be >= 1')
    need(opts.mode == 'train' or opts.checkpoint, f'{opts.mode} needs --checkpoint')
    sim_params, layout = check_sim_source(opts.env)
    agent_config = stack.agent_config_path(opts)
    need(pathlib.Path(agent_config).is_file(), f'agent config not found: {agent_config}')
    from naf_agent_node.config import ConfigError, load_agent_config
    try:
        load_agent_config(agent_config, opts.overrides)
    except ConfigError as err:
        raise BringupError(str(err)) from None
    if opts.checkpoint:
        from naf_agent_node.checkpoints import CheckpointError, load_with_fallback, read_checkpoint
        try:
            st, used, _ = load_with_fallback(
                opts.checkpoint, fallback=opts.mode == 'train', load=read_checkpoint,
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
    ap.add_argument('mode', choices=stack.MODES)
    ap.add_argument('--env', default=DEFAULTS.env, help='environment id (<layout>_track: trajectory tracking), layout YAML path or name, skeleton model name (arm2d_6) or YAML path, or a sim params file')
    ap.add_argument('--steps', type=int, default=DEFAULTS.steps, help='train: environment steps')
    ap.add_argument('--eval-episodes', type=int, default=DEFAULTS.eval_episodes)
    ap.add_argument('--seed', type=int, default=DEFAULTS.seed)
    ap.add_argument('--num-sims', type=int, default=DEFAULTS.num_sims,
                    help='simulator nodes (namespaces env_0..env_k-1) feeding one agent')
    ap.add_argument('--checkpoint', default='', help='evaluate/act: checkpoint; train: resume')
    ap.add_argument('--agent-config', default='', help='agent YAML (default config/agent.yaml; config/agent_track.yaml for a tracking env)')
    ap.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                    help='agent config override (repeatable)')
    ap.add_argument('--run-dir', default='', help='run folder (default runs/<mode>_<env>_<time>)')
    ap.add_argument('--no-record', action='store_true', help='do not start episode_recorder')
    ap.add_argument('--compose', action='store_true',
                    help='run the simulators and the agent in one process (muscle_naf_stack): '
                         'faster on few cores; a simulator that dies then takes the agent along '
                         '(restarted together)')
    ap.add_argument('--record-split', choices=stack.RECORD_SPLITS, default=DEFAULTS.record_split,
                    help=f'recorder bag split (default: {DEFAULTS.record_split}, see '
                         '--episodes-per-bag)')
    ap.add_argument('--episodes-per-bag', type=int, default=DEFAULTS.episodes_per_bag,
                    help='episodes per bag with --record-split episodes '
                         f'(default {DEFAULTS.episodes_per_bag})')
    ap.add_argument('--domain-id', type=int, default=0, help='ROS_DOMAIN_ID (default: a free one)')
    ap.add_argument('--network', action='store_true',
                    help='keep the environment\'s ROS_DOMAIN_ID / discovery range (multi-machine)')
    ap.add_argument('--quiet', action='store_true', help='do not echo the agent\'s log')
    ap.add_argument('--max-restarts', type=int, default=stack.MAX_RESTARTS,
                    help='restarts of a simulator, recorder or agent that died, each '
                         f'(default {stack.MAX_RESTARTS})')
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    opts = stack_options(args)
    try:
        check_args(args)
        run_dir = stack.run_folder(opts)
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
    env = dict(os.environ, **stack.node_env(run_dir))
    print(f'muscle_naf_bringup: {args.mode} {stack.env_name(args.env)}, ROS_DOMAIN_ID={domain}'
          f"{'' if args.network else ' (loopback only)'}, run folder {run_dir}")

    def start(spec, append=False):
        return Process(spec.label, [executable(spec.executable), *spec.arguments()], env,
                       run_dir / 'logs', echo=spec.label == 'agent' and not args.quiet,
                       append=append)

    procs: list[Process] = []
    try:
        *others, agent_spec = stack.node_specs(opts, run_dir)
        for spec in others:
            procs.append(start(spec))
        agent = start(agent_spec)
        procs.append(agent)
        restarts: dict[str, int] = {}
        while True:
            code = agent.proc.poll()
            if code is not None:
                # 0: done; 2: configuration refused (a restart would not help).
                if code in (0, 2) or restarts.get('agent', 0) >= args.max_restarts:
                    break
                restarts['agent'] = restarts.get('agent', 0) + 1
                resume = agent_spec
                latest = run_dir / 'checkpoint_latest.pt'
                if args.mode == 'train' and (latest.is_file() or
                                             (run_dir / 'checkpoint_previous.pt').is_file()):
                    # falls back to the previous one
                    resume = agent_spec.with_agent_parameters(checkpoint=str(latest))
                print(f'muscle_naf_bringup: agent exited with code {code}; restarting it '
                      f'({restarts["agent"]}/{args.max_restarts})'
                      + (f', resuming from {latest}' if resume is not agent_spec else ''),
                      flush=True)
                agent.thread.join(timeout=2)
                agent.log.close()
                old_agent = agent
                agent = start(resume, append=True)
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
        if stats.get('metric') == 'tracking':   # the error at every step of every episode
            print(f"muscle_naf_bringup: evaluation over {stats['n']} tracking episodes "
                  f"({stats['steps']} steps): RMSE {stats['rmse'] * 1000:.2f} mm, max "
                  f"{stats['max'] * 1000:.2f} mm")
        else:
            print(f"muscle_naf_bringup: evaluation over {stats['n']} episodes: "
                  f"RMSE {stats['rmse'] * 1000:.2f} mm, success rate "
                  f"{stats['success_rate'] * 100:.1f} %")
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
