"""The episode driver (naf_agent_node.episode) without ROS: a real NAFAgent, synthetic reports."""
import dataclasses

import numpy as np
import pytest

from naf_agent_node.agent import NAFAgent
from naf_agent_node.config import AgentConfig
from naf_agent_node.episode import (ACT, END, EVALUATION_DONE, NOTHING, RESEND, TRAINING_DONE,
                                    EpisodeDriver, StepReport)

ACT_DIM = 4
LEARNING_CALLS = ('observe', 'observe_relabelled', 'observe_achieved', 'end_episode')


class Spy:
    """The agent, with a log of the calls the driver makes (name, args, kwargs)."""

    def __init__(self, agent):
        self.__dict__['_agent'] = agent
        self.__dict__['calls'] = []

    def __getattr__(self, name):
        value = getattr(self._agent, name)
        if not callable(value):
            return value

        def call(*args, **kwargs):
            self.calls.append((name, args, kwargs))
            return value(*args, **kwargs)
        return call

    def names(self, only=LEARNING_CALLS):
        return [c[0] for c in self.calls if c[0] in only]

    def clear(self):
        self.calls.clear()


def make(mode='train', streams=1, train_steps=0, eval_episodes=0, **config):
    cfg = AgentConfig(**{**dict(hindsight=True, hindsight_future=2, warmup_steps=0, batch_size=4,
                                buffer_capacity=1000, episode_buffer_capacity=100,
                                backward='autograd'), **config})
    agent = Spy(NAFAgent(3, ACT_DIM, cfg, seed=0, obs_low=-np.ones(3), obs_high=np.ones(3)))
    events = []
    driver = EpisodeDriver(agent, mode=mode, seed=0, streams=streams, train_steps=train_steps,
                           eval_episodes=eval_episodes,
                           info=lambda text: events.append(('info', text)),
                           warn=lambda text: events.append(('warning', text)))
    relabelled = []

    def relabel(point_mass, step, goal=None, previous_point_mass=None):
        relabelled.append((np.array(point_mass), step, goal, previous_point_mass))
        target = np.asarray(point_mass if goal is None else goal, dtype=np.float32)
        return target, (5.0 if goal is None else -1.0), goal is None
    for i in range(streams):
        driver.configure(i, relabel, success_threshold=0.005)
    return driver, agent, events, relabelled


def target(episode):
    return np.array([0.1 * (episode % 7), 0.0, -0.2], dtype=np.float32)


def report(episode, step, end=False, success=None, distance=0.01, truncated=False):
    """Step `step` of `episode`: the point mass at x = step / 100; `end` ends the episode
    (terminal, unless truncated)."""
    terminal = end and not truncated
    return StepReport(episode, step, target(episode), np.array([step / 100, 0.0, 0.0]),
                      reward=0.0 if step == 0 else 1.0 / step, terminal=terminal,
                      truncated=end and truncated, distance=distance,
                      success=terminal if success is None else success)


def play(driver, episode, steps, stream=0, start=0, finish=True, **end_kw):
    """Reports start..steps of an episode through handle() (the last one ends it if finish);
    the outcomes."""
    return [driver.handle(stream, report(episode, k, end=finish and k == steps, **end_kw))
            for k in range(start, steps + 1)]


def test_a_normal_episode_learns_its_steps_their_copies_and_the_future_copies():
    driver, agent, _, relabelled = make()
    outs = play(driver, 0, 3)
    assert [o.kind for o in outs] == [ACT, ACT, ACT, END]
    # per step: the step, its 'final' copy, the pair; at the end k (s - 1) 'future' copies
    assert agent.names() == ['observe', 'observe_relabelled', 'observe_achieved'] * 3 + \
        ['observe_relabelled'] * (2 * 2) + ['end_episode']
    observes = [c for c in agent.calls if c[0] == 'observe']
    acted = [o.action for o in outs[:3]]
    for (_, (obs, action, reward, next_obs, terminal, stream), _), a, k in \
            zip(observes, acted, (1, 2, 3)):
        assert np.array_equal(obs, target(0)) and np.array_equal(next_obs, target(0))
        assert np.array_equal(action, a) and reward == pytest.approx(1.0 / k)
        assert terminal == (k == 3) and stream == 0
    # the future copies relabel step t with a position reached at a later step
    final, future = relabelled[:3], relabelled[3:]
    assert [(p[0], step, goal) for p, step, goal, _ in final] == [(0.01, 1, None), (0.02, 2, None),
                                                                  (0.03, 3, None)]
    assert len(future) == 4
    for p, step, goal, previous in future:
        assert goal is not None and goal[0] > p[0] and previous[0] == pytest.approx(p[0] - 0.01)
    end = outs[-1].end
    assert (end.episode, end.steps, end.success, end.mode, end.learned, end.phase) == \
        (0, 3, True, 'train', True, None)
    assert end.total_reward == pytest.approx(1 + 1 / 2 + 1 / 3)
    assert agent.total_steps == 3 and agent.episodes == 1 and agent.episode_length(0) == 0
    assert [c[1:] for c in agent.calls if c[0] == 'end_episode'] == [((0,), {'success': True})]


def test_record_at_the_end_makes_the_future_copies_and_leaves_end_episode_to_the_caller():
    """The trainer's pipeline: record (episode buffer only) runs while an update is in
    flight; end_episode (back buffer, target) comes after update_end."""
    driver, agent, _, _ = make()
    for k in range(3):
        assert driver.record(0, report(0, k)) == ACT
        driver.act(0)
    assert driver.record(0, report(0, 3, end=True)) == END
    assert agent.names()[-1] == 'observe_relabelled' and 'end_episode' not in agent.names()
    assert agent.episodes == 0 and agent.episode_length(0) == 3
    end = driver.end_episode(0)
    assert agent.names()[-1] == 'end_episode' and agent.episodes == 1 and end.steps == 3


def test_without_hindsight_only_the_steps_are_learned():
    driver, agent, _, relabelled = make(hindsight=False)
    play(driver, 0, 3)
    assert agent.names() == ['observe'] * 3 + ['end_episode'] and not relabelled


def test_a_duplicate_report_resends_the_cached_action_and_learns_nothing():
    driver, agent, _, _ = make()
    assert driver.handle(0, report(0, 0)).kind == ACT
    first = driver.handle(0, report(0, 1))
    assert first.kind == ACT
    agent.clear()
    again = driver.handle(0, report(0, 1))
    assert again.kind == RESEND and np.array_equal(again.action, first.action)
    assert agent.calls == [] and agent.total_steps == 1 and driver.steps_acted == 2
    # the next step is learned once
    assert driver.handle(0, report(0, 2)).kind == ACT and agent.total_steps == 2
    # a repeated terminal report: nothing to resend (the episode is over), nothing learned
    assert driver.handle(0, report(0, 3, end=True)).kind == END
    agent.clear()
    assert driver.handle(0, report(0, 3, end=True)).kind == NOTHING
    assert agent.calls == [] and agent.episodes == 1


def test_a_duplicate_is_recognised_when_the_observation_changes_every_step():
    """A tracking stream's observation changes at every step: a repeat of step k is
    recognised by step k's own observation, not step 0's."""
    driver, agent, _, _ = make(hindsight=False)

    def moving(episode, step, end=False):
        r = report(episode, step, end=end)
        return dataclasses.replace(r, target=r.target + np.float32(0.01 * step))
    assert driver.handle(0, moving(0, 0)).kind == ACT
    first = driver.handle(0, moving(0, 1))
    agent.clear()
    again = driver.handle(0, moving(0, 1))
    assert again.kind == RESEND and np.array_equal(again.action, first.action)
    assert agent.calls == [] and agent.total_steps == 1
    assert driver.handle(0, moving(0, 2)).kind == ACT and agent.total_steps == 2


def test_a_stale_report_is_ignored():
    driver, agent, _, _ = make()
    play(driver, 0, 2, finish=False)  # steps 0..2, still running
    agent.clear()
    assert driver.handle(0, report(0, 1)).kind == NOTHING
    assert agent.calls == [] and driver.faults['episodes_discarded'] == 0
    assert driver.handle(0, report(0, 3, end=True)).kind == END   # the episode goes on


def test_a_restarted_simulator_discards_the_partial_episode_and_is_counted():
    driver, agent, events, _ = make()
    play(driver, 5, 2, finish=False)                 # two steps of episode 5 learned
    assert agent.episode_length(0) == 2
    out = driver.handle(0, report(0, 0))          # the simulator counts from 0 again
    assert out.kind == ACT
    assert driver.faults['simulator_restarts'] == 1
    assert driver.faults['episodes_discarded'] == 1 and driver.faults['steps_discarded'] == 2
    assert agent.episode_length(0) == 0 and 'discard_episode' in agent.names(('discard_episode',))
    assert any('discarded the partial episode 5' in t and 'restarted' in t for _, t in events)
    # the new episode is learned whole, without the discarded steps or their future copies
    agent.clear()
    outs = play(driver, 0, 2, start=1)
    assert outs[-1].kind == END and outs[-1].end.steps == 2 and agent.episodes == 1
    assert agent.names().count('observe') == 2 and agent.names().count('observe_relabelled') == 4


def test_a_next_episode_before_the_end_arrived_discards_without_counting_a_restart():
    driver, agent, _, _ = make()
    play(driver, 3, 2, finish=False)
    assert driver.handle(0, report(4, 0)).kind == ACT
    assert driver.faults['simulator_restarts'] == 0 and driver.faults['episodes_discarded'] == 1


def test_out_of_order_reports_are_played_passive_and_learning_resumes_at_the_next_step_0():
    driver, agent, events, _ = make()
    # joined mid-episode: answered, not learned from, no summary at its end
    outs = [driver.handle(0, report(2, 3)), driver.handle(0, report(2, 4)),
            driver.handle(0, report(2, 5, end=True))]
    assert [o.kind for o in outs] == [ACT, ACT, NOTHING]
    assert agent.names() == [] and agent.total_steps == 0 and driver.faults['episodes_discarded'] == 0
    # the next episode is learned again
    outs = play(driver, 3, 2)
    assert outs[-1].kind == END and agent.names().count('observe') == 2 and agent.episodes == 1
    # a gap inside a learned episode: the partial episode is discarded, the rest passive
    play(driver, 4, 2, finish=False)
    agent.clear()
    assert driver.handle(0, report(4, 4)).kind == ACT
    assert driver.faults['episodes_discarded'] == 1 and driver.faults['steps_discarded'] == 2
    assert driver.handle(0, report(4, 5)).kind == ACT
    assert driver.handle(0, report(4, 6, end=True)).kind == NOTHING
    assert agent.names() == [] and agent.episodes == 1
    assert any('came out of order' in t for _, t in events)
    outs = play(driver, 5, 1)
    assert outs[-1].kind == END and agent.names() == ['observe', 'observe_relabelled',
                                                      'observe_achieved', 'end_episode']


def test_a_simulator_timeout_discards_the_partial_episode_and_times_the_recovery():
    driver, agent, events, _ = make()
    driver.heard(0, 100.0)
    play(driver, 1, 3, finish=False)
    assert driver.check_timeouts(104.0, timeout=5.0) == []
    assert driver.check_timeouts(105.5, timeout=5.0) == [0]
    assert driver.faults['simulator_timeouts'] == 1
    assert driver.faults['episodes_discarded'] == 1 and driver.faults['steps_discarded'] == 3
    assert agent.episode_length(0) == 0
    assert driver.check_timeouts(200.0, timeout=5.0) == []      # declared gone once
    assert driver.heard(0, 107.5) == pytest.approx(2.0)
    assert driver.faults['recovery_s'] == [2.0]
    assert [level for level, t in events if 'considered gone' in t or 'is back' in t] == \
        ['warning', 'info']
    # the state was reset: a report of the old episode is not a duplicate to answer
    assert driver.handle(0, report(1, 3)).kind == ACT and agent.total_steps == 3
    assert driver.faults['episodes_discarded'] == 1


def test_evaluation_after_training_skips_the_running_episode_and_stale_successes():
    driver, agent, _, _ = make(train_steps=4, eval_episodes=2, curriculum=True)
    agent.set_success_threshold(0.02)
    outs = play(driver, 0, 2)
    assert outs[-1].end.phase is None and not driver.evaluating
    assert list(driver.recent) == [(0.01, True)]
    outs = play(driver, 1, 2)                     # total_steps reaches 4
    assert outs[-1].end.phase == TRAINING_DONE and outs[-1].end.mode == 'train'
    assert not driver.recent                      # the evaluation's figures start afresh
    assert driver.evaluating and not driver.finished and not driver.learning
    agent.clear()
    # the episode the simulator already started under the curriculum's threshold: skipped
    # (even though, within 5 mm, it would count)
    outs = play(driver, 2, 2, distance=0.004)
    assert outs[-1].end.mode == 'evaluate' and not outs[-1].end.learned
    assert driver.eval_skipped == 1 and driver.eval_distances == []
    # a success farther than the layout's 5 mm: scored with the old threshold, skipped
    outs = play(driver, 3, 1, distance=0.012)
    assert driver.eval_skipped == 2 and driver.eval_distances == []
    # counted: a success within 5 mm and a truncated miss
    outs = play(driver, 4, 1, distance=0.004)
    assert outs[-1].end.phase is None and driver.eval_distances == [0.004]
    outs = play(driver, 5, 3, distance=0.03, truncated=True)
    assert outs[-1].end.phase == EVALUATION_DONE and driver.finished
    assert driver.eval_distances == [0.004, 0.03] and driver.eval_successes == [True, False]
    stats = driver.evaluation_summary()
    assert stats['n'] == 2 and stats['success_rate'] == 0.5 and stats['skipped_episodes'] == 2
    # greedy, nothing learned while evaluating; nothing at all once finished
    assert agent.names() == [] and agent.total_steps == 4
    assert {c[2]['explore'] for c in agent.calls if c[0] == 'act'} == {False}
    assert driver.handle(0, report(6, 0)).kind == NOTHING


def test_without_a_curriculum_threshold_the_running_episode_is_counted():
    driver, agent, _, _ = make(train_steps=2, eval_episodes=1)
    assert agent.success_threshold is None
    assert play(driver, 0, 2)[-1].end.phase == TRAINING_DONE
    assert play(driver, 1, 1, distance=0.003)[-1].end.phase == EVALUATION_DONE
    assert driver.eval_skipped == 0 and driver.eval_distances == [0.003]


def test_training_without_evaluation_finishes_at_train_steps():
    driver, agent, _, _ = make(train_steps=3, eval_episodes=0)
    assert play(driver, 0, 2)[-1].end.phase is None and not driver.finished
    assert play(driver, 1, 2)[-1].end.phase == TRAINING_DONE and driver.finished
    assert driver.handle(0, report(2, 0)).kind == NOTHING


def test_evaluate_mode_never_learns_and_stops_at_eval_episodes():
    driver, agent, _, _ = make(mode='evaluate', eval_episodes=2)
    play(driver, 0, 2, finish=False)
    assert driver.handle(0, report(0, 0)).kind == ACT     # a restart: nothing to discard
    assert driver.faults['episodes_discarded'] == 0
    ends = [play(driver, e, 2, distance=0.003)[-1].end for e in (1, 2)]
    assert [e.phase for e in ends] == [None, EVALUATION_DONE] and driver.finished
    assert all(e.mode == 'evaluate' and not e.learned for e in ends)
    assert agent.names(LEARNING_CALLS + ('discard_episode',)) == [] and agent.total_steps == 0


def test_act_mode_never_learns_and_never_finishes():
    driver, agent, _, _ = make(mode='act', train_steps=1, eval_episodes=1)
    ends = [play(driver, e, 2)[-1].end for e in range(3)]
    assert [e.mode for e in ends] == ['act'] * 3 and not any(e.learned for e in ends)
    assert all(e.phase is None for e in ends) and not driver.finished
    assert driver.eval_distances == [] and agent.names() == [] and agent.total_steps == 0
    assert {c[2]['explore'] for c in agent.calls if c[0] == 'act'} == {False}
    assert driver.steps_acted == 6


def test_streams_keep_their_episodes_apart():
    driver, agent, _, _ = make(streams=2)
    driver.handle(0, report(0, 0))
    driver.handle(1, report(7, 0))
    driver.handle(0, report(0, 1))
    assert driver.handle(1, report(7, 1)).kind == ACT
    assert agent.episode_length(0) == 1 and agent.episode_length(1) == 1
    driver.handle(1, report(0, 0))                 # stream 1 restarts; stream 0 goes on
    assert agent.episode_length(0) == 1 and agent.episode_length(1) == 0
    assert driver.handle(0, report(0, 2, end=True)).kind == END and agent.episodes == 1


def test_a_lost_last_report_is_taken_from_the_copy_the_next_step_0_carries():
    driver, agent, _, _ = make()
    for k in range(3):                                  # steps 0..2 of episode 0; 3 is lost
        assert driver.handle(0, report(0, k)).kind == ACT
    copy = report(0, 3, end=True)
    out = driver.close_from_copy(0, dataclasses.replace(copy, target=None))  # as the node has it
    assert out.kind == END and (out.end.episode, out.end.steps, out.end.success) == (0, 3, True)
    assert driver.close_from_copy(0, copy) is None      # once only: the episode is closed
    assert driver.handle(0, report(1, 0)).kind == ACT   # the next episode goes on
    assert agent.episodes == 1 and driver.faults['episodes_discarded'] == 0
