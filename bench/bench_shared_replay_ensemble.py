"""Do NAF policies trained on the SAME experience make independent errors? (docs/RESULTS.md 2b)

    .venv/bin/python bench/bench_shared_replay_ensemble.py --env point2d_6 --members 2 --steps 100000

Member 0 is an ordinary shipped-config agent that acts and explores; members 1..K-1 (other
network seeds, own minibatches) store exactly the same transitions and hindsight pairs,
hindsight copies included, and take one update per env step each, but never act. At the end
each member's greedy policy and the ensemble (members' actions averaged) are evaluated on the
benchmark's test targets. If the ensemble gains about 1/sqrt(K) over a member, the error is
update noise that one stream of experience can average away, at K times the update cost; if
not, the members share the data's bias. (Compare: two independently seeded runs, averaged,
gain about 1/sqrt(2), docs/RESULTS.md 2b.)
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
EVAL_SEED = 10_000


def _to_every_member(name):
    def call(self, *args, **kwargs):
        for m in self.members:
            getattr(m, name)(*args, **kwargs)
    call.__name__ = name
    return call


class SharedReplay:
    """The learner interface Trainer drives, fanned out: member 0 acts, all members learn."""

    def __init__(self, members):
        self.members = members
        self.lead = members[0]

    def __getattr__(self, name):          # counters, config, sigma(), save(), ...
        return getattr(self.lead, name)

    def act(self, obs, explore, stream=0):
        return self.lead.act(obs, explore, stream)

    # every member stores the same experience
    observe = _to_every_member('observe')
    observe_relabelled = _to_every_member('observe_relabelled')
    observe_achieved = _to_every_member('observe_achieved')
    end_episode = _to_every_member('end_episode')
    discard_episode = _to_every_member('discard_episode')

    def update(self):
        out = None
        for m in self.members:
            st = m.update()
            out = out if out is not None else st
        return out

    # the trainer's pipeline (config pipeline: true): every member's update starts before the
    # env step (with backward: cpp each on its own kernel thread) and is collected after it.
    # The members hold the same experience, so they are ready alike.
    def update_begin(self, steps_ahead=0):
        return any([m.update_begin(steps_ahead) for m in self.members])

    def update_end(self):
        out = [m.update_end() for m in self.members]
        return next((st for st in out if st is not None), None)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--env', default='point2d_6')
    p.add_argument('--members', type=int, default=2)
    p.add_argument('--steps', type=int, default=100_000)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--episodes', type=int, default=500)
    p.add_argument('--set', action='append', default=[])
    p.add_argument('--out', default=None)
    args = p.parse_args(argv)
    import torch
    from naf_agent_node.agent import NAFAgent
    from naf_agent_node.config import load_agent_config
    from naf_agent_node.envutil import make_env, get_success_threshold
    from naf_agent_node.evaluation import run_episodes
    from naf_agent_node.train import Trainer
    cfg = load_agent_config(None, args.set)
    torch.set_num_threads(cfg.num_threads)
    env, eval_env = make_env(args.env), make_env(args.env)
    members = [NAFAgent.for_env(eval_env, cfg, seed=args.seed + 1000 * k)
               for k in range(args.members)]
    tr = Trainer(SharedReplay(members), env, None, seed=args.seed, progress=False,
                 checkpoint_interval=0)
    t = time.perf_counter()
    tr.run(args.steps)
    wall = time.perf_counter() - t
    thr = get_success_threshold(eval_env)

    def rmse(policy):
        s = run_episodes(eval_env, policy, args.episodes, seed=EVAL_SEED).summary(thr)
        return {'rmse_mm': s['rmse'] * 1000, 'success_rate': s['success_rate']}
    out = {'env': args.env, 'members': args.members, 'steps': args.steps, 'seed': args.seed,
           'overrides': args.set, 'train_wall_s': wall, 'command': ' '.join(sys.argv),
           'member_results': [rmse(lambda o, m=m: m.act(o, explore=False)) for m in members],
           'ensemble': rmse(lambda o: np.mean([m.act(o, explore=False) for m in members],
                                               axis=0))}
    print(json.dumps(out, indent=1))
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(out, indent=1))


if __name__ == '__main__':
    main()
