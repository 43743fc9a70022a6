"""Where does a reaching agent land on targets beyond the motion domain? (docs/RESULTS.md 2.8)

    .venv/bin/python bench/diag_edge_landing.py --checkpoint RUN/checkpoint_final.pt \
        --env point2d_6 [--episodes 15] [--show 3]

For each out-of-domain test target T (the out-of-domain test's sampler and seeds), with c the
closest reachable point (an edge point, what an observe_reachable agent is shown), a* the
static-optimisation excitation that holds P at c, mu = mu(observation) and P where the greedy
policy's episode ends, it prints the root mean square over the episodes, in mm, of

    |P - c|        the out-of-domain gap
    |f(a*) - c|    the forward model's error at the edge point
    |f(mu) - c|    where the model says mu lands, against c (what the distal teacher minimises)
    |f(mu) - P|    the model against the plant, for mu

and max |mu - a*| (excitation units). Needs an agent with a forward model (hindsight_model).
"""
from __future__ import annotations

import argparse
import sys

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog='bench/diag_edge_landing.py')
    p.add_argument('--checkpoint', required=True)
    p.add_argument('--env', required=True)
    p.add_argument('--episodes', type=int, default=15)
    p.add_argument('--show', type=int, default=3, help='episodes printed one by one')
    args = p.parse_args(argv)
    import torch
    from muscle_sim_node.domain import domain_for
    from muscle_sim_node.static_opt import StaticOptimizationController
    from naf_agent_node.agent import NAFAgent
    from naf_agent_node.envutil import make_agent_env
    from naf_agent_node.evaluation import beyond_targets
    agent = NAFAgent.load(args.checkpoint)
    if not agent.net.model_weights:
        print(f'{args.checkpoint}: the agent has no forward model (hindsight_model: 0)',
              file=sys.stderr)
        return 2
    env = make_agent_env(args.env, agent.config)
    layout = env.unwrapped.layout
    dom, static = domain_for(layout), StaticOptimizationController(layout)
    def model(a):   # f(a) in the env's units
        with torch.no_grad():
            z = agent.net.model_forward(torch.tensor(agent.unit_action(a), dtype=torch.float32)[None])
        return agent.observation_from_normalized(z[0].numpy())[:3]

    rows = []
    np.set_printoptions(precision=3, suppress=True)
    for ep, (reset_seed, target, _, _) in enumerate(beyond_targets(env, dom, args.episodes)):
        obs, info = env.reset(seed=reset_seed, options={'target': target.tolist()})
        c = env.unwrapped.task.reachable_target
        a_star = static.solve(c).excitation
        mu = agent.act(obs, explore=False)
        while True:
            obs, _, term, trunc, info = env.step(agent.act(obs, explore=False))
            if term or trunc:
                break
        pm = np.asarray(info['point_mass'], np.float64)
        rows.append([np.linalg.norm(pm - c), np.linalg.norm(model(a_star) - c),
                     np.linalg.norm(model(mu) - c), np.linalg.norm(model(mu) - pm),
                     np.abs(mu - a_star).max()])
        if ep < args.show:
            print(f'episode {ep}: mu {mu}\n           a* {a_star}')
    env.close()
    r = np.sqrt(np.mean(np.square(rows), axis=0))
    print(f'{args.env}, {args.episodes} targets beyond the domain (rms, mm): |P-c| {r[0] * 1e3:.3f}  '
          f'|f(a*)-c| {r[1] * 1e3:.3f}  |f(mu)-c| {r[2] * 1e3:.3f}  |f(mu)-P| {r[3] * 1e3:.3f}  '
          f'max|mu-a*| {r[4]:.3f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
