"""Training throughput through the ROS 2 nodes against the in-process trainer, one run.

    source env.sh && python bench/bench_ros_throughput.py --steps 10000 --sims 1 2 3 \
        [--repeat 2] [--out runs/bench_results/ros_throughput.json]

Prints, side by side on this machine:
- the raw DDS round-trip limit (Python ping-pong of a 24-float message);
- the in-process trainer (naf_agent_node.train.Trainer, the shipped config: pipelined update)
  and the same without the pipeline, from scratch over --steps steps like the nodes;
- the ROS path (muscle_naf_bringup train: simulator node(s) + agent node, lock-step), with
  the bringup's recorder and without (--no-record), as steps/s and as a share of the
  in-process trainer; with the recorder, what it lost (its last log line); each as separate
  processes and composed (--compose: the simulators and the agent in one muscle_naf_stack
  process, the recorder apart).
--repeat runs the in-process trainer and the ROS rows that many rounds, interleaved; each
ROS run is compared with its own round's in-process trainer, and the median ratio reported.
"""
import argparse
import json
import pathlib
import re
import statistics
import subprocess
import sys
import tempfile

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))


def in_process(env_id: str, steps: int, seed: int, pipeline: bool) -> float:
    """The trainer over `steps` steps from a fresh agent (warm-up included, as over ROS)."""
    import gymnasium as gym
    import muscle_sim_node.envs  # noqa: F401
    from bench_naf_speed import train_loop
    from naf_agent_node.agent import NAFAgent
    from naf_agent_node.config import load_agent_config
    env = gym.make(env_id).unwrapped
    agent = NAFAgent.for_env(env, load_agent_config(None, [f'pipeline={str(pipeline).lower()}']),
                             seed=seed)
    env.reset(seed=seed)
    return train_loop(env, agent, steps)[0]


def through_ros(env_id: str, steps: int, sims: int, seed: int, record: bool,
                compose: bool) -> dict:
    with tempfile.TemporaryDirectory() as run:
        cmd = ['muscle_naf_bringup', 'train', '--env', env_id, '--steps', str(steps),
               '--num-sims', str(sims), '--eval-episodes', '0', '--quiet',
               '--seed', str(seed), '--run-dir', run] + ([] if record else ['--no-record']) \
            + (['--compose'] if compose else [])
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
        if res.returncode != 0:
            raise SystemExit(f'bringup failed:\n{res.stdout}\n{res.stderr}')
        out = json.loads(pathlib.Path(run, 'training.json').read_text())
        lost = []
        for log in sorted(pathlib.Path(run, 'logs').glob('recorder*.log')):
            m = re.search(r'step_feedback lost: (\d+) steps, (\d+) whole episodes',
                          log.read_text())
            lost.append([int(m.group(1)), int(m.group(2))] if m else None)
        out['recorder_lost_steps_episodes'] = lost
        return out


def main():
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--env', default='point2d_6')
    ap.add_argument('--steps', type=int, default=10000)
    ap.add_argument('--sims', type=int, nargs='+', default=[1, 2, 3])
    ap.add_argument('--repeat', type=int, default=1)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--out', type=pathlib.Path)
    a = ap.parse_args()
    from muscle_naf.isolation import claim_domain_id
    claim_domain_id()
    import dds_pingpong
    ping = dds_pingpong.measure(2000)
    print(f"DDS ping-pong limit: {ping['round_trips_per_s']:.0f} round trips/s "
          f"(median {ping['median_ms']:.2f} ms, p99 {ping['p99_ms']:.2f} ms)", flush=True)
    rows, base_runs, seq_runs = {}, [], []
    for _ in range(a.repeat):
        # the in-process trainer in every round: each ratio is against the nearest baseline
        base = in_process(a.env, a.steps, a.seed, pipeline=True)
        seq = in_process(a.env, a.steps, a.seed, pipeline=False)
        base_runs.append(base)
        seq_runs.append(seq)
        print(f'in-process trainer ({a.env}, {a.steps} steps): {base:.0f} steps/s; without the '
              f'pipeline {seq:.0f} ({seq / base:.2f} x)', flush=True)
        for k in a.sims:
            for compose, record in ((False, True), (False, False), (True, True), (True, False)):
                r = through_ros(a.env, a.steps, k, a.seed, record, compose)
                r['x_in_process'] = r['steps_per_s'] / base
                how = ('composed, ' if compose else '') + ('recording' if record else
                                                           'no recorder')
                rows.setdefault(f'{k} sims, {how}', []).append(r)
                print(f"ROS, {k} simulator node(s), {how}:"
                      f" {r['steps_per_s']:.0f} steps/s ({r['x_in_process']:.2f} x the "
                      f"in-process trainer), {r['steps']} steps in {r['wall_s']:.1f} s"
                      + (f"; recorder lost (steps, episodes) {r['recorder_lost_steps_episodes']}"
                         if record else ''), flush=True)
    summary = {name: statistics.median(r['x_in_process'] for r in runs)
               for name, runs in rows.items()}
    print(f'in-process trainer: {", ".join(f"{b:.0f}" for b in base_runs)} steps/s; median '
          'x in-process trainer of its round:', ', '.join(
              f'{name}: {v:.2f}' for name, v in summary.items()), flush=True)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({'args': {k: str(v) for k, v in vars(a).items()},
                                     'ping': ping, 'in_process': base_runs,
                                     'in_process_sequential': seq_runs, 'ros': rows,
                                     'median_x_in_process': summary}, indent=2))


if __name__ == '__main__':
    main()
