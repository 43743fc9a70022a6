"""Simulators on other hosts: two muscle_sim_node processes and one naf_agent_node, each in a
Linux network namespace of its own (its own address on a private subnet), over real DDS.

Across real machines: give every machine the same `ROS_DOMAIN_ID` (one no other stack on
the network uses) and set `ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET` (multicast discovery on the
local subnet), or, where multicast does not pass (routed or cloud networks), list the other
machines in `ROS_STATIC_PEERS="10.0.0.11;10.0.0.12"` (unicast discovery; the range may then
stay LOCALHOST). Start one simulator per machine with a namespace of its own
(`muscle_sim_node --ros-args --params-file config/point2d_6.yaml -p seed:=<i> -r
__ns:=/env_<i>`) and one agent that drives them all (`naf_agent_node --ros-args -p
'env_namespaces:=["env_0", "env_1", ...]'`, or `muscle_naf_bringup --network ...`, which
keeps the environment's settings). A machine that drops off the network costs only its running
episode: the agent goes on with the others after `simulator_timeout` and takes it back when it
returns. DDS traffic is neither authenticated nor encrypted: a trusted network only.

The test (root only: it makes namespaces and veth pairs; skipped otherwise):

- network: a fourth namespace holds only a bridge; each node's namespace is linked to it by
  one veth pair created directly between the two namespaces. No route out, nothing linked to
  the machine's own interfaces, so discovery multicast cannot leave the machine. Fast DDS is
  kept on UDPv4 (FASTDDS_BUILTIN_TRANSPORTS), never its shared-memory transport, which the
  namespaces could share through /dev/shm (netns_helpers);
- (1) training runs over both simulators (episodes of env_0 and env_1 in the agent's log);
- (2) env_0's link is cut (its bridge port `ip link set ... down`): the agent declares it gone
  after simulator_timeout and goes on with env_1 only (the log grows with env_1 episodes
  only); the link comes back up: the agent takes env_0 back (new env_0 episodes logged);
- (3) both simulators stopped (so no partial episode is left), then the agent: nothing was
  learned twice: no (namespace, episode) twice in the log, episode numbers increase per
  namespace, every logged episode is complete (a success, or max_episode_steps long), the
  agent's total_steps (training.json) == the logged train steps + the steps it discarded
  (faults.steps_discarded: the partial episodes of lost simulators, not in the log), the
  agent's episode count == the logged episodes, and the back buffer of the final checkpoint
  is exactly the logged episodes, one block each, in the order they ended.

Figures (times to detection and recovery, episodes per phase) are printed; run with -s.
"""
import json
import os
import pathlib
import re
import secrets
import signal
import time

import pytest

import ros_helpers
from netns_helpers import (NodeProcess, PrivateNet, back_buffer_blocks, episode_rows, ip,
                           netns_ros_env, netns_unavailable, remove_stale)

ROOT = pathlib.Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config'
SIM_TIMEOUT = 1.5        # s: agent's simulator_timeout
DOWN_S = 5.0             # s: env_0's link stays down at least this long
TRAIN_STEPS = 200000     # a cap never reached here: the test ends the run (see (3))
NAMESPACES = ('env_0', 'env_1')


def wait_for(predicate, timeout, what):
    return ros_helpers.wait_for(predicate, timeout, interval=0.1, what=what)


def root_links() -> set:
    return {line.split(':')[1].strip().split('@')[0]
            for line in ip('-o', 'link', 'show').stdout.splitlines()}


HOSTS = ('sim0', 'sim1', 'agent')
PREFIX = 'mnaf'          # namespaces: mnaf<pid of the test process>-<random>-<host>


@pytest.fixture
def private_net():
    """sim0, sim1 and agent, each in a namespace of its own on a bridge in a fourth one;
    all of them deleted (their processes killed) afterwards, also when the test fails."""
    tag = f'{PREFIX}{os.getpid()}-{secrets.token_hex(2)}'   # unique per run
    reason = netns_unavailable(f'{tag}-probe')
    if reason:
        pytest.skip(f'network namespaces unavailable: {reason}')
    stale = remove_stale(PREFIX)
    if stale:
        print(f'\nremoved namespaces left by killed runs: {stale}')
    links_before = root_links()
    net = None
    try:
        net = PrivateNet(tag, subnet=1 + os.getpid() % 250)
        for name in HOSTS:
            net.add_host(name)
    except RuntimeError as err:
        problems = net.teardown() if net else []
        pytest.skip(f'cannot build the private network: {err} {problems or ""}')
    try:
        yield net
    finally:
        problems = net.teardown()
        left = [n for n in ip('-all', 'netns', 'list').stdout.split() if n.startswith(tag)]
        added = root_links() - links_before
        assert not problems and not left and not added, (problems, left, added)


def test_simulators_on_other_hosts(private_net, tmp_path):
    from muscle_naf.bringup import executable
    from muscle_naf.isolation import claim_domain_id
    from muscle_sim_node.layout import load_layout

    t_start = time.monotonic()
    net = private_net
    domain = claim_domain_id()
    env = netns_ros_env(os.environ, tmp_path / 'ros_logs')
    assert env['ROS_DOMAIN_ID'] == str(domain)
    max_steps = load_layout('point2d_6').max_episode_steps
    # The safety of the set-up: each node's namespace has lo and its veth only, no default
    # route (the multicast route on the veth), the bridge namespace only the bridge and ports.
    for name in HOSTS:
        routes = net.routes(name)
        assert 'default' not in routes and '224.0.0.0/4 dev eth0' in routes, routes
        assert net.links(net.netns(name)) == {'lo', 'eth0'}
    assert net.links(net.bridge_ns) == {'lo', 'br0', 'p0', 'p1', 'p2'}
    hosts = {name: addr for name, (_, _, addr) in net.hosts.items()}

    run = tmp_path / 'run'
    run.mkdir()
    log = run / 'episodes_train.csv'
    sims = {}
    agent = None
    try:
        for i, ns in enumerate(NAMESPACES):
            argv = [executable('muscle_sim_node'), '--ros-args', '--params-file',
                    str(CONFIG / 'point2d_6.yaml'), '-p', f'seed:={i}', '-p', 'mode:=lockstep',
                    '-r', f'__ns:=/{ns}']
            sims[ns] = NodeProcess(net.argv(f'sim{i}', argv), env, tmp_path / f'sim{i}.log')
        argv = [executable('naf_agent_node'), '--ros-args', '-p', 'mode:=train',
                '-p', f'config:={CONFIG / "agent.yaml"}', '-p', f'run_dir:={run}',
                '-p', 'seed:=0', '-p', f'train_steps:={TRAIN_STEPS}', '-p', 'eval_episodes:=0',
                '-p', 'env_namespaces:=' + json.dumps(list(NAMESPACES)),
                '-p', 'excitation_subscribers:=1', '-p', f'simulator_timeout:={SIM_TIMEOUT}']
        agent = NodeProcess(net.argv('agent', argv), env, tmp_path / 'agent.log')

        def train(ns=None, since=0):
            return [r for r in episode_rows(log)[since:]
                    if r['mode'] == 'train' and (ns is None or r['namespace'] == ns)]

        def alive():
            for name, p in [('agent', agent), *sims.items()]:
                assert p.proc.poll() is None, f'{name} exited ({p.proc.returncode}):\n' + \
                    p.output()[-3000:]
            return True

        def gone(ns):
            return len(re.findall(rf"no feedback from '{ns}' for", agent.output()))

        # (1) training over both simulators
        wait_for(lambda: alive() and all(len(train(ns)) >= 2 for ns in NAMESPACES), 60,
                 'two training episodes from each simulator')
        t_both = time.monotonic()
        print(f'\nhosts {hosts}, ROS_DOMAIN_ID={domain}; both simulators '
              f'training {t_both - t_start:.1f} s after the start')

        # (2) env_0's link cut: the agent goes on with env_1 only
        before_cut = train('env_0')[-1]['episode']
        t_cut = time.monotonic()
        net.link('sim0', up=False)
        wait_for(lambda: alive() and gone('env_0') >= 1, SIM_TIMEOUT + 10,
                 "the agent declaring env_0 gone")
        t_gone = time.monotonic()
        n_gone = len(episode_rows(log))
        wait_for(lambda: alive() and time.monotonic() - t_cut >= DOWN_S and
                 len(train('env_1', n_gone)) >= 2, DOWN_S + 30,
                 'env_1 episodes while env_0 is cut off')
        n_up = len(episode_rows(log))
        outage = episode_rows(log)[n_gone:n_up]
        assert outage and all(r['namespace'] == 'env_1' for r in outage), outage
        t_up = time.monotonic()
        net.link('sim0', up=True)
        # ... and takes env_0 back when the link is up again
        wait_for(lambda: alive() and len(train('env_0', n_up)) >= 2, 40,
                 'env_0 episodes after its link came back')
        t_back = time.monotonic()
        back = train('env_0', n_up)
        assert back[0]['episode'] > before_cut   # the same simulator, further on
        assert "simulator 'env_0' is back" in agent.output()
        # env_1 may be inside a long episode when env_0's first two end: give it one episode's time
        wait_for(lambda: alive() and len(train('env_1', n_up)) >= 1, 30,
                 'env_1 episodes after env_0 came back (env_1 stopped?)')
        print(f'link cut: env_0 declared gone after {t_gone - t_cut:.2f} s (timeout '
              f'{SIM_TIMEOUT} s); {len(outage)} env_1-only episodes in {t_up - t_gone:.1f} s '
              f'down; env_0 episodes logged again {t_back - t_up:.2f} s after the link came up '
              f'(episode {before_cut} before, {back[0]["episode"]} after)')

        # (3) stop the simulators (their partial episodes are discarded), then the agent
        for p in sims.values():
            p.proc.send_signal(signal.SIGINT)
        codes = {ns: p.stop(timeout=20) for ns, p in sims.items()}
        try:
            wait_for(lambda: gone('env_0') >= 2 and gone('env_1') >= 1, SIM_TIMEOUT + 8,
                     'the agent declaring both simulators gone')
        except AssertionError:
            pass   # a stream with no episode running has nothing to discard: checked below
        code = agent.stop(timeout=30)
        out = agent.output()
        assert code == 0 and codes == {'env_0': 0, 'env_1': 0}, (code, codes, out[-3000:])
    finally:
        for p in ([agent] if agent else []) + list(sims.values()):
            if p.proc.poll() is None:
                p.stop(timeout=15)

    # (3) nothing learned twice
    rows = [r for r in episode_rows(log) if r['mode'] == 'train']
    assert len(rows) == len(episode_rows(log)), 'only training episodes in this run'
    keys = [(r['namespace'], r['episode']) for r in rows]
    assert len(set(keys)) == len(keys), [k for k in keys if keys.count(k) > 1]
    for ns in NAMESPACES:
        numbers = [r['episode'] for r in rows if r['namespace'] == ns]
        assert numbers == sorted(numbers), (ns, numbers)
    incomplete = [r for r in rows if not (r['success'] or r['steps'] == max_steps)
                  or not 1 <= r['steps'] <= max_steps]
    assert not incomplete, incomplete
    totals = [r['total_steps'] for r in rows]
    assert totals == sorted(totals)

    stats = json.loads((run / 'training.json').read_text())
    faults = stats['faults']
    logged = sum(r['steps'] for r in rows)
    assert stats['total_steps'] == logged + faults['steps_discarded'], (stats, logged)
    assert stats['episodes'] == len(rows), (stats, len(rows))
    assert faults['simulator_timeouts'] >= 2 and faults['simulator_restarts'] == 0, faults
    assert faults['recovery_s'], faults   # env_0 came back once

    from naf_agent_node.checkpoints import read_checkpoint
    from naf_agent_node.config import AgentConfig
    st = read_checkpoint(run / 'checkpoint_latest.pt')
    cfg = AgentConfig.from_json(st['config_json'])
    assert st['counters']['total_steps'] == stats['total_steps']
    blocks, unmatched = back_buffer_blocks(st, [r['steps'] for r in rows], cfg.hindsight,
                                           cfg.hindsight_future if cfg.hindsight else 0)
    wrapped = st['buffer_size'] == cfg.buffer_capacity
    if not wrapped:
        assert unmatched == 0 and len(blocks) == len(rows), (unmatched, len(blocks), len(rows))
    for (length, terminal), r in zip(blocks, reversed(rows)):
        assert length == r['steps'] and terminal == bool(r['success']), (length, terminal, r)
    per_ns = {ns: sum(1 for r in rows if r['namespace'] == ns) for ns in NAMESPACES}
    print(f'{len(rows)} episodes logged {per_ns}, {logged} steps + {faults["steps_discarded"]} '
          f'discarded = {stats["total_steps"]} agent steps; faults {faults}; back buffer '
          f'{st["buffer_size"]} rows = {len(blocks)} episodes'
          f'{" (ring wrapped)" if wrapped else ""}; test {time.monotonic() - t_start:.1f} s')
