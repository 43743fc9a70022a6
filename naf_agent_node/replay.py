"""Replay: the paper's dual buffer, with one episode buffer per stream. ROS-free.

Rows are float32 in preallocated tensors (the C++ update kernel reads the back buffers in
place, through shared memory). What a step writes goes to its stream's episode buffer; at the
episode's end the whole episode moves to the back buffer, the only one sampled (the paper's
dual buffer replay: an episode is never learned from while it runs). A discarded episode
takes its rows along. Two kinds of rows, each with its own episode buffer and back ring:
transitions [s | a | r | not_done | s'] and (achieved observation | action) pairs.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch


class Ring:
    """A fixed-capacity ring of rows (oldest overwritten), sampled uniformly."""

    def __init__(self, capacity: int, width: int):
        self.data = torch.zeros(capacity, width)
        self.np = self.data.numpy()
        self.size = 0
        self.pos = 0

    @property
    def capacity(self) -> int:
        return self.np.shape[0]

    def push(self, rows: np.ndarray):
        cap, k = self.capacity, rows.shape[0]
        if k >= cap:
            rows, k = rows[-cap:], cap
        first = min(k, cap - self.pos)
        self.np[self.pos:self.pos + first] = rows[:first]
        if first < k:
            self.np[:k - first] = rows[first:]
        self.pos, self.size = (self.pos + k) % cap, min(cap, self.size + k)

    def state(self) -> tuple[torch.Tensor, int]:
        return self.data[:self.size].clone(), self.pos

    def restore(self, rows: torch.Tensor | None, pos: int, what: str):
        """Refill from a checkpoint's rows (ValueError if they are of another width)."""
        self.data.zero_()
        self.size = self.pos = 0
        if rows is None or not rows.shape[0]:
            return
        if rows.shape[1] != self.np.shape[1]:
            raise ValueError(f'{what} rows of width {rows.shape[1]}, expected {self.np.shape[1]}')
        self.push(rows.numpy())
        if self.size == self.capacity:
            self.pos = int(pos) % self.capacity


class EpisodeBuffer:
    """One stream's running episode: rows staged until the episode ends. A buffer that fills
    up spills its oldest half to the back ring (an episode longer than the buffer is then
    partly learned from before it ends)."""

    def __init__(self, capacity: int, width: int):
        self.rows = np.zeros((capacity, width), dtype=np.float32)
        self.length = 0

    def next_row(self, spill: Callable[[np.ndarray], None]) -> np.ndarray:
        """The row to write next (spilling half the buffer through spill() if it is full)."""
        if self.length == self.rows.shape[0]:
            half = self.length // 2 or 1
            spill(self.rows[:half])
            self.rows[:self.length - half] = self.rows[half:self.length]
            self.length -= half
        row = self.rows[self.length]
        self.length += 1
        return row


class Stream:
    """The staged rows of one stream's running episode."""
    __slots__ = ('transitions', 'pairs', 'steps')

    def __init__(self, capacity: int, width: int, pair_width: int):
        self.transitions = EpisodeBuffer(capacity, width)
        self.pairs = EpisodeBuffer(capacity if pair_width else 0, pair_width)
        self.steps = 0       # env steps of the running episode (copies not counted)


class DualReplay:
    """Episode buffers per stream in front of the back rings. before_write() is called before
    anything writes a back ring (the agent lets an in-flight update finish there)."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, episode_capacity: int,
                 pairs: bool, before_write: Callable[[], None] = lambda: None):
        d, n = obs_dim, act_dim
        self.obs_dim, self.act_dim = d, n
        self.width = 2 * d + n + 2
        self.back = Ring(capacity, self.width)
        self.pairs_on = pairs
        self.back_pairs = Ring(capacity if pairs else 0, d + n)
        self.episode_capacity = episode_capacity
        self.streams: dict[int, Stream] = {}
        self._before_write = before_write

    def stream(self, index: int) -> Stream:
        s = self.streams.get(index)
        if s is None:
            s = self.streams[index] = Stream(self.episode_capacity, self.width,
                                             self.back_pairs.np.shape[1] if self.pairs_on else 0)
        return s

    def _spill_to(self, ring: Ring) -> Callable[[np.ndarray], None]:
        def spill(rows):
            self._before_write()
            ring.push(rows)
        return spill

    def add(self, stream: int, z: np.ndarray, action, reward: float, terminal: bool,
            z_next: np.ndarray):
        """Stage a transition (observations already normalised)."""
        d, n = self.obs_dim, self.act_dim
        row = self.stream(stream).transitions.next_row(self._spill_to(self.back))
        row[:d] = z
        row[d:d + n] = action
        row[d + n] = reward
        row[d + n + 1] = 0.0 if terminal else 1.0
        row[d + n + 2:] = z_next

    def add_pair(self, stream: int, z_achieved: np.ndarray, action_unit: np.ndarray):
        """Stage an (achieved observation, action) pair (both normalised)."""
        if not self.pairs_on:
            return
        row = self.stream(stream).pairs.next_row(self._spill_to(self.back_pairs))
        row[:self.obs_dim] = z_achieved
        row[self.obs_dim:] = action_unit

    def end_episode(self, stream: int):
        """Move the stream's episode to the back rings (the caller has let updates finish)."""
        s = self.stream(stream)
        for buf, ring in ((s.transitions, self.back), (s.pairs, self.back_pairs)):
            if buf.length:
                ring.push(buf.rows[:buf.length])
        self.discard(stream)

    def discard(self, stream: int):
        s = self.stream(stream)
        s.transitions.length = s.pairs.length = s.steps = 0

    def sample(self, rng: np.random.Generator, batch: int) -> tuple[np.ndarray, np.ndarray | None]:
        """Row indices of a batch of transitions, and of a batch of pairs (None: no pairs, or
        fewer than a batch yet)."""
        idx = rng.integers(0, self.back.size, batch)
        pair_idx = None
        if self.pairs_on and self.back_pairs.size >= batch:
            pair_idx = rng.integers(0, self.back_pairs.size, batch)
        return idx, pair_idx
