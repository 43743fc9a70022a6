"""Benchmark against the paper's table (Abdi et al.: RMSE 1.8/1.5/1.7/2.4 mm after ~100k steps).

    # one run = one algorithm on one env, results as JSON in runs/bench_results/
    .venv/bin/python bench/bench_naf_paper.py --algo naf --env point2d_6 --steps 100000
    .venv/bin/python bench/bench_naf_paper.py --algo sac --env point2d_6 --steps 20000
    .venv/bin/python bench/bench_naf_paper.py --algo td3 --env point2d_6 --steps 20000
    .venv/bin/python bench/bench_naf_paper.py --algo sac_her --env point2d_6 --steps 20000
    .venv/bin/python bench/bench_naf_paper.py --algo static --env point2d_6
    .venv/bin/python bench/bench_naf_paper.py --algo random --env point2d_6
    # the table of everything in runs/bench_results/
    .venv/bin/python bench/bench_naf_paper.py --report

NAF uses config/agent.yaml (one hyper-parameter set for all envs; ``--set`` to deviate, which
is then recorded). SAC/TD3 are Stable-Baselines3 defaults (MlpPolicy, one gradient step per
env step; SB3 is a pinned test dependency in requirements.txt); sac_her/td3_her add SB3's
HerReplayBuffer on muscle_sim_node.goal_env.MuscleGoalEnv (run_sb3_her). Every
``--eval-every`` steps a quick evaluation (``--quick-episodes``, noise off, the env's own d_thres) gives the RMSE curve
and "env steps to reach the paper's figure"; the final evaluation uses ``--eval-episodes``
(500) episodes with the same seeds for every algorithm. Distances are reported in mm.

--env takes what naf_agent_node.train takes (envutil.make_env): an env id, a layout YAML path or
a layout name on $MUSCLE_NAF_LAYOUT_PATH (a muscle layout env: distances are in metres). A bad
env, or an SB3 algorithm without Stable-Baselines3 installed: one line on stderr, exit code 2.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

PAPER_RMSE_MM = {'point2d_6': 1.8, 'point2d_14': 1.5, 'point2d_24': 1.7, 'point3d_8': 2.4}
RESULTS = ROOT / 'runs' / 'bench_results'   # gitignored; the numbers are in docs/RESULTS.md
EVAL_SEED = 10_000


def _eval(env, policy, episodes):
    from naf_agent_node.evaluation import run_episodes
    from naf_agent_node.envutil import get_success_threshold
    t = time.perf_counter()
    res = run_episodes(env, policy, episodes, seed=EVAL_SEED)
    s = res.summary(get_success_threshold(env))
    out = {k: (v * 1000 if k in ('rmse', 'mean', 'median', 'p95', 'max') else v)
           for k, v in s.items()}
    out['eval_wall_s'] = time.perf_counter() - t
    return out


def _learn_and_evaluate(args, model, eval_env, policy) -> dict:
    """model.learn(args.steps) with a quick evaluation of `policy` every args.eval_every steps
    (its time left out of the training wall), then the final one: the SB3 rows' common part."""
    import stable_baselines3 as sb3
    from stable_baselines3.common.callbacks import BaseCallback
    curve = []
    state = {'train_wall': 0.0, 't0': None}

    class Cb(BaseCallback):
        def _on_step(self):
            if self.num_timesteps % args.eval_every == 0 and self.num_timesteps < args.steps:
                state['train_wall'] += time.perf_counter() - state['t0']
                q = _eval(eval_env, policy, args.quick_episodes)
                curve.append({'steps': self.num_timesteps, 'train_wall_s': state['train_wall'],
                              'rmse_mm': q['rmse'], 'success_rate': q['success_rate']})
                print(json.dumps(curve[-1]), flush=True)
                state['t0'] = time.perf_counter()
            return True

    state['t0'] = time.perf_counter()
    model.learn(total_timesteps=args.steps, callback=Cb())
    state['train_wall'] += time.perf_counter() - state['t0']
    final = _eval(eval_env, policy, args.eval_episodes)
    curve.append({'steps': args.steps, 'train_wall_s': state['train_wall'],
                  'rmse_mm': final['rmse'], 'success_rate': final['success_rate']})
    return {'sb3_version': sb3.__version__, 'curve': curve, 'final': final,
            'train_wall_s': state['train_wall'],
            'train_steps_per_s': args.steps / max(state['train_wall'], 1e-9)}


def run_naf(args, env, eval_env):
    import torch
    from naf_agent_node.agent import NAFAgent
    from naf_agent_node.config import load_agent_config
    from naf_agent_node.envutil import make_agent_env, make_curriculum_env
    from naf_agent_node.evaluation import agent_policy
    from naf_agent_node.train import Trainer
    cfg = load_agent_config(args.config, args.set)
    torch.set_num_threads(cfg.num_threads)
    if cfg.curriculum or cfg.out_of_domain_share:   # the trainer's training env (train.py)
        env.close()
        env = make_curriculum_env(args.env, cfg) if cfg.curriculum else \
            make_agent_env(args.env, cfg, training=True)
    agent = NAFAgent.for_env(eval_env, cfg, seed=args.seed)
    run_dir = pathlib.Path(args.run_dir) if args.run_dir else None
    if run_dir:
        run_dir.mkdir(parents=True, exist_ok=True)
    tr = Trainer(agent, env, run_dir, seed=args.seed, progress=False, checkpoint_interval=0)
    curve, train_wall = [], 0.0
    k = args.eval_every
    while agent.total_steps < args.steps:
        goal = min(args.steps, (agent.total_steps // k + 1) * k)
        tr.run(goal)
        train_wall += tr.wall
        if agent.total_steps < args.steps:
            q = _eval(eval_env, agent_policy(agent), args.quick_episodes)
            curve.append({'steps': agent.total_steps, 'train_wall_s': train_wall,
                          'rmse_mm': q['rmse'], 'success_rate': q['success_rate']})
            print(json.dumps(curve[-1]), flush=True)
    final = _eval(eval_env, agent_policy(agent), args.eval_episodes)
    curve.append({'steps': agent.total_steps, 'train_wall_s': train_wall,
                  'rmse_mm': final['rmse'], 'success_rate': final['success_rate']})
    return {'config': json.loads(cfg.to_json()), 'overrides': args.set, 'curve': curve,
            'final': final, 'train_wall_s': train_wall,
            'train_steps_per_s': agent.total_steps / max(train_wall, 1e-9),
            'final_curriculum_threshold_mm': (None if agent.success_threshold is None
                                              else agent.success_threshold * 1000)}


def run_sb3(args, env, eval_env):
    import torch
    torch.set_num_threads(1)
    import stable_baselines3 as sb3
    algo = {'sac': sb3.SAC, 'td3': sb3.TD3}[args.algo]
    kw = {}
    if args.algo == 'td3':
        from stable_baselines3.common.noise import NormalActionNoise
        n = env.action_space.shape[0]
        kw['action_noise'] = NormalActionNoise(np.zeros(n), 0.1 * np.ones(n))
    import gymnasium as gym

    # Same observations as NAF sees: the box mapped to [-1, 1] (NAF does this inside the
    # agent, obs_normalize; raw targets in metres are |s| <= 0.05 and starve any MLP).
    lo, hi = env.observation_space.low, env.observation_space.high
    centre, half = 0.5 * (hi + lo), 0.5 * (hi - lo)
    train_env = gym.wrappers.RescaleObservation(env, -1.0, 1.0)
    model = algo('MlpPolicy', train_env, seed=args.seed, verbose=0, device='cpu', **kw)

    def policy(obs):
        return model.predict((np.asarray(obs) - centre) / half, deterministic=True)[0]

    return {**_learn_and_evaluate(args, model, eval_env, policy),
            'hyper_parameters': 'SB3 defaults, observations rescaled to [-1, 1]'
            + (', N(0, 0.1) action noise' if args.algo == 'td3' else '')}


def _goal_extractor(keys):
    """SB3 features extractor that feeds the policy and critics only ``keys`` of the Dict
    observation (concatenated): ('desired_goal',) gives NAF's input, the target alone."""
    import gymnasium as gym
    import torch
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    class GoalKeysExtractor(BaseFeaturesExtractor):
        def __init__(self, observation_space: gym.spaces.Dict):
            super().__init__(observation_space,
                             sum(int(np.prod(observation_space[k].shape)) for k in keys))

        def forward(self, observations):
            return torch.cat([torch.flatten(observations[k], 1) for k in keys], dim=1)
    return GoalKeysExtractor


def _lean_her_buffer():
    """HerReplayBuffer keeping, of each step's info, only what MuscleGoalEnv.compute_reward
    reads (and SB3's timeout flag): its copy_info_dict deep-copies the infos of every relabelled
    sample, a third of the update's time with the env's full info."""
    from stable_baselines3 import HerReplayBuffer
    from muscle_sim_node.goal_env import PREVIOUS_POINT_MASS
    keep = ('step', PREVIOUS_POINT_MASS, 'TimeLimit.truncated')

    class LeanHerReplayBuffer(HerReplayBuffer):
        def add(self, obs, next_obs, action, reward, done, infos):
            infos = [{k: i[k] for k in keep if k in i} for i in infos]
            super().add(obs, next_obs, action, reward, done, infos)
    return LeanHerReplayBuffer


HER_INPUTS = {'goal': ('desired_goal',), 'closed_loop': ('observation', 'desired_goal')}


def run_sb3_her(args, env, eval_env):
    """SAC / TD3 with SB3's HerReplayBuffer on muscle_sim_node.goal_env.MuscleGoalEnv
    (normalize=True: observation and goals through the observation box to [-1, 1]); otherwise
    the settings of run_sb3. n_sampled_goal=5: 5/6 of each batch relabelled ('future',
    inclusive of the step's own end position), as NAF stores 5 relabelled copies ('final' + 4
    'future') per real step. --her-input goal (default): policy and critics see the target
    only, as NAF does; closed_loop: also the point-mass position."""
    import torch
    torch.set_num_threads(1)
    import stable_baselines3 as sb3
    from muscle_sim_node.goal_env import MuscleGoalEnv
    base_algo = args.algo[:-len('_her')]
    algo = {'sac': sb3.SAC, 'td3': sb3.TD3}[base_algo]
    kw = {}
    if base_algo == 'td3':
        from stable_baselines3.common.noise import NormalActionNoise
        n = env.action_space.shape[0]
        kw['action_noise'] = NormalActionNoise(np.zeros(n), 0.1 * np.ones(n))
    keys = HER_INPUTS[args.her_input]
    train_env = MuscleGoalEnv(env, normalize=True)
    # HER samples finished episodes only: learning starts after the longest episode (SB3's
    # default 100 < max_episode_steps = 200 would fail on its first sample)
    kw['learning_starts'] = max(100, int(eval_env.unwrapped.layout.max_episode_steps))
    model = algo('MultiInputPolicy', train_env, seed=args.seed, verbose=0, device='cpu',
                 replay_buffer_class=_lean_her_buffer(),
                 replay_buffer_kwargs={'n_sampled_goal': args.her_goals,
                                       'goal_selection_strategy': 'future',
                                       'copy_info_dict': True},
                 policy_kwargs={'features_extractor_class': _goal_extractor(keys)}, **kw)
    world = eval_env.unwrapped.task.world

    def policy(obs):     # the eval env's observation is the target; P read from its world
        p = train_env.from_env(world.position)
        o = {'observation': p[None], 'achieved_goal': p[None],
             'desired_goal': train_env.from_env(np.asarray(obs, dtype=np.float64))[None]}
        return model.predict(o, deterministic=True)[0][0]

    return {**_learn_and_evaluate(args, model, eval_env, policy),
            'her': {'n_sampled_goal': args.her_goals, 'goal_selection_strategy': 'future',
                    'policy_input': list(keys)},
            'hyper_parameters': 'SB3 defaults, HerReplayBuffer, observation and goals '
            'rescaled to [-1, 1]' + (', N(0, 0.1) action noise' if base_algo == 'td3' else '')}


def run_static(args, env, eval_env):
    from muscle_sim_node.static_opt import StaticOptimizationController
    ctl = StaticOptimizationController(eval_env.unwrapped.layout)
    cache = {}

    def policy(obs):
        key = tuple(np.round(np.asarray(obs, dtype=np.float64), 9))
        if key not in cache:
            cache.clear()
            cache[key] = np.asarray(ctl.excitation(np.asarray(obs, dtype=np.float64)),
                                    dtype=np.float32)
        return cache[key]
    return {'final': _eval(eval_env, policy, args.eval_episodes)}


def run_random(args, env, eval_env):
    from naf_agent_node.evaluation import random_policy
    return {'final': _eval(eval_env, random_policy(eval_env.action_space, args.seed),
                           args.eval_episodes)}


def steps_to_reach(curve, target_mm):
    for c in curve:
        if c['rmse_mm'] <= target_mm:
            return c['steps'], c.get('train_wall_s')
    return None, None


def report(paths=None):
    rows = []
    for p in sorted(paths or RESULTS.glob('*.json')):
        try:
            r = json.loads(p.read_text())
        except ValueError:
            continue
        if isinstance(r, dict) and 'final' in r and 'algo' in r:
            rows.append(r)
    lines = ['| env | algo | steps | RMSE mm | mean mm | p95 mm | success | steps to paper RMSE '
             '| train wall s | steps/s | paper mm | file |', '|' + '---|' * 12]
    for r in rows:
        f = r['final']
        reach = r.get('steps_to_paper')
        lines.append(f"| {r['env']} | {r['algo']}{' ' + r['tag'] if r.get('tag') else ''} | "
                     f"{r.get('steps') or '-'} | {f['rmse']:.2f} | {f['mean']:.2f} | {f['p95']:.2f} | "
                     f"{f['success_rate']:.3f} | {reach if reach is not None else 'not reached'} | "
                     f"{r.get('train_wall_s', 0):.0f} | {r.get('train_steps_per_s', 0):.0f} | "
                     f"{PAPER_RMSE_MM.get(r['env'], '-')} | {r.get('file', '')} |")
    return '\n'.join(lines)


def fail(message: str):
    print(f'bench_naf_paper: error: {message}', file=sys.stderr)
    sys.exit(2)


def main():
    p = argparse.ArgumentParser()
    p.add_argument('--algo', choices=['naf', 'sac', 'td3', 'sac_her', 'td3_her', 'static',
                                      'random'])
    p.add_argument('--env', default='point2d_6')
    p.add_argument('--steps', type=int, default=100_000)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--config', default=None)
    p.add_argument('--set', action='append', default=[])
    p.add_argument('--eval-every', type=int, default=10_000)
    p.add_argument('--quick-episodes', type=int, default=100)
    p.add_argument('--eval-episodes', type=int, default=500)
    p.add_argument('--her-goals', type=int, default=5,
                   help='sac_her/td3_her: HerReplayBuffer n_sampled_goal')
    p.add_argument('--her-input', choices=sorted(HER_INPUTS), default='goal',
                   help='sac_her/td3_her: what policy and critics see (goal: the target only)')
    p.add_argument('--run-dir', default=None)
    p.add_argument('--tag', default='')
    p.add_argument('--out', default=None)
    p.add_argument('--report', action='store_true')
    args = p.parse_args()
    if args.report:
        print(report())
        return
    if args.algo is None:
        p.error('--algo is required (or --report)')
    if args.algo in ('sac', 'td3', 'sac_her', 'td3_her'):
        try:
            import stable_baselines3  # noqa: F401
        except ImportError:
            fail(f'--algo {args.algo} needs stable-baselines3: bash tools/setup.sh --bench')
    from naf_agent_node.envutil import EnvError, env_label, make_env
    try:
        env, eval_env = make_env(args.env), make_env(args.env)
    except EnvError as e:
        fail(str(e))
    if getattr(eval_env.unwrapped, 'layout', None) is None:
        fail(f'{args.env!r} is not a muscle layout env (this benchmark reports final distances '
             f'in mm)')
    label = env_label(eval_env, args.env)
    t = time.perf_counter()
    res = {'naf': run_naf, 'sac': run_sb3, 'td3': run_sb3, 'sac_her': run_sb3_her,
           'td3_her': run_sb3_her, 'static': run_static,
           'random': run_random}[args.algo](args, env, eval_env)
    res.update({'env': args.env, 'algo': args.algo, 'seed': args.seed, 'tag': args.tag,
                'steps': args.steps if args.algo not in ('static', 'random') else 0,
                'paper_rmse_mm': PAPER_RMSE_MM.get(args.env), 'total_wall_s': time.perf_counter() - t,
                'command': ' '.join(sys.argv)})
    if 'curve' in res:
        paper = PAPER_RMSE_MM.get(args.env)
        res['steps_to_paper'], res['wall_to_paper_s'] = (steps_to_reach(res['curve'], paper)
                                                         if paper else (None, None))
        res['steps_to_1mm'], _ = steps_to_reach(res['curve'], 1.0)
    name = args.out or str(RESULTS / f"{label}_{args.algo}{'_' + args.tag if args.tag else ''}"
                                      f"_s{args.seed}.json")
    res['file'] = pathlib.Path(name).name
    pathlib.Path(name).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(name).write_text(json.dumps(res, indent=1))
    print(json.dumps({k: v for k, v in res.items() if k not in ('config', 'curve')}, indent=1))


if __name__ == '__main__':
    main()
