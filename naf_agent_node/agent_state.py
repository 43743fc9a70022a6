"""What an agent's checkpoint holds (``NAFAgent.state_dict``) and its restore into an agent of
the same shapes. ROS-free. The envelope and the files are ``checkpoints.py``'s."""
from __future__ import annotations

import json

import numpy as np
import torch

from . import checkpoints
from .checkpoints import CheckpointError


def capture(agent, include_buffer: bool | None = None) -> dict:
    """The agent's whole state: networks, optimiser, counters, generators, noise, curriculum,
    scaling and (with include_buffer, default the config's checkpoint_buffer) the back buffers."""
    agent._settle()
    inc = agent.config.checkpoint_buffer if include_buffer is None else include_buffer
    streams = sorted(agent.noise.states)
    noise = torch.tensor(np.stack([agent.noise.states[i] for i in streams])) \
        if streams else torch.zeros(0, agent.act_dim, dtype=torch.float64)
    bounds = {k: torch.from_numpy(v.copy()) if v is not None else torch.zeros(0)
              for k, v in (('obs_low', agent.obs_low), ('obs_high', agent.obs_high))}
    st = {
        'format': checkpoints.FORMAT,
        'version': checkpoints.VERSION,
        'obs_dim': agent.obs_dim,
        'act_dim': agent.act_dim,
        'seed': agent.seed,
        'action_low': torch.from_numpy(agent.action_low.copy()),
        'action_high': torch.from_numpy(agent.action_high.copy()),
        **bounds,
        # the scaling the networks were trained with (restored as is by load: a resumed
        # run keeps it even when the config's obs_normalize changed)
        'obs_centre': torch.from_numpy(agent._obs_centre.copy()),
        'obs_inv_half': torch.from_numpy(agent._obs_inv_half.copy()),
        'config_json': agent.config.to_json(),
        'net': agent.net.state_dict(),
        'target': agent.target.state_dict(),
        'optim': agent.optim.state_dict(),
        'counters': {'total_steps': agent.total_steps, 'episodes': agent.episodes,
                     'updates': agent.updates},
        'noise_streams': streams,
        'noise': noise,
        'np_rng_json': json.dumps(agent._rng.bit_generator.state),
        'sample_rng_json': json.dumps(agent._srng.bit_generator.state),
        'curriculum_json': json.dumps(agent.curriculum.state()),
        'buffer_size': agent.replay.back.size if inc else 0,
        'buffer_pos': agent.replay.back.pos if inc else 0,
    }
    if inc:
        st['buffer'], _ = agent.replay.back.state()
        if agent.replay.back_pairs.size:
            st['bc_buffer'], st['bc_buffer_pos'] = agent.replay.back_pairs.state()
    return st


def restore(agent, st: dict, path):
    """Load `st` into `agent` (shapes must match); anything that does not fit is a
    CheckpointError naming `path`."""
    agent._settle()
    if (int(st['obs_dim']), int(st['act_dim'])) != (agent.obs_dim, agent.act_dim):
        raise CheckpointError(f'{path}: checkpoint is for obs_dim={st["obs_dim"]}, '
                              f'act_dim={st["act_dim"]}; this agent has obs_dim='
                              f'{agent.obs_dim}, act_dim={agent.act_dim}')
    try:
        has_model = any(k.startswith('model_weights.') for k in st['net'])
        if has_model != agent.net.has_model:
            raise CheckpointError(
                f'{path}: checkpoint does not fit this agent: it was saved '
                f'{"with" if has_model else "without"} the forward model of hindsight_model, '
                f'this agent has {"none" if has_model else "one"} (hindsight_model='
                f'{agent.config.hindsight_model}); load it with its own config '
                f'(NAFAgent.load(path)) or set hindsight_model to match')
        agent.net.load_state_dict(st['net'])
        agent.target.load_state_dict(st['target'])
        agent.optim.load_state_dict(st['optim'])
        if not agent.net.block_structure_ok():
            raise CheckpointError(f'{path}: network weights do not have this '
                                  f'configuration\'s block structure (different config?)')
        c = st['counters']
        agent.total_steps, agent.episodes, agent.updates = (int(c['total_steps']),
                                                         int(c['episodes']), int(c['updates']))
        if 'np_rng_json' in st:
            agent._rng.bit_generator.state = json.loads(st['np_rng_json'])
        if 'sample_rng_json' in st:
            agent._srng.bit_generator.state = json.loads(st['sample_rng_json'])
        agent.replay.streams.clear()
        agent.noise.states.clear()
        for k, sid in enumerate(st.get('noise_streams', [])):
            agent.noise.state(int(sid))[:] = st['noise'][k].numpy()
        if 'curriculum_json' in st:
            agent.curriculum.load(json.loads(st['curriculum_json']))
        centre, inv_half = st.get('obs_centre'), st.get('obs_inv_half')
        if centre is None or inv_half is None or \
                tuple(centre.shape) != (agent.obs_dim,) or \
                tuple(inv_half.shape) != (agent.obs_dim,) or \
                not (bool(torch.isfinite(centre).all()) and
                     bool(torch.isfinite(inv_half).all()) and bool((inv_half > 0).all())):
            raise CheckpointError(f'{path}: observation scaling is missing or malformed')
        agent._use_scaling(centre.numpy(), inv_half.numpy())
        size = int(st.get('buffer_size', 0))
        agent.replay.back.restore(st.get('buffer') if size else None,
                                 st.get('buffer_pos', 0), 'replay')
        # pairs are restored when both sides use them (a checkpoint without them, or pairs
        # turned on at resume, starts with an empty pair ring)
        agent.replay.back_pairs.restore(
            st.get('bc_buffer') if agent.replay.pairs_on else None,
            st.get('bc_buffer_pos', 0), 'pair')
    except CheckpointError:
        raise
    except (RuntimeError, KeyError, ValueError, TypeError, IndexError) as e:
        # torch's state_dict errors put the reason (e.g. a size mismatch) on line 2
        first = ' '.join(x.strip() for x in str(e).strip().splitlines()[:2]) \
            if str(e).strip() else type(e).__name__
        raise CheckpointError(f'{path}: checkpoint does not fit this agent: {first[:300]}'
                              ) from None
    agent._bind()
