"""The lock-step episode driver: what one agent does with the step reports of its streams.

ROS-free. A stream is one simulator (or env) the agent drives; it reports StepReport(e, k)
and expects an action tagged (e, k) in answer, until step k + 1 ends the episode. The driver
decides, per report, what the caller does next (EpisodeDriver.handle, or its phases apart):

- NOTHING: a stale report, the end of an episode not learned from, or the run is finished;
- RESEND:  the report came again (the answer was lost): send the cached action again; nothing
  is learned twice;
- ACT:     answer with a new action (EpisodeDriver.act);
- END:     a learned or evaluated episode ended (EpisodeDriver.end_episode: its summary).

Step 0 starts an episode; one with an episode number <= the running one's is a restarted
simulator (counted). A report out of order (this agent joined mid-episode, or something else
advanced the simulator) discards the partial episode, and the rest of it is played
'passive': answered, not learned from, until the next step 0. A discarded episode never
reaches the replay buffer (NAFAgent.discard_episode drops its copies and pairs with it).

Learning a step: NAFAgent.observe, then with config.hindsight its copy relabelled with the
position the point mass reached (observe_relabelled) and the (position, action) pair
(observe_achieved); with hindsight_future, at the episode's end, its 'future' copies
(naf_agent_node.hindsight). relabel(point_mass, step, goal=None, previous_point_mass=None)
-> (obs, reward, terminal) is the stream's rule (the env's MuscleEnv.relabel, or the
layout's task.hindsight_observation in the node).

A tracking stream's goal is a path, not a point: its rule is relabel_path(states) -> the
observations of steps 0..K-1 with the path the point mass took as the reference (the env's
TrackingEnv.relabel_path; states: each report's `state`, steps 0..K). At the episode's end each
step's (relabelled observation, action) becomes a pair of hindsight_bc: "from this state, this
excitation leads along there".

Phases: mode 'train' learns with exploration; after train_steps (if > 0) it evaluates
eval_episodes episodes greedily (or finishes if 0), not counting the episode each stream
was already playing under a curriculum threshold, nor a success farther than the layout's
threshold (the new threshold reached that simulator late). Mode 'evaluate' evaluates from
the start; 'act' drives greedily and never finishes.
"""
from __future__ import annotations

import collections
import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .hindsight import FutureRelabeller

NOTHING, RESEND, ACT, END = 'nothing', 'resend', 'act', 'end'
TRAINING_DONE, EVALUATION_DONE = 'training_done', 'evaluation_done'
MODES = ('train', 'evaluate', 'act')
PATHS_KEPT = 8    # evaluation episodes whose point-mass path is kept (for a plot)


@dataclass
class StepReport:
    """One report of a stream: step `step` of episode `episode` (step 0: its start)."""
    episode: int
    step: int
    target: np.ndarray                 # the observation (the episode's target)
    point_mass: np.ndarray | None = None
    reward: float = 0.0                # of the step that led here (0 at step 0)
    terminal: bool = False
    truncated: bool = False
    distance: float = math.nan
    success: bool | None = None        # None: not known (NAFAgent.end_episode then skips it)
    state: dict | None = None          # what the stream's relabel_path reads (tracking)


@dataclass
class EpisodeEnd:
    """The summary of an episode that ended, and the phase change it caused."""
    stream: int
    name: str
    episode: int
    steps: int
    total_reward: float
    final_distance: float
    success: bool | None
    mode: str                          # 'train', 'evaluate' or 'act': what the episode was
    total_steps: int                   # the agent's, after the episode
    learned: bool                      # the agent learned from it (NAFAgent.end_episode ran)
    phase: str | None = None           # TRAINING_DONE or EVALUATION_DONE, else None


@dataclass
class Outcome:
    kind: str                          # NOTHING, RESEND, ACT or END
    action: np.ndarray | None = None   # RESEND, ACT
    end: EpisodeEnd | None = None      # END


@dataclass
class _Stream:
    index: int
    name: str
    relabel: Callable | None = None
    relabel_path: Callable | None = None      # tracking streams (module doc)
    success_threshold: float | None = None   # the layout's own d_thres (evaluation)
    configured: bool = False
    episode: int = -1                  # episode being played, -1 before the first
    step: int = -1                     # last step answered
    obs: np.ndarray | None = None      # None: no episode being played
    target: np.ndarray | None = None   # the episode's target (step 0's observation)
    last_obs: np.ndarray | None = None  # the observation of the last report taken (a repeat
                                        # of that report is recognised by it)
    point_mass: np.ndarray | None = None
    action: np.ndarray | None = None
    sent: tuple | None = None          # (episode, step) the cached action answers
    total_reward: float = 0.0
    passive: bool = False              # joined mid-episode: answered, not learned from
    skip_eval_episode: bool = False    # started under the curriculum threshold
    ended: StepReport | None = None    # the last report of the episode END announced
    future: FutureRelabeller | None = None
    states: list | None = None         # relabel_path: the episode's states, steps 0..k
    actions: list | None = None        # relabel_path: the actions of steps 0..k-1
    path: list | None = None           # evaluation: the point mass's positions this episode
    last_heard: float | None = None
    lost_since: float | None = None


class EpisodeDriver:
    """One agent's lock-step bookkeeping over its streams (see the module's doc)."""

    def __init__(self, agent=None, config=None, mode: str = 'train', seed: int = 0,
                 streams=1, train_steps: int = 0, eval_episodes: int = 0,
                 info: Callable[[str], None] | None = None,
                 warn: Callable[[str], None] | None = None):
        """agent: a NAFAgent, or None until one exists (set .agent). config: the AgentConfig
        deciding hindsight (default agent.config). streams: a count or the streams' names.
        info, warn: where events go (a simulator back; discards, timeouts)."""
        if mode not in MODES:
            raise ValueError(f'mode {mode!r}: expected one of {MODES}')
        self.agent, self._config = agent, config
        self.mode, self.seed = mode, int(seed)
        self.train_steps, self.eval_episodes = int(train_steps), int(eval_episodes)
        names = [str(i) for i in range(streams)] if isinstance(streams, int) else list(streams)
        self.streams = [_Stream(i, n) for i, n in enumerate(names)]
        self.info = info or (lambda text: None)
        self.warn = warn or (lambda text: None)
        self.evaluating = mode == 'evaluate'
        self.finished = False
        self.eval_distances: list[float] = []
        self.eval_successes: list[bool] = []
        self.eval_skipped = 0
        self.eval_paths: list[tuple] = []  # (target, positions) of the first PATHS_KEPT episodes
        self.recent = collections.deque(maxlen=100)   # (final distance, success) of this phase
        self.steps_acted = 0
        self.faults = {'episodes_discarded': 0, 'steps_discarded': 0, 'simulator_timeouts': 0,
                       'simulator_restarts': 0, 'recovery_s': []}

    @property
    def config(self):
        return self._config if self._config is not None else self.agent.config

    @property
    def learning(self) -> bool:
        return self.mode == 'train' and not self.evaluating

    @property
    def phase(self) -> str:
        return 'evaluate' if self.evaluating else self.mode

    def configure(self, stream: int, relabel: Callable | None = None,
                  success_threshold: float | None = None, relabel_path: Callable | None = None):
        """The stream's relabelling rule (a reaching stream's relabel, or a tracking stream's
        relabel_path) and its layout's own success threshold."""
        s = self.streams[stream]
        s.relabel, s.relabel_path = relabel, relabel_path
        s.success_threshold, s.configured = success_threshold, True

    # --- the phases of a report ---------------------------------------------------------
    def handle(self, stream: int, report: StepReport) -> Outcome:
        """record, then end_episode or act: all a message-driven caller needs."""
        kind = self.record(stream, report)
        if kind == ACT:
            return Outcome(ACT, action=self.act(stream))
        if kind == END:
            return Outcome(END, end=self.end_episode(stream))
        if kind == RESEND:
            return Outcome(RESEND, action=self.streams[stream].action)
        return Outcome(NOTHING)

    def close_from_copy(self, stream: int, ended: StepReport) -> Outcome | None:
        """A step 0 may carry a copy of the previous episode's last step (the ROS simulator's
        StepFeedback.ended_*). If that step is the one this stream waits for (its own report
        was lost), take it: the episode ends as if the report had arrived. None otherwise."""
        s = self.streams[stream]
        if s.obs is None or (s.episode, s.step) != (ended.episode, ended.step - 1):
            return None
        return self.handle(stream, dataclasses.replace(ended, target=s.target))

    def record(self, stream: int, r: StepReport) -> str:
        """Take a report: the stream's bookkeeping and, when it is the next step of a learned
        episode, learning it (with the 'future' copies at the episode's end). Touches no
        update in flight (NAFAgent.update_begin): observe* only write the episode buffer."""
        s = self.streams[stream]
        if self.finished:
            return NOTHING
        if r.episode == s.episode and r.step == s.step and \
                (s.last_obs is None or np.array_equal(r.target, s.last_obs)):
            return RESEND if s.sent == (r.episode, r.step) else NOTHING
        s.last_obs = r.target
        ends = bool(r.terminal or r.truncated)
        if r.step == 0:
            # Any step 0 starts an episode: the next one, one after a reset, or episode 0
            # of a restarted simulator (whose count starts again at 0).
            if s.obs is not None:
                restarted = r.episode <= s.episode
                if restarted:
                    self.faults['simulator_restarts'] += 1
                self.discard(stream, 'the simulator restarted' if restarted
                             else f'episode {r.episode} started before its end arrived')
            s.episode, s.total_reward, s.target, s.passive = r.episode, 0.0, r.target, False
            s.states, s.actions = [r.state], []
        elif r.episode == s.episode and r.step < s.step:
            return NOTHING    # stale
        elif r.episode == s.episode and r.step == s.step + 1 and s.obs is not None:
            if s.passive:
                if ends:
                    s.obs, s.step, s.passive = None, r.step, False
                    return NOTHING
            else:
                s.total_reward += r.reward
                if self.learning:
                    self._learn(s, r)
                if ends:
                    if self.learning and self.config.hindsight:
                        self._future_copies(s)
                    s.obs, s.step, s.ended = None, r.step, r
                    return END
        else:
            # Joined mid-episode or a gap: the simulator waits for an answer, so play the
            # episode out without learning from it, and learn again from the next step 0.
            if s.obs is not None:
                self.discard(stream, f'step {r.step} of episode {r.episode} came out of order')
            if ends:
                s.obs, s.episode, s.step = None, r.episode, r.step
                return NOTHING
            s.episode, s.target, s.passive = r.episode, r.target, True
        s.step, s.obs, s.point_mass = r.step, r.target, r.point_mass
        if self.evaluating and len(self.eval_paths) < PATHS_KEPT and r.point_mass is not None:
            if r.step == 0 or s.path is None:
                s.path = []
            s.path.append(r.point_mass)
        return ACT

    def act(self, stream: int) -> np.ndarray:
        """The action answering the stream's last report (exploring while learning); cached
        for a RESEND."""
        s = self.streams[stream]
        s.action = self.agent.act(s.obs, explore=self.learning, stream=stream)
        s.sent = (s.episode, s.step)
        self.steps_acted += 1
        return s.action

    def end_episode(self, stream: int) -> EpisodeEnd:
        """After record() returned END: the episode into the replay (if learned), its summary,
        and the evaluation's bookkeeping and phase changes."""
        s = self.streams[stream]
        r, s.ended = s.ended, None
        agent, learning = self.agent, self.learning
        if learning:
            agent.end_episode(stream, success=None if r.success is None else bool(r.success))
        end = EpisodeEnd(stream, s.name, r.episode, r.step, float(s.total_reward),
                         float(r.distance), r.success, self.phase, int(agent.total_steps),
                         learned=learning)
        self.recent.append((end.final_distance, bool(r.success)))
        # A success farther than the layout's d_thres was scored with an old (curriculum)
        # threshold that reached the simulator late: not an evaluation episode.
        stale = self.evaluating and s.success_threshold is not None and bool(r.terminal) and \
            r.distance > s.success_threshold * (1 + 1e-6) + 1e-9
        if self.evaluating and (s.skip_eval_episode or stale):
            s.skip_eval_episode = False
            self.eval_skipped += 1
        elif self.evaluating:
            self.eval_distances.append(float(r.distance))
            self.eval_successes.append(bool(r.success))
            if s.path and r.point_mass is not None and len(self.eval_paths) < PATHS_KEPT:
                self.eval_paths.append((s.target, s.path + [r.point_mass]))
            s.path = None
            if len(self.eval_distances) >= self.eval_episodes:
                self.finished, end.phase = True, EVALUATION_DONE
        elif learning and self.train_steps and agent.total_steps >= self.train_steps:
            end.phase = TRAINING_DONE
            if self.eval_episodes > 0:
                self.evaluating = True
                self.recent.clear()
                if agent.success_threshold is not None:
                    # every stream is already playing an episode under the curriculum's
                    # threshold; the layout's applies from the next one
                    for o in self.streams:
                        o.skip_eval_episode = o.configured
            else:
                self.finished = True
        return end

    def evaluation_summary(self) -> dict:
        """The evaluation's final distances summarised (success within the first stream's
        layout threshold), with the episodes not counted."""
        from .evaluation import summarize_final_distances
        stats = summarize_final_distances(self.eval_distances, self.streams[0].success_threshold)
        stats['skipped_episodes'] = self.eval_skipped
        return stats

    def _learn(self, s: _Stream, r: StepReport):
        agent = self.agent
        agent.observe(s.obs, s.action, r.reward, r.target, bool(r.terminal), s.index)
        if not self.config.hindsight:
            return
        if s.relabel_path is not None:
            s.states.append(r.state)
            s.actions.append(s.action)
            return
        h_obs, h_r, h_terminal = s.relabel(r.point_mass, r.step)
        agent.observe_relabelled(h_obs, s.action, h_r, h_obs, h_terminal, s.index)
        agent.observe_achieved(h_obs, s.action, s.index)
        k = self.config.hindsight_future
        if k:
            if s.future is None:
                s.future = FutureRelabeller(k, seed=self.seed)
            s.future.add(s.action, s.point_mass, r.point_mass, r.step)

    def _future_copies(self, s: _Stream):
        if s.relabel_path is not None:
            for obs, action in zip(s.relabel_path(s.states), s.actions):
                self.agent.observe_achieved(obs, action, s.index)
            s.states, s.actions = None, None
            return
        if s.future is None or not s.future.steps:
            return
        agent = self.agent
        for h_obs, a, h_r, h_terminal in s.future.relabelled(s.relabel, agent.episodes):
            agent.observe_relabelled(h_obs, a, h_r, h_obs, h_terminal, s.index)

    # --- losing episodes ----------------------------------------------------------------
    def discard(self, stream: int, why: str):
        """Drop the stream's partial episode (it never reaches the replay); counted."""
        s = self.streams[stream]
        if self.learning and self.agent is not None:
            lost = self.agent.episode_length(stream)
            self.agent.discard_episode(stream)
            if s.future is not None:
                s.future.clear()
            if lost:
                self.faults['episodes_discarded'] += 1
                self.faults['steps_discarded'] += lost
                self.warn(f"discarded the partial episode {s.episode} of '{s.name}' "
                          f'({lost} steps): {why}')
        s.obs = None

    def stop(self, stream: int = 0):
        """The run ends: drop the stream's unfinished episode (not a fault)."""
        s = self.streams[stream]
        if self.agent is not None:
            self.agent.discard_episode(stream)
        if s.future is not None:
            s.future.clear()
        s.obs = None

    def heard(self, stream: int, now: float) -> float | None:
        """The stream sent something at (monotonic) time now; returns the seconds since it
        was declared gone if it was, else None."""
        s = self.streams[stream]
        s.last_heard = now
        if s.lost_since is None:
            return None
        back, s.lost_since = now - s.lost_since, None
        self.faults['recovery_s'].append(round(back, 3))
        self.info(f"simulator '{s.name}' is back ({back:.2f} s after it was declared gone)")
        return back

    def check_timeouts(self, now: float, timeout: float) -> list[int]:
        """Streams silent for timeout s are gone (killed, hung, network): their partial
        episodes are discarded and their state reset, so whatever comes next (the same
        simulator, or a restarted one counting from episode 0) starts cleanly."""
        gone = []
        for s in self.streams:
            if s.lost_since is None and s.episode >= 0 and s.last_heard is not None \
                    and now - s.last_heard > timeout:
                self.warn(f"no feedback from '{s.name}' for {timeout} s: "
                          'simulator considered gone')
                self.faults['simulator_timeouts'] += 1
                self.discard(s.index, 'simulator timeout')
                s.episode, s.step, s.target, s.sent = -1, -1, None, None
                s.lost_since = now
                gone.append(s.index)
        return gone
