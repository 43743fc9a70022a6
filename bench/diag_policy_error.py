"""Where does a trained policy's final error come from? (diagnostic, docs/RESULTS.md section 2)

    # error of a checkpoint's greedy policy by distance of the target from the rest point (with
    # the total excitation it uses, and the static-optimisation solution's), and with mu's
    # near-saturated outputs snapped to the action bounds
    .venv/bin/python bench/diag_policy_error.py --env point2d_6 --checkpoint RUN/checkpoint_final.pt \
        --compare-static
    # two seeds' policies averaged (ensemble) against each alone
    .venv/bin/python bench/diag_policy_error.py --env point2d_6 --checkpoint RUN0/checkpoint_final.pt \
        --checkpoint RUN1/checkpoint_final.pt
    # capacity check: the same mu architecture fitted by plain regression to static-optimisation
    # excitations (no RL), then evaluated the same way
    .venv/bin/python bench/diag_policy_error.py --env point2d_6 --fit-static 4000
    # the checkpoint's mu after an offline distal teacher on its pairs (a forward model
    # fitted for F_EPOCHS, then mu trained through it for MU_EPOCHS): what hindsight_model does
    .venv/bin/python bench/diag_policy_error.py --env point3d_8 --checkpoint RUN/checkpoint_final.pt \
        --fit-distal 100 30
    # hindsight_bc pairs of a checkpoint: where do the label excitations and mu(P) land,
    # measured from rest, for sampled (achieved position P, excitation) pairs; with
    # --fit-pairs a fresh mu is also fitted to all the checkpoint's pairs by plain regression
    .venv/bin/python bench/diag_policy_error.py --env point3d_8 --checkpoint RUN/checkpoint_final.pt \
        --pair-check 300 [--fit-pairs --epochs 20]

Targets are the benchmark's test targets (reset seeds 10000..). The landing error is the
distance after the first step, or at the episode's end if it lasts longer (at most 3 steps
are taken: with one excitation held, P has settled by then). Distances in mm.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
EVAL_SEED = 10_000


def landing_errors(env, policy, episodes):
    """(targets (N,3) m, rest point (3,), final distances (N,) m, actions (N, n)) of a held
    policy."""
    targets, dists, rest, actions = [], [], None, []
    for ep in range(episodes):
        obs, info = env.reset(seed=EVAL_SEED + ep)
        rest = np.asarray(info['point_mass'], dtype=np.float64) if rest is None else rest
        targets.append(np.asarray(obs, dtype=np.float64)[:3])
        a = policy(obs)
        actions.append(np.asarray(a, dtype=np.float64))
        for _ in range(3):
            obs, _, term, trunc, info = env.step(a)
            if term or trunc:
                break
        dists.append(float(info['distance']))
    return np.array(targets), rest, np.array(dists), np.array(actions)


def by_radius(targets, rest, dists, actions, static=None, edges_mm=(0, 10, 20, 30, 40, 60, 100)):
    """RMSE per band of target distance from the rest point, with the policy's mean total
    excitation (co-contraction) and, if given, that of the static-optimisation solution."""
    r = np.linalg.norm(targets - rest, axis=1) * 1000
    rows = []
    for lo, hi in zip(edges_mm[:-1], edges_mm[1:]):
        m = (r >= lo) & (r < hi)
        if m.any():
            row = {'radius_mm': f'{lo}-{hi}', 'n': int(m.sum()),
                   'rmse_mm': rmse_mm(dists[m]),
                   'mean_total_excitation': float(actions[m].sum(axis=1).mean())}
            if static is not None:
                row['static_opt_total_excitation'] = float(static[m].sum(axis=1).mean())
            rows.append(row)
    return rows


def rmse_mm(dists_m):
    from naf_agent_node.evaluation import summarize_final_distances
    return summarize_final_distances(dists_m)['rmse'] * 1000


def fit_static(env, n_targets, seed, epochs, overrides=(), lr=1e-3, lr_end=None):
    """The mu architecture of config/agent.yaml fitted to static-optimisation labels."""
    from muscle_sim_node.static_opt import StaticOptimizationController
    ctl = StaticOptimizationController(env.unwrapped.layout)
    xs, ys = [], []
    for i in range(n_targets):
        obs, _ = env.reset(seed=seed * 1_000_003 + i)
        xs.append(np.asarray(obs, dtype=np.float64))
        ys.append(np.asarray(ctl.excitation(np.asarray(obs, dtype=np.float64))))
    low, high = env.observation_space.low, env.observation_space.high
    centre, half = (high + low) / 2, np.maximum((high - low) / 2, 1e-12)
    return fit_mu((np.array(xs) - centre) / half, np.array(ys), seed, epochs, overrides, lr,
                  lr_end, lambda obs: (np.asarray(obs, dtype=np.float64) - centre) / half)


def mlp_net(inputs, hidden, outputs):
    import torch
    layers, prev = [], inputs
    for h in hidden:
        layers += [torch.nn.Linear(prev, h), torch.nn.ReLU()]
        prev = h
    return torch.nn.Sequential(*layers, torch.nn.Linear(prev, outputs))


def agent_pairs(agent):
    """The (achieved observation | action) pairs in an agent's pair ring (both normalised)."""
    ring = agent.replay.back_pairs
    return ring.data[:ring.size]


def fit_distal(agent, seed, model_epochs, mu_epochs, lr=3e-4, hidden=(128, 128)):
    """Offline distal teacher on a checkpoint's hindsight pairs (what hindsight_model does
    online): a forward model f(a) -> P fitted to the pairs (batch 256, lr 1e-3 decayed),
    then the checkpoint's own mu trained to minimise ||f(mu(P)) - P||^2 (f frozen; batch
    64). Returns (policy obs -> excitation, f's RMSE on 5000 held-out pairs in mm)."""
    import torch
    d, n, m = agent.obs_dim, agent.act_dim, agent.config.mu_slope
    pairs = agent_pairs(agent).clone()
    if pairs.shape[0] < 5000 + 256:
        raise SystemExit(f'--fit-distal holds out 5000 pairs and fits in batches of 256: the '
                         f'checkpoint has {pairs.shape[0]} pairs')
    torch.manual_seed(seed)
    perm = torch.randperm(pairs.shape[0])
    val, train = pairs[perm[:5000]], pairs[perm[5000:]]
    f = mlp_net(n, hidden, d)
    opt = torch.optim.Adam(f.parameters(), lr=1e-3)
    total = model_epochs * (train.shape[0] // 256)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: max(0.02, 1 - k / total))
    for _ in range(model_epochs):
        p = train[torch.randperm(train.shape[0])]
        for k in range(0, p.shape[0] - 255, 256):
            loss = (f(p[k:k + 256, d:]) - p[k:k + 256, :d]).square().sum(1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
    f.requires_grad_(False)
    half_mm = 1000.0 * (agent.observation_from_normalized(np.ones(d)) -
                        agent.observation_from_normalized(np.zeros(d)))
    with torch.no_grad():
        f_rmse = float(np.sqrt((((f(val[:, d:]) - val[:, :d]).numpy() * half_mm) ** 2).sum(1).mean()))
    mu = mlp_net(d, agent.config.hidden_mu, n)
    with torch.no_grad():   # start from the checkpoint's mu (weights stored (in, out))
        for lin, w, b in zip(mu[::2], agent.net.mu_weights, agent.net.mu_biases):
            lin.weight.copy_(w.t())
            lin.bias.copy_(b)
    opt = torch.optim.Adam(mu.parameters(), lr=lr)
    for _ in range(mu_epochs):
        p = train[torch.randperm(train.shape[0])]
        for k in range(0, p.shape[0] - 63, 64):
            loss = (f(torch.sigmoid(m * mu(p[k:k + 64, :d]))) - p[k:k + 64, :d]).square().sum(1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()

    def policy(obs):
        with torch.no_grad():
            z = torch.tensor(agent.normalize_obs(obs), dtype=torch.float32)
            return agent.action_from_unit(torch.sigmoid(m * mu(z[None]))[0].numpy())
    return policy, f_rmse


def fit_mu(x, y, seed, epochs, overrides=(), lr=1e-3, lr_end=None, scale=None):
    """A fresh mu of config/agent.yaml's architecture (hidden_mu, logistic slope) fitted by
    plain regression to excitations y (N, n) at scaled observations x (N, d); returns a
    policy obs -> excitation (scale: obs -> x's scaling)."""
    import torch
    from naf_agent_node.config import load_agent_config
    cfg = load_agent_config(None, list(overrides))
    torch.set_num_threads(cfg.num_threads)
    x = torch.tensor(np.asarray(x), dtype=torch.float32)
    y = torch.tensor(np.asarray(y), dtype=torch.float32)
    torch.manual_seed(seed)
    net = mlp_net(x.shape[1], cfg.hidden_mu, y.shape[1])
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    m = cfg.mu_slope
    total = epochs * ((x.shape[0] + 31) // 32)
    sched = torch.optim.lr_scheduler.LambdaLR(   # linear decay lr -> lr_end, as the agent's
        opt, lambda k: 1.0 if lr_end is None else 1.0 - (1.0 - lr_end / lr) * min(k / total, 1.0))
    for _ in range(epochs):
        perm = torch.randperm(x.shape[0])
        for k in range(0, x.shape[0], 32):
            idx = perm[k:k + 32]
            loss = ((torch.sigmoid(m * net(x[idx])) - y[idx]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()

    def policy(obs):
        with torch.no_grad():
            z = torch.tensor(scale(obs), dtype=torch.float32)
            return torch.sigmoid(m * net(z[None]))[0].numpy()
    return policy


def pair_check(env, agent, n, seed=0, policy=None):
    """Sampled hindsight_bc pairs (P, a) of an agent: RMSE (mm) from P of where the label a
    lands from rest, and of where mu(P) lands (or policy(P)); mean |mu(P) - a| per muscle."""
    pairs = agent_pairs(agent)
    if not pairs.shape[0]:
        raise SystemExit('the checkpoint holds no hindsight pairs (hindsight_bc and '
                         'hindsight_model off, or '
                         'saved with checkpoint_buffer=false)')
    task, d = env.unwrapped.task, agent.obs_dim
    pairs = pairs[np.random.default_rng(seed).integers(0, pairs.shape[0], n)].numpy()
    targets = agent.observation_from_normalized(pairs[:, :d])
    labels = agent.action_from_unit(pairs[:, d:])

    def land(a, target):
        task.reset(np.asarray(target, dtype=np.float64))
        for _ in range(3):
            r = task.step(a)
            if r.done:
                break
        return r.distance
    policy = policy or (lambda o: agent.act(o, explore=False))
    mus = np.array([policy(t) for t in targets])
    return {'pairs': n,
            'label_landing_rmse_mm': rmse_mm([land(a, t) for a, t in zip(labels, targets)]),
            'mu_landing_rmse_mm': rmse_mm([land(m, t) for m, t in zip(mus, targets)]),
            'mean_abs_mu_minus_label': float(np.abs(mus - labels).mean())}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--env', default='point2d_6')
    p.add_argument('--checkpoint', action='append', default=[],
                   help='a checkpoint; given more than once, the policies\' actions are averaged '
                        '(an ensemble: its gain tells seed-to-seed variance from common bias)')
    p.add_argument('--fit-static', type=int, default=0, metavar='N',
                   help='fit the mu architecture to N static-optimisation labels instead')
    p.add_argument('--epochs', type=int, default=200)
    p.add_argument('--lr', type=float, default=1e-3, help='Adam lr of --fit-static')
    p.add_argument('--lr-end', type=float, default=None, help='linear lr decay to this')
    p.add_argument('--set', action='append', default=[],
                   help='agent config override for --fit-static (hidden_mu, mu_slope)')
    p.add_argument('--episodes', type=int, default=300)
    p.add_argument('--snap', type=float, default=0.03,
                   help='mu outputs within this of a bound are snapped to it')
    p.add_argument('--compare-static', action='store_true',
                   help="also report the static-optimisation solution's total excitation")
    p.add_argument('--pair-check', type=int, default=0, metavar='N',
                   help='with one --checkpoint: check N of its hindsight_bc pairs (pair_check)')
    p.add_argument('--fit-pairs', action='store_true',
                   help="with --pair-check: evaluate a fresh mu fitted to all the checkpoint's "
                        'pairs instead of the checkpoint itself')
    p.add_argument('--fit-distal', nargs=2, type=int, default=None, metavar=('F_EPOCHS', 'MU_EPOCHS'),
                   help="with one --checkpoint: evaluate its mu after an offline distal teacher "
                        "on its pairs (fit_distal) instead of the checkpoint itself")
    p.add_argument('--seed', type=int, default=0)
    args = p.parse_args(argv)
    from naf_agent_node.envutil import make_env
    env = make_env(args.env)
    out = {'env': args.env, 'command': ' '.join(sys.argv)}
    if args.checkpoint:
        from naf_agent_node.agent import NAFAgent
        agents = [NAFAgent.load(c) for c in args.checkpoint]

        def policy(o):
            return np.mean([ag.act(o, explore=False) for ag in agents], axis=0)
        out['source'] = args.checkpoint
        if args.pair_check:
            if len(agents) != 1:
                p.error('--pair-check takes one --checkpoint')
            out['pair_check'] = pair_check(env, agents[0], args.pair_check, args.seed)
            if args.fit_pairs:
                ag = agents[0]
                pairs = agent_pairs(ag).numpy()
                policy = fit_mu(pairs[:, :ag.obs_dim], pairs[:, ag.obs_dim:], args.seed,
                                args.epochs, args.set, args.lr, args.lr_end, ag.normalize_obs)
                out['source'] = f'mu fitted to the {len(pairs)} pairs of {args.checkpoint[0]}'
                out['pair_check_fitted'] = pair_check(env, ag, args.pair_check, args.seed, policy)
        if args.fit_distal:
            if len(agents) != 1:
                p.error('--fit-distal takes one --checkpoint')
            out['checkpoint_rmse_mm'] = rmse_mm(landing_errors(env, policy, args.episodes)[2])
            policy, out['forward_model_rmse_mm'] = fit_distal(agents[0], args.seed, *args.fit_distal)
            out['source'] = f'mu of {args.checkpoint[0]} after the offline distal teacher'
        if len(agents) > 1:   # each member alone, on the same targets
            out['members_rmse_mm'] = [
                rmse_mm(landing_errors(env, lambda o, ag=ag: ag.act(o, explore=False),
                                       args.episodes)[2]) for ag in agents]
    elif args.fit_static:
        policy = fit_static(env, args.fit_static, args.seed, args.epochs, args.set, args.lr, args.lr_end)
        out['source'] = f'mu architecture fitted to {args.fit_static} static-opt labels ' + ' '.join(args.set)
    else:
        p.error('--checkpoint or --fit-static is required')
    t, rest, d, acts = landing_errors(env, policy, args.episodes)
    static = None
    if args.compare_static:
        from muscle_sim_node.static_opt import StaticOptimizationController
        ctl = StaticOptimizationController(env.unwrapped.layout)
        static = np.array([ctl.excitation(x) for x in t])
    out['rmse_mm'] = rmse_mm(d)
    out['by_radius'] = by_radius(t, rest, d, acts, static)
    lo, hi = env.action_space.low, env.action_space.high

    def snapped(o):
        a = np.asarray(policy(o), dtype=np.float64)
        a = np.where(a - lo < args.snap, lo, a)
        return np.where(hi - a < args.snap, hi, a).astype(np.float32)
    ds = landing_errors(env, snapped, args.episodes)[2]
    out[f'rmse_snapped_{args.snap}_mm'] = rmse_mm(ds)
    print(json.dumps(out, indent=1))


if __name__ == '__main__':
    main()
