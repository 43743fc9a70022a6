"""NAF training speed: one gradient update per env step, in-process, one thread.

    .venv/bin/python bench/bench_naf_speed.py [--steps 3000] [--envs point2d_6 point2d_24]
        [--profile] [--out runs/bench_results/speed.json] [--set key=value ...]

Reports, per env:
  - env only: env.step() with random actions (steps/s): the simulator's own ceiling;
  - update only (us per update, batch 32, AgentConfig's network sizes) and act (us per
    call), for:
      naive    -- a textbook NAF, the baseline: three nn.Sequential nets, P = L L^T formed,
                  torch.optim.Adam.step(), zero_grad(), autograd (update only);
      autograd -- this package's agent with backward=autograd (AgentConfig's default):
                  objective.py's specification differentiated by autograd, V|L fused
                  block-diagonal, the fused Adam kernel called directly;
      cpp      -- the same maths by hand in C++, GIL released (backward=cpp,
                  naf_agent_node/csrc/naf_update.cpp);
  - full training loop: naf_agent_node.train.Trainer itself (act + env.step + observe +
    hindsight copies + update + curriculum) in steps/s, with the shipped config/agent.yaml
    (or with --set overrides): train_steps_per_s with pipeline=true (with backward=cpp the
    update runs on the kernel's thread while the env steps) and
    train_steps_per_s_sequential with pipeline=false; then that agent's update alone
    (update_us_shipped). A pipelined loop runs on two cores, so its steps per CPU second
    count both.
With --profile, the torch.profiler top ops of naive, autograd and cpp updates are printed
(the cpp kernel's ATen ops are recorded from its calling thread).
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
torch.set_num_threads(1)

from naf_agent_node import kernel  # noqa: E402
from naf_agent_node.agent import NAFAgent  # noqa: E402
from naf_agent_node.config import AgentConfig, load_agent_config  # noqa: E402
from naf_agent_node.envutil import env_dims, make_env  # noqa: E402


class NaiveNAF:
    """The textbook implementation: the baseline figure."""

    def __init__(self, d, n, hidden=32, lr=0.01):
        def mlp(out):
            return torch.nn.Sequential(torch.nn.Linear(d, hidden), torch.nn.ReLU(),
                                       torch.nn.Linear(hidden, hidden), torch.nn.ReLU(),
                                       torch.nn.Linear(hidden, out))
        self.n = n
        self.mu, self.v, self.l = mlp(n), mlp(1), mlp(n * (n + 1) // 2)
        self.v_target = mlp(1)
        self.v_target.load_state_dict(self.v.state_dict())
        self.params = [*self.mu.parameters(), *self.v.parameters(), *self.l.parameters()]
        self.opt = torch.optim.Adam(self.params, lr=lr)
        self.tril = torch.tril_indices(n, n)
        self.buf = torch.zeros(50000, 2 * d + n + 2)
        self.size = 1000
        self.d = d

    def update(self):
        d, n = self.d, self.n
        idx = torch.randint(self.size, (32,))
        b = self.buf[idx]
        s, a, r, nd, s2 = b[:, :d], b[:, d:d + n], b[:, d + n], b[:, d + n + 1], b[:, d + n + 2:]
        with torch.no_grad():
            y = r + 0.99 * nd * self.v_target(s2).squeeze(1)
        mu = torch.sigmoid(0.1 * self.mu(s))
        lv = self.l(s)
        L = torch.zeros(32, n, n)
        L[:, self.tril[0], self.tril[1]] = lv
        diag = torch.diagonal(L, dim1=1, dim2=2)
        L = L - torch.diag_embed(diag) + torch.diag_embed(torch.exp(diag) + 1e-4)
        P = L @ L.transpose(1, 2)
        dl = (a - mu).unsqueeze(2)
        adv = -0.5 * (dl.transpose(1, 2) @ P @ dl).reshape(-1)
        q = self.v(s).squeeze(1) + adv
        loss = torch.nn.functional.mse_loss(q, y)
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()
        return loss.item()


def _filled_agent(d, n, backward, lo=0.0, hi=1.0):
    """An agent of AgentConfig's defaults with this backward, 1000 steps in its back buffer."""
    ag = NAFAgent(d, n, AgentConfig(backward=backward), seed=0, action_low=lo, action_high=hi)
    rng = np.random.default_rng(0)
    for i in range(1000):
        o = rng.uniform(-0.05, 0.05, d)
        ag.observe(o, ag.act(o, True), float(rng.choice([-1.0, 0.5, 5.0])), o, False)
        if i % 100 == 99:
            ag.end_episode()
    return ag


def time_updates(fn, n=1000, warm=100):
    """(wall us, process-CPU us) per call. On a shared, overloaded machine the CPU time of
    this process (time.process_time: excludes time spent descheduled) is the better estimate
    of what an idle machine does; both are reported."""
    for _ in range(warm):
        fn()
    t, c = time.perf_counter(), time.process_time()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n * 1e6, (time.process_time() - c) / n * 1e6


def env_only(env, steps):
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    n = env.action_space.shape[0]
    t, c = time.perf_counter(), time.process_time()
    for _ in range(steps):
        _, _, te, tr, _ = env.step(rng.random(n).astype(np.float32))
        if te or tr:
            env.reset()
    return steps / (time.perf_counter() - t), steps / (time.process_time() - c)


def train_loop(env, ag, steps):
    """The real trainer (naf_agent_node.train.Trainer.run: act, env step, observe + hindsight
    copies, update, curriculum, episode CSV rows in memory) with no run folder or progress
    bar. Called twice: a 300-step warm-up (no updates before warmup_steps), then timed."""
    from naf_agent_node.train import Trainer
    tr = getattr(ag, '_bench_trainer', None)
    if tr is None:
        tr = ag._bench_trainer = Trainer(ag, env, None, seed=0, progress=False,
                                         checkpoint_interval=0)
    goal = ag.total_steps + steps
    t, c = time.perf_counter(), time.process_time()
    tr.run(goal)
    return steps / (time.perf_counter() - t), steps / (time.process_time() - c)


def profile_table(fn, n=200, rows=12):
    from torch.profiler import ProfilerActivity, profile
    for _ in range(20):
        fn()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(n):
            fn()
    return prof.key_averages().table(sort_by='self_cpu_time_total', row_limit=rows)


def main():
    p = argparse.ArgumentParser()
    p.add_argument('--steps', type=int, default=3000)
    p.add_argument('--envs', nargs='+', default=['point2d_6', 'point2d_24'])
    p.add_argument('--profile', action='store_true')
    p.add_argument('--out', default=None)
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                   help='override the shipped config of the full training loop')
    args = p.parse_args()
    results = {'torch': torch.__version__, 'threads': torch.get_num_threads(), 'envs': {}}
    for eid in args.envs:
        env = make_env(eid)
        d, n, lo, hi = env_dims(env)
        r = {'obs_dim': d, 'act_dim': n}
        r['env_only_steps_per_s'], r['env_only_steps_per_cpu_s'] = env_only(env, args.steps)
        naive = NaiveNAF(d, n)
        torch.set_flush_denormal(False)   # the textbook baseline (the agents' update sets it)
        r['update_us_naive'], r['update_cpu_us_naive'] = time_updates(naive.update)
        for bw in ('autograd', 'cpp'):
            if bw == 'cpp' and kernel.load() is None:     # not timed as 'cpp' on the fallback
                r['cpp_unavailable'] = kernel.failure()
                continue
            ag = _filled_agent(d, n, bw, lo, hi)
            r[f'update_us_{bw}'], r[f'update_cpu_us_{bw}'] = time_updates(ag.update)
            r[f'act_us_{bw}'], r[f'act_cpu_us_{bw}'] = time_updates(
                lambda: ag.act(np.zeros(d, np.float32), True))
        # the shipped config (with --set overrides), pipelined, then sequential
        ag = NAFAgent.for_env(env, load_agent_config(None, args.set + ['pipeline=true']), seed=0)
        results['train_config'] = json.loads(ag.config.to_json())
        train_loop(env, ag, 300)     # warm-up (no updates yet)
        r['train_steps_per_s'], r['train_steps_per_cpu_s'] = train_loop(env, ag, args.steps)
        seq = NAFAgent.for_env(env, load_agent_config(None, args.set + ['pipeline=false']), seed=0)
        train_loop(env, seq, 300)
        r['train_steps_per_s_sequential'], _ = train_loop(env, seq, args.steps)
        # the shipped config's own update (its μ width, hindsight_bc), on the loop's buffer
        r['update_us_shipped'], r['update_cpu_us_shipped'] = time_updates(ag.update)
        r['load_average'] = list(__import__('os').getloadavg())
        r['train_steps'] = args.steps
        results['envs'][eid] = r
        print(eid, json.dumps({k: round(v, 1) if isinstance(v, float) else v for k, v in r.items()}),
              flush=True)
        if args.profile:
            for name in ('naive', 'autograd', 'cpp'):
                if name == 'cpp' and kernel.load() is None:
                    continue
                fn = naive.update if name == 'naive' else _filled_agent(d, n, name, lo, hi).update
                print(f'--- profile ({name}), {eid} ---')
                print(profile_table(fn))
        env.close()
    if args.out:
        out = pathlib.Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(results, indent=1))


if __name__ == '__main__':
    main()
