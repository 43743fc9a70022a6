"""The episode_recorder's bookkeeping, without ROS: which episode a message belongs to, when
an episode is complete, and how much step_feedback the recorder lost (docs/RECORDING.md).

The simulator's feedback counts each episode's steps 0, 1, 2, ... and the episodes 0, 1, 2,
...; a hole in either sequence means the recorder (or DDS) lost messages.
"""
from __future__ import annotations

import bisect

RECENT = 4096   # feedback stamps and episodes remembered (the recent ones)
STARTS = 64     # episode starts remembered


def _trim(table: dict, size: int = RECENT):
    while len(table) > size:
        del table[next(iter(table))]


class EpisodeLedger:

    def __init__(self):
        self.current_episode = None  # of the newest StepFeedback
        self.episode_starts = []     # (receive stamp, episode) of each episode's first feedback
        self.last_episode = None     # of the newest episode-tagged message
        self.feedback_stamps = {}    # StepFeedback header stamp -> episode
        self.last_feedback = None    # (episode, step) of the newest StepFeedback
        self.missed_steps = 0        # feedback steps missing inside the episodes seen
        self.missed_episodes = 0     # whole episodes of which no feedback arrived
        # Completion: the summary's step count against the last feedback step seen. The
        # topics' queues are taken in no fixed order, so a summary can come before the
        # feedback of its last steps.
        self.summary_steps = {}      # episode -> EpisodeSummary.steps
        self.feedback_step = {}      # episode -> highest StepFeedback.step seen

    def feedback(self, episode: int, step: int, stamp: int, header) -> str | None:
        """A StepFeedback received at `stamp` (ns) with header stamp `header` ((sec, nanosec)).
        Returns a warning when it shows that feedback was lost."""
        warning = self._check_loss(episode, step)
        self.last_episode = episode
        self.feedback_stamps[header] = episode
        _trim(self.feedback_stamps)
        if episode != self.current_episode:
            self.episode_starts.append((stamp, episode))
            self.episode_starts.sort()
            del self.episode_starts[:-STARTS]
        self.current_episode = episode
        self.feedback_step[episode] = max(self.feedback_step.get(episode, -1), step)
        _trim(self.feedback_step)
        return warning

    def tagged(self, episode: int):
        """Another message with an episode field (MuscleExcitation)."""
        self.last_episode = episode

    def summary(self, episode: int, steps: int):
        """An EpisodeSummary: the episode had `steps` steps."""
        self.last_episode = episode
        self.summary_steps[episode] = steps
        _trim(self.summary_steps)

    def complete(self, episode: int) -> bool:
        """Its summary and the feedback of its last step have both been seen."""
        return self.feedback_step.get(episode, -1) >= self.summary_steps.get(episode, 2**32)

    def episode_of(self, stamp: int, header) -> int | None:
        """Episode of a message without an episode field, received at `stamp`.

        1. Its header stamp equals a StepFeedback's (the simulator stamps the poses and
           markers of a step like the step's feedback): that feedback's episode.
        2. Else the episode whose first StepFeedback was received last before it.
        None: no episode number seen yet.
        """
        if header is not None and header in self.feedback_stamps:
            return self.feedback_stamps[header]
        i = bisect.bisect_right(self.episode_starts, (stamp, 2**32))
        if i:
            return self.episode_starts[i - 1][1]
        if self.episode_starts:  # before the first episode start seen: the first episode
            return self.episode_starts[0][1]
        return self.last_episode

    def _check_loss(self, episode: int, step: int) -> str | None:
        last = self.last_feedback
        self.last_feedback = (episode, step)
        before = self.missed_steps + self.missed_episodes
        if last is None or episode < last[0]:
            # the first one, or the simulator restarted: the steps of this episode before it
            # are missing from its bag (earlier episodes may predate this recorder)
            self.missed_steps += step
        elif episode == last[0]:
            self.missed_steps += max(0, step - last[1] - 1)   # a repeat (same step) is no loss
        else:
            self.missed_episodes += episode - last[0] - 1
            self.missed_steps += step                          # its steps before this one
        if self.missed_steps + self.missed_episodes == before:
            return None
        return (f'step_feedback lost before episode {episode} step {step} (so far '
                f'{self.missed_steps} steps, {self.missed_episodes} whole episodes): '
                + ('the recorder joined after the episode began' if last is None else
                   'the recorder falls behind, try a coarser split'))
