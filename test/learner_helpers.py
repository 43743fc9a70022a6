"""Helpers shared by the learner's tests (no ROS)."""
import numpy as np


def fill(ag, steps, episode_len=10, seed=0, stream=0, learn=True):
    """steps env steps of random observations and rewards, acting with noise, episodes of
    episode_len steps; learn: one update per step."""
    rng = np.random.default_rng(seed)
    for i in range(steps):
        o = rng.uniform(-1, 1, ag.obs_dim)
        a = ag.act(o, True, stream=stream)
        ag.observe(o, a, float(rng.choice([-1.0, 0.5, 5.0])), rng.uniform(-1, 1, ag.obs_dim),
                   False, stream=stream)
        if learn:
            ag.update()
        if (i + 1) % episode_len == 0:
            ag.end_episode(stream=stream, success=False)


def back_rows(ag):
    """The back buffer's rows [s | a | r | not_done | s']."""
    return ag.replay.back.data[:ag.replay.back.size]
