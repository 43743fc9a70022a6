"""episode_recorder under SIGINT / SIGTERM / SIGKILL: which bags survive, what is lost.

Paused runs (the fake stack stops in the middle of episode 2 and the recorder is signalled)
check bag readability exactly; streaming runs (the stack keeps publishing while the recorder
is signalled) measure the loss against the stack's own per-message log. After a SIGKILL the
bags left open are repaired with bag_recover first. Run with -s to see the figures
(docs/RECORDING.md quotes them); MUSCLE_NAF_LOSS_STEPS sets the episode length of the
streaming runs (default 20 steps).
"""
import collections
import os
import signal
import subprocess
import sys
import time

import pytest

from ros_helpers import wait_for, claim_domain_id, start_python, stop
from test_recorder_common import (bag_dirs, check_fields, fake_args, load_log,
                                  read_anyreader, read_mcap, recorder_args, wait_status)

STEPS = 5
FLUSH_WAIT_S = 1.0 + 0.5  # the recorder's flush_period (default 1 s) + its 50 ms tick, margin


def recover(run_dir):
    res = subprocess.run([sys.executable, '-m', 'muscle_naf.bag_recover', str(run_dir)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    return res.stdout


def paused_run(tmp_path, sig, storage='mcap'):
    claim_domain_id()
    out = tmp_path / 'run'
    status = tmp_path / 'status.txt'
    rec = start_python(recorder_args(out, 'sig', storage=storage))
    stack = start_python(fake_args('', 4, STEPS, pause_at='2:2', status_file=status,
                                   wait_subscribers=30, gap=0.05))
    paused = wait_status(status, 'PAUSED', timeout=60)
    if sig == signal.SIGKILL:
        # The finished episodes' bags close shortly after the next episode starts; on a loaded
        # machine that can take a while, so wait for it (what is tested is that a SIGKILL then
        # leaves them readable).
        wait_for(lambda: all((out / f'sig_ep{e:06d}' / 'metadata.yaml').exists() for e in (0, 1)),
                 30, what='the finished episodes\' bags to close')
        time.sleep(FLUSH_WAIT_S)  # the open bag's data waits at most flush_period in memory
    rec_out = stop(rec, sig)
    stop(stack)
    return out, paused, rec, rec_out


@pytest.mark.parametrize('sig', [signal.SIGTERM, signal.SIGINT], ids=['SIGTERM', 'SIGINT'])
def test_signal_mid_episode_closes_every_bag(tmp_path, sig):
    out, paused, rec, rec_out = paused_run(tmp_path, sig)
    assert rec.returncode == 0, rec_out
    assert 'Traceback' not in rec_out
    bags = bag_dirs(out)
    assert [b.name for b in bags] == ['sig_ep000000', 'sig_ep000001', 'sig_ep000002']
    totals = collections.Counter()
    for bag in bags:
        assert (bag / 'metadata.yaml').exists()
        messages = read_anyreader(bag)
        assert len(messages) == len(read_mcap(bag))
        for topic, msgtype, _t, msg in messages:
            totals[check_fields(topic, msgtype, msg, STEPS)] += 1
    expected = {k: v for k, v in paused.items() if v}
    expected['muscle_layout'] += 2  # the copies in bags 1 and 2
    # everything published before the pause (hence received before the signal) is there
    assert dict(totals) == expected
    last = read_anyreader(bags[-1])
    assert max(m.step for t, _, _, m in last if t == '/step_feedback') == 2


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_sigkill_keeps_everything_flushed(tmp_path, storage):
    """SIGKILL 1.5 s after the last message: the finished episodes' bags are closed and
    whole; the open bag has no metadata.yaml (bag_report skips it) but holds everything
    (flushed after flush_period), which bag_recover makes a bag: nothing is lost."""
    out, paused, rec, _ = paused_run(tmp_path, signal.SIGKILL, storage)
    assert rec.returncode == -signal.SIGKILL
    bags = bag_dirs(out)
    assert [b.name for b in bags] == ['sig_ep000000', 'sig_ep000001', 'sig_ep000002']
    assert not (bags[2] / 'metadata.yaml').exists()
    data = next(bags[2].glob('*.mcap' if storage == 'mcap' else '*.db3'))
    print(f'\nSIGKILL mid-episode 2 ({storage}): open bag {data.name} is '
          f'{data.stat().st_size} bytes, no metadata.yaml')
    res = subprocess.run([sys.executable, '-m', 'muscle_naf.bag_report', str(out),
                          '--out', str(tmp_path / 'rep')], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert 'skipped, no metadata.yaml' in res.stderr and 'bag_recover' in res.stderr
    rows = [r.split() for r in res.stdout.splitlines()]
    assert [int(r[0]) for r in rows if len(r) == 5 and r[0].isdigit()] == [0, 1]

    text = recover(out)
    assert text.splitlines()[-1].startswith('bag_recover: 1 bag(s) recovered'), text
    totals = collections.Counter()
    for bag in bags:
        messages = read_anyreader(bag)
        if storage == 'mcap':
            assert len(messages) == len(read_mcap(bag))
        for topic, msgtype, _t, msg in messages:
            totals[check_fields(topic, msgtype, msg, STEPS)] += 1
    expected = {k: v for k, v in paused.items() if v}
    expected['muscle_layout'] += 2  # the copies in bags 1 and 2
    assert dict(totals) == expected  # everything published before the pause
    last = read_anyreader(bags[2])
    assert max(m.step for t, _, _, m in last if t == '/step_feedback') == 2


def message_ids(messages):
    """Identify recorded messages like the stack's log: (topic, header stamp) or (topic, e, k)."""
    ids = set()
    for topic, msgtype, _t, msg in messages:
        rel = topic.rsplit('/', 1)[-1]
        if rel == 'muscle_layout':
            continue
        if rel == 'excitation_array':
            e, k = map(int, msg.layout.dim[0].label.split(':'))
            ids.add((rel, e, k))
            continue
        header = msg.markers[0].header if rel == 'muscle_markers' else msg.header
        ids.add((rel, header.stamp.sec * 10**9 + header.stamp.nanosec))
    return ids


def log_ids(entry):
    if entry['topic'] == 'excitation_array':
        return (entry['topic'], entry['episode'], entry['step'])
    return (entry['topic'], entry['stamp'])


@pytest.mark.parametrize('sig', [signal.SIGTERM, signal.SIGKILL], ids=['SIGTERM', 'SIGKILL'])
def test_loss_while_streaming(tmp_path, sig):
    claim_domain_id()
    steps = int(os.environ.get('MUSCLE_NAF_LOSS_STEPS', '20'))
    out, log, status = tmp_path / 'run', tmp_path / 'pub.jsonl', tmp_path / 'status'
    rec = start_python(recorder_args(out, 'loss'))
    stack = start_python(fake_args('', 100000, steps, period=0.002, gap=0.0, log=log,
                                   status_file=status, wait_subscribers=30))
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(bag_dirs(out) if out.exists() else []) < 4:
        time.sleep(0.05)
    time.sleep(0.5)
    t_sig = time.time_ns()
    rec_out = stop(rec, sig)
    time.sleep(0.3)
    stop(stack, timeout=30)  # after a SIGKILL its acks wait 2 s per topic: keep its log
    published = [e for e in load_log(log) if e['topic'] != 'muscle_layout']
    before = {log_ids(e): e for e in published if e['stamp'] < t_sig}
    unfinished = [b for b in bag_dirs(out) if not (b / 'metadata.yaml').exists()]
    if sig == signal.SIGKILL:
        recover(out)
    recorded = set()
    for bag in bag_dirs(out):
        recorded |= message_ids(read_anyreader(bag))
    lost = {k: v for k, v in before.items() if k not in recorded}
    old_lost = {k: v for k, v in lost.items() if v['stamp'] < t_sig - 10**9}
    after = len(recorded - set(before))
    lost_eps = sorted({v['episode'] for v in lost.values()})
    rate = len(before) / ((t_sig - published[0]['stamp']) / 1e9)
    print(f'\n{sig.name}: {len(before)} messages published before the signal '
          f'({rate:.0f} msg/s, {steps} steps/episode); lost {len(lost)} (episodes {lost_eps}), '
          f'{len(old_lost)} of them published more than 1 s before the signal; {after} '
          f'received after the signal also recorded; {len(bag_dirs(out))} bags, '
          f'{len(unfinished)} left unfinished ({[b.name for b in unfinished]}) and recovered')
    if sig == signal.SIGTERM:
        assert rec.returncode == 0, rec_out
        assert not unfinished and not lost
    else:
        # Only what was received in the last second (at most flush_period in memory, plus
        # what DDS still queued for the recorder) is lost; every bag is readable after
        # bag_recover.
        assert len(unfinished) >= 1
        assert not old_lost, sorted(old_lost.values(), key=lambda v: v['stamp'])[:10]
