"""Training throughput through the ROS 2 nodes vs the in-process loop, same agent settings.

    source env.sh && python bench/bench_ros_throughput.py --steps 4000 --sims 1 2 3

Prints, in one run on this machine: the raw DDS round-trip limit (Python ping-pong of a
24-float message), in-process training steps/s (NAFAgent + MuscleEnv, one update per step),
and the ROS path (muscle_sim_node(s) + naf_agent_node via muscle_naf_bringup, lock-step),
as steps/s and as a share of in-process.
"""
import argparse
import json
import pathlib
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))


def in_process(env_id: str, steps: int, seed: int) -> float:
    """The node's loop without ROS: act, step, observe, update; end_episode at episode ends."""
    import gymnasium as gym
    import muscle_sim_node.envs  # noqa: F401
    from naf_agent_node.agent import NAFAgent
    from naf_agent_node.config import load_agent_config
    env = gym.make(env_id)
    agent = NAFAgent.for_env(env.unwrapped, load_agent_config(), seed=seed)
    obs, _ = env.reset(seed=seed)
    t0 = time.perf_counter()
    for _ in range(steps):
        action = agent.act(obs, explore=True)
        obs2, reward, terminal, truncated, _ = env.step(action)
        agent.observe(obs, action, reward, obs2, terminal)
        agent.update()
        obs = obs2
        if terminal or truncated:
            agent.end_episode(success=terminal)
            obs, _ = env.reset()
    return steps / (time.perf_counter() - t0)


def through_ros(env_id: str, steps: int, sims: int, seed: int) -> dict:
    with tempfile.TemporaryDirectory() as run:
        cmd = ['muscle_naf_bringup', 'train', '--env', env_id, '--steps', str(steps),
               '--num-sims', str(sims), '--eval-episodes', '0', '--no-record', '--quiet',
               '--seed', str(seed), '--run-dir', run]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
        if res.returncode != 0:
            raise SystemExit(f'bringup failed:\n{res.stdout}\n{res.stderr}')
        return json.loads(pathlib.Path(run, 'training.json').read_text())


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument('--env', default='point2d_6')
    ap.add_argument('--steps', type=int, default=4000)
    ap.add_argument('--sims', type=int, nargs='+', default=[1, 2])
    ap.add_argument('--seed', type=int, default=0)
    a = ap.parse_args()
    from muscle_naf.isolation import claim_domain_id
    claim_domain_id()
    import dds_pingpong
    ping = dds_pingpong.measure(2000)
    print(f"DDS ping-pong limit: {ping['round_trips_per_s']:.0f} round trips/s "
          f"(median {ping['median_ms']:.2f} ms, p99 {ping['p99_ms']:.2f} ms)", flush=True)
    base = in_process(a.env, a.steps, a.seed)
    print(f'in-process training ({a.env}, {a.steps} steps): {base:.0f} steps/s', flush=True)
    for k in a.sims:
        r = through_ros(a.env, a.steps, k, a.seed)
        print(f"ROS path, {k} simulator node(s): {r['steps_per_s']:.0f} steps/s "
              f"({100 * r['steps_per_s'] / base:.0f} % of in-process), "
              f"{r['steps']} steps in {r['wall_s']:.1f} s", flush=True)


if __name__ == '__main__':
    main()
