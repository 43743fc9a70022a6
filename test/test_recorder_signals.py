"""episode_recorder under SIGINT / SIGTERM / SIGKILL: which bags survive, what is lost.

Paused runs (the fake stack stops in the middle of episode 2 and the recorder is signalled)
check bag readability exactly; streaming runs (the stack keeps publishing while the recorder
is signalled) measure the loss against the stack's own per-message log. Run with -s to see
the figures (docs/RECORDING.md quotes them); MUSCLE_NAF_LOSS_STEPS sets the episode length
of the streaming runs (default 20 steps).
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
def test_sigkill_keeps_finished_episodes(tmp_path, storage):
    out, paused, rec, _ = paused_run(tmp_path, signal.SIGKILL, storage)
    assert rec.returncode == -signal.SIGKILL
    bags = bag_dirs(out)
    assert [b.name for b in bags] == ['sig_ep000000', 'sig_ep000001', 'sig_ep000002']
    for e, bag in enumerate(bags[:2]):
        per_topic = collections.Counter()
        for topic, msgtype, _t, msg in read_anyreader(bag):
            per_topic[check_fields(topic, msgtype, msg, STEPS)] += 1
        assert per_topic['step_feedback'] == STEPS + 1 and per_topic['episode_summary'] == 1
        assert per_topic['excitation'] == STEPS
    # the open bag is lost: no metadata.yaml; the MCAP has no chunk yet, the sqlite3
    # database no committed message
    assert not (bags[2] / 'metadata.yaml').exists()
    data = next(bags[2].glob('*.mcap' if storage == 'mcap' else '*.db3'))
    rows = None
    if storage == 'sqlite3':
        import sqlite3
        with sqlite3.connect(data) as db:
            rows = db.execute('SELECT COUNT(*) FROM messages').fetchone()[0]
        assert rows == 0
    print(f'\nSIGKILL mid-episode 2 ({storage}): open bag {data.name} is '
          f'{data.stat().st_size} bytes, no metadata.yaml, messages table rows: {rows}')
    # the report skips the unfinished bag with a warning and reports the rest
    res = subprocess.run([sys.executable, '-m', 'muscle_naf.bag_report', str(out),
                          '--out', str(tmp_path / 'rep')], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert 'skipped, no metadata.yaml' in res.stderr
    rows = [r.split() for r in res.stdout.splitlines()]
    rows = [r for r in rows if len(r) == 5 and r[0].isdigit()]
    assert [int(r[0]) for r in rows] == [0, 1]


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
    stop(stack)
    published = [e for e in load_log(log) if e['topic'] != 'muscle_layout']
    before = {log_ids(e): e for e in published if e['stamp'] < t_sig}
    recorded, readable, unreadable = set(), [], []
    for bag in bag_dirs(out):
        if (bag / 'metadata.yaml').exists():
            readable.append(bag)
            recorded |= message_ids(read_anyreader(bag))
        else:
            unreadable.append(bag)
    lost = {k: v for k, v in before.items() if k not in recorded}
    after = len(recorded - set(before))
    lost_eps = sorted({v['episode'] for v in lost.values()})
    rate = len(before) / ((t_sig - published[0]['stamp']) / 1e9)
    print(f'\n{sig.name}: {len(before)} messages published before the signal '
          f'({rate:.0f} msg/s, {steps} steps/episode); lost {len(lost)} '
          f'(episodes {lost_eps}); {after} received after the signal also recorded; '
          f'{len(readable)} bags readable, {len(unreadable)} unfinished bags '
          f'({[b.name for b in unreadable]})')
    if sig == signal.SIGTERM:
        assert rec.returncode == 0, rec_out
        assert not unreadable and not lost
    else:
        # Only the newest episodes are lost: those whose bags were still open, and (on a loaded
        # machine) those still queued in DDS when the recorder died; every closed bag is whole.
        assert len(unreadable) >= 1
        first_open = min(int(b.name.rsplit('_ep', 1)[1]) for b in unreadable)
        assert all(e >= first_open for e in lost_eps), (first_open, lost_eps)
