"""NAF agent checkpoints: round trips, atomic hand-over, refused files, stored configs."""
import json
import os
import pickle

import numpy as np
import pytest
import torch

from naf_agent_node.agent import CheckpointError, NAFAgent
from naf_agent_node.checkpoints import read_checkpoint
from naf_agent_node.config import AgentConfig
from learner_helpers import back_rows as _rows, fill as _fill

torch.set_num_threads(1)


def test_checkpoint_round_trip_identical_actions_and_counters(tmp_path):
    cfg = AgentConfig(warmup_steps=20, batch_size=8, curriculum=True,
                      curriculum_initial_threshold=0.01)
    ag = NAFAgent(3, 5, cfg, seed=3)
    _fill(ag, 120, episode_len=15)
    o = np.array([0.1, -0.2, 0.3])
    ag.observe(o, ag.act(o, True, stream=2), 0.0, o, False, stream=2)   # stream-2 noise state
    path = ag.save(tmp_path / 'ck.pt')
    assert not [p for p in os.listdir(tmp_path) if p.endswith('.tmp')]
    torch.load(path, weights_only=True)                # loadable by the safe loader
    b = NAFAgent.load(path)
    assert (b.total_steps, b.episodes, b.updates) == (ag.total_steps, ag.episodes, ag.updates)
    assert b.success_threshold == ag.success_threshold == 0.01
    assert b.replay.back.size == ag.replay.back.size > 0
    assert b.replay.back.pos == ag.replay.back.pos and torch.equal(_rows(b), _rows(ag))
    for s in (0, 2):
        assert np.array_equal(ag.act(o, explore=False), b.act(o, explore=False))
        assert np.array_equal(ag.act(o, True, stream=s), b.act(o, True, stream=s))
    # identical learning afterwards (optimiser state, sampling RNG, noise RNG restored)
    ra, rb = ag.update(), b.update()
    assert ra == rb
    for x, y in zip(ag.net.parameters(), b.net.parameters()):
        assert torch.equal(x, y)
    # load_state in place, and the shape check
    c = NAFAgent(3, 5, cfg, seed=99)
    c.load_state(path)
    assert c.total_steps == ag.total_steps and np.array_equal(
        c.act(o, False), NAFAgent.load(path).act(o, False))
    with pytest.raises(CheckpointError, match='act_dim'):
        NAFAgent(3, 6, cfg).load_state(path)
    with pytest.raises(CheckpointError):
        NAFAgent(3, 5, AgentConfig(hidden_mu=[16, 32])).load_state(path)


class _Evil:
    def __reduce__(self):
        return (os.system, ('touch ' + str(_Evil.flag),))


def test_save_hands_over_before_replacing_once_the_new_file_is_complete(tmp_path):
    """The node keeps the replaced checkpoint as checkpoint_previous.pt in before_replace: by
    then the new file must be complete and the old one still in place."""
    ag = NAFAgent(3, 6, AgentConfig(), seed=0)
    path = tmp_path / 'c.pt'
    ag.save(path)
    old = path.read_bytes()
    ag.total_steps = 7
    seen = {}

    def hook():
        tmps = list(tmp_path.glob('c.pt.*.tmp'))
        seen['old in place'] = path.read_bytes() == old
        seen['new complete'] = len(tmps) == 1 and int(torch.load(
            tmps[0], weights_only=True)['counters']['total_steps']) == 7
    ag.save(path, before_replace=hook)
    assert seen == {'old in place': True, 'new complete': True}
    assert NAFAgent.load(path).total_steps == 7 and not list(tmp_path.glob('*.tmp'))


def test_malicious_and_foreign_checkpoints_refused(tmp_path):
    flag = tmp_path / 'pwned'
    _Evil.flag = flag
    evil = tmp_path / 'evil.pt'
    with open(evil, 'wb') as f:
        pickle.dump({'format': 'muscle_naf/naf_agent', 'x': _Evil()}, f)
    with pytest.raises(CheckpointError, match='safe loader'):
        NAFAgent.load(evil)
    assert not flag.exists()
    torch.save({'hello': torch.zeros(2)}, tmp_path / 'foreign.pt')
    with pytest.raises(CheckpointError, match='not a muscle_naf'):
        NAFAgent.load(tmp_path / 'foreign.pt')
    (tmp_path / 'junk.pt').write_bytes(b'not a checkpoint at all')
    with pytest.raises(CheckpointError):
        NAFAgent.load(tmp_path / 'junk.pt')
    with pytest.raises(CheckpointError, match='no such'):
        NAFAgent.load(tmp_path / 'missing.pt')


def test_checkpoint_of_another_version_is_refused_with_a_one_line_error(tmp_path):
    """This code reads version 2 checkpoints only: any other version, older or newer, is
    refused by name instead of being read as if it had this layout."""
    ag = NAFAgent(3, 2, AgentConfig(warmup_steps=4, batch_size=4), seed=0)
    _fill(ag, 8, episode_len=4)
    assert NAFAgent.load(ag.save(tmp_path / 'v2.pt')).total_steps == 8
    for version in (1, 3):
        st = ag.state_dict()
        st['version'] = version
        path = tmp_path / f'v{version}.pt'
        torch.save(st, path)
        for load in (NAFAgent.load, NAFAgent(3, 2, ag.config).load_state, read_checkpoint):
            with pytest.raises(CheckpointError) as e:
                load(path)
            msg = str(e.value)
            assert f'version {version}' in msg and str(path) in msg and '\n' not in msg


def _with_stored_config(ag, path, **extra):
    """ag's checkpoint with keys added to its stored config."""
    st = ag.state_dict()
    data = json.loads(st['config_json'])
    data.update(extra)
    st['config_json'] = json.dumps(data)
    torch.save(st, path)
    return path


def test_stored_config_with_retired_options_loads_only_at_the_implemented_values(tmp_path):
    ag = NAFAgent(3, 2, AgentConfig(warmup_steps=4, batch_size=4), seed=0)
    _fill(ag, 8, episode_len=4)
    o = np.array([0.1, 0.2, -0.3])
    ok = _with_stored_config(ag, tmp_path / 'ok.pt', target_update='episode', policy_average=0.0)
    b = NAFAgent.load(ok)
    assert b.config == ag.config and np.array_equal(b.act(o, False), ag.act(o, False))
    bad = _with_stored_config(ag, tmp_path / 'bad.pt', target_update='episode',
                              policy_average=0.5)
    with pytest.raises(CheckpointError) as e:
        NAFAgent.load(bad)
    msg = str(e.value)
    assert 'stored config unusable' in msg and 'policy_average' in msg and '\n' not in msg
    # a config handed to load() replaces the stored one, whatever it holds
    assert NAFAgent.load(bad, config=ag.config).total_steps == ag.total_steps
