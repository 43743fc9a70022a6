"""Repair bags that were never closed (recorder killed: SIGKILL, out of memory, a crash).

    python -m muscle_naf.bag_recover BAG_OR_DIR... [--force] [--keep-original] [--dry-run]

BAG_OR_DIR is a bag folder (holding a .mcap or .db3 file), a storage file, or any folder (a
run's bags/ folder), searched recursively. A bag that has its metadata.yaml and, for MCAP, a
file ending in a footer is intact and left alone (--force: recover it anyway); so is a bag a
running recorder is writing (it holds a flock on the file). Otherwise:

- MCAP: every whole record is read from the start of the file (a chunk whose CRC does not
  match is skipped); the file is rewritten with those messages, a summary and index, and
  checked by reading it back before it replaces the cut one (--keep-original: the cut file
  is kept as <name>.mcap.interrupted).
- sqlite3: the database is opened (sqlite rolls back or replays its journal) and counted.

Then metadata.yaml is written (rosbag2 version 8): topics, counts and times from the data,
custom_data from the copy the recorder put at the start of the MCAP file (or an old
metadata.yaml), `muscle_naf.episodes` from the messages' episode fields and
`muscle_naf.recovered` saying what was done. One line per bag, then a total.
Exit codes: 0 done (also: nothing to do), 2 unusable input (one line per bad path).
"""
from __future__ import annotations

import argparse
import datetime
import os
import pathlib
import sqlite3
import sys

from muscle_naf.bag_common import CD_PREFIX, EPISODE_TAGGED, BagError, fail, one_line
from muscle_naf.bag_scan import McapScan, NotMcap, mcap_tail_ok, scan_mcap, serialized_metadata
from muscle_naf.bag_storage import (TopicInfo, embedded_text, lock_storage, metadata_dict,
                                    write_metadata)

PROG = 'bag_recover'
STORAGE_SUFFIXES = ('.mcap', '.db3')


class Result:
    def __init__(self, bag: pathlib.Path):
        self.bag = bag
        self.state = 'intact'   # intact | recovered | would recover
        self.messages = 0
        self.episodes: list[int] = []
        self.notes: list[str] = []

    def line(self) -> str:
        eps = self.episodes
        ep_text = (f'{len(eps)} episodes ({eps[0]}-{eps[-1]})' if eps else 'no episodes')
        notes = f'; {"; ".join(self.notes)}' if self.notes else ''
        if self.state == 'intact':
            return f'intact {self.bag}'
        if self.state == 'busy':
            return f'busy {self.bag}: being written (a running recorder holds it); left alone'
        return f'{self.state} {self.bag}: {self.messages} messages, {ep_text}{notes}'


# ---------------------------------------------------------------------------- finding bags
def storage_files(folder: pathlib.Path) -> list[pathlib.Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix in STORAGE_SUFFIXES)


def find_bag_dirs(args) -> list[pathlib.Path]:
    """Bag folders named by the arguments (BagError for one that is none and holds none)."""
    out: list[pathlib.Path] = []
    for arg in args:
        path = pathlib.Path(arg)
        if not path.exists():
            raise BagError(f'{arg}: no such file or directory')
        if path.is_file():
            if path.suffix not in STORAGE_SUFFIXES:
                raise BagError(f'{arg}: not a bag storage file (.mcap or .db3)')
            out.append(path.parent)
            continue
        found = sorted({p.parent for p in path.rglob('*')
                        if p.is_file() and p.suffix in STORAGE_SUFFIXES})
        if not found:
            raise BagError(f'{arg}: no bag (.mcap or .db3 file) in this directory')
        out.extend(found)
    return list(dict.fromkeys(out))


# ---------------------------------------------------------------------------- episodes, custom
def episodes_of(messages) -> list[int]:
    """Episodes named by episode-tagged messages: [(msgtype, cdr bytes)]."""
    from muscle_naf.bag_common import build_typestore
    store = build_typestore()
    found = set()
    for msgtype, data in messages:
        if msgtype in EPISODE_TAGGED:
            try:
                found.add(int(store.deserialize_cdr(data, msgtype).episode))
            except Exception:  # noqa: BLE001 - a message of another definition: skip it
                pass
    return sorted(found)


def old_custom(bag: pathlib.Path) -> dict:
    """custom_data of a metadata.yaml already there (stale or partial), {} if none."""
    meta = bag / 'metadata.yaml'
    if not meta.is_file():
        return {}
    try:
        from ruamel.yaml import YAML
        info = (YAML(typ='safe').load(meta.read_text('utf-8')) or {}).get(
            'rosbag2_bagfile_information') or {}
        return dict(info.get('custom_data') or {})
    except Exception:  # noqa: BLE001 - a broken metadata.yaml is what we replace
        return {}


def custom_for(bag, infos, episodes, note) -> dict:
    custom = old_custom(bag)
    for info in infos:  # the recorder's copy at bag start, then (if any) the final one
        custom.update({str(k): str(v) for k, v in (info.get('custom_data') or {}).items()})
    custom[CD_PREFIX + 'episodes'] = ','.join(map(str, episodes))
    stamp = datetime.datetime.now().isoformat(timespec='seconds')
    custom[CD_PREFIX + 'recovered'] = f'{stamp} by {PROG}: {note}'
    return custom


# ---------------------------------------------------------------------------- MCAP
def rewrite_mcap(scan: McapScan, out: pathlib.Path, final_metadata: str):
    """A finished MCAP file with the scan's schemas, channels and messages (file order)."""
    from mcap.writer import CompressionType, Writer
    with open(out, 'wb') as f:
        writer = Writer(f, compression=CompressionType.NONE, enable_crcs=True)
        writer.start(profile=scan.profile or 'ros2', library=f'muscle_naf {PROG}')
        schema_ids, channel_ids = {}, {}
        for cid, ch in scan.channels.items():
            if ch.schema_id not in schema_ids:
                s = scan.schemas[ch.schema_id]
                schema_ids[ch.schema_id] = writer.register_schema(s.name, s.encoding, s.data)
            channel_ids[cid] = writer.register_channel(
                ch.topic, ch.message_encoding, schema_ids[ch.schema_id], ch.metadata)
        for cid, stamp, data in scan.messages:
            writer.add_message(channel_ids[cid], stamp, data, stamp)
        writer.add_metadata('rosbag2', {'serialized_metadata': final_metadata})
        writer.finish()
        f.flush()
        os.fsync(f.fileno())


def count_mcap(path: pathlib.Path) -> int:
    """Messages in a finished MCAP file, through the mcap library's indexed reader."""
    from mcap.reader import make_reader
    with open(path, 'rb') as f:
        return sum(1 for _ in make_reader(f, validate_crcs=True).iter_messages(
            log_time_order=False))


def recover_mcap(bag: pathlib.Path, files, args, result: Result):
    if len(files) != 1:
        raise BagError(f'{bag}: {len(files)} storage files; one expected')
    path = files[0]
    try:
        scan = scan_mcap(path)
    except NotMcap as exc:
        raise BagError(str(exc)) from None
    except OSError as exc:
        raise BagError(f'{path}: cannot read: {one_line(exc)}') from None
    # a rosbag2 topic needs its type: a channel whose schema record was lost goes, with its
    # messages (counted as orphans)
    typeless = {cid for cid, ch in scan.channels.items() if ch.schema_id not in scan.schemas}
    if typeless:
        scan.orphans += sum(1 for cid, _, _ in scan.messages if cid in typeless)
        scan.messages = [m for m in scan.messages if m[0] not in typeless]
        scan.channels = {c: ch for c, ch in scan.channels.items() if c not in typeless}
    types = {cid: scan.schemas[ch.schema_id].name for cid, ch in scan.channels.items()}
    topics = {}
    start, end = 2**63 - 1, 0
    for cid, stamp, _ in scan.messages:
        topics.setdefault(cid, 0)
        topics[cid] += 1
        start, end = min(start, stamp), max(end, stamp)
    infos = []
    for cid, ch in scan.channels.items():
        infos.append(TopicInfo(ch.topic, types[cid], ch.metadata.get('offered_qos_profiles', ''),
                               ch.metadata.get('topic_type_hash', ''), topics.get(cid, 0)))
    result.messages = len(scan.messages)
    result.episodes = episodes_of((types[c], d) for c, _, d in scan.messages)
    if scan.complete:
        note = f'{result.messages} messages; the file was whole (footer found)'
    else:
        note = (f'{result.messages} messages from {scan.size} bytes; stopped at byte '
                f'{scan.end}: {scan.problem}')
        if scan.lost_bytes:
            result.notes.append(f'{scan.lost_bytes} bytes cut off dropped')
    if scan.bad_chunks:
        result.notes.append(f'{scan.bad_chunks} damaged chunks skipped')
        note += f'; {scan.bad_chunks} damaged chunks skipped'
    if scan.orphans:
        result.notes.append(f'{scan.orphans} messages without a channel or type dropped')
        note += f'; {scan.orphans} messages without a channel or type dropped'
    if args.dry_run:
        result.state = 'would recover'
        return
    custom = custom_for(bag, serialized_metadata(scan), result.episodes, note)
    info = metadata_dict('mcap', [path.name], infos, start, end, custom)
    tmp = path.with_name(path.name + '.recovering')
    rewrite_mcap(scan, tmp, embedded_text(info))
    written = count_mcap(tmp)
    if written != len(scan.messages):
        tmp.unlink()
        raise BagError(f'{path}: the rewritten file holds {written} of {len(scan.messages)} '
                       'messages; left as it was')
    if args.keep_original:
        os.replace(path, path.with_name(path.name + '.interrupted'))
    os.replace(tmp, path)
    write_metadata(bag, info)
    result.state = 'recovered'


# ---------------------------------------------------------------------------- sqlite3
def recover_sqlite(bag: pathlib.Path, files, args, result: Result):
    if len(files) != 1:
        raise BagError(f'{bag}: {len(files)} storage files; one expected')
    path = files[0]
    try:
        with sqlite3.connect(f'file:{path}?mode={"ro" if args.dry_run else "rw"}',
                             uri=True) as db:
            topics = db.execute('SELECT id, name, type, offered_qos_profiles, '
                                'type_description_hash FROM topics ORDER BY id').fetchall()
            counts = dict(db.execute('SELECT topic_id, COUNT(*) FROM messages GROUP BY topic_id'))
            start, end = db.execute('SELECT MIN(timestamp), MAX(timestamp) FROM messages'
                                    ).fetchone()
            types = {t[0]: t[2] for t in topics}
            tagged = [t for t, ty in types.items() if ty in EPISODE_TAGGED]
            rows = db.execute('SELECT topic_id, data FROM messages WHERE topic_id IN '
                              f'({",".join("?" * len(tagged))})', tagged).fetchall() \
                if tagged else []
            if not args.dry_run:  # the WAL's committed rows into the database file
                db.execute('PRAGMA wal_checkpoint(TRUNCATE)')
                db.execute('PRAGMA journal_mode=DELETE')
        db.close()
    except sqlite3.Error as exc:
        raise BagError(f'{path}: unreadable sqlite3 bag: {one_line(exc)}') from None
    infos = [TopicInfo(name, ty, qos or '', th or '', counts.get(tid, 0))
             for tid, name, ty, qos, th in topics]
    result.messages = sum(counts.values())
    result.episodes = episodes_of((types[t], bytes(d)) for t, d in rows)
    if args.dry_run:
        result.state = 'would recover'
        return
    note = f'{result.messages} messages committed in the database'
    info = metadata_dict('sqlite3', [path.name], infos, start or 0, end or 0,
                         custom_for(bag, [], result.episodes, note))
    write_metadata(bag, info)
    result.state = 'recovered'


def recover(bag: pathlib.Path, args) -> Result:
    result = Result(bag)
    files = storage_files(bag)
    intact = (bag / 'metadata.yaml').is_file() and all(
        p.suffix == '.db3' or mcap_tail_ok(p) for p in files)
    if intact and not args.force:
        return result
    locks = []
    try:
        for path in files:  # a running recorder holds its open bag's lock: leave it alone
            locks.append(lock_storage(path))
    except BlockingIOError:
        for fd in locks:
            os.close(fd)
        result.state = 'busy'
        return result
    try:
        if files and all(p.suffix == '.mcap' for p in files):
            recover_mcap(bag, files, args, result)
        elif files and all(p.suffix == '.db3' for p in files):
            recover_sqlite(bag, files, args, result)
        else:
            raise BagError(f'{bag}: mixed or no storage files')
    finally:
        for fd in locks:
            os.close(fd)
    return result


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split('\n')[0])
    parser.add_argument('paths', nargs='+', metavar='BAG_OR_DIR')
    parser.add_argument('--force', action='store_true',
                        help='recover bags that look intact too')
    parser.add_argument('--keep-original', action='store_true',
                        help='keep a cut MCAP file as <name>.mcap.interrupted')
    parser.add_argument('--dry-run', action='store_true', help='report only, write nothing')
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        bags = find_bag_dirs(args.paths)
    except BagError as exc:
        return fail(PROG, str(exc))
    code = 0
    results = []
    for bag in bags:
        try:
            result = recover(bag, args)
        except BagError as exc:
            code = fail(PROG, str(exc))
            continue
        except OSError as exc:
            code = fail(PROG, f'{bag}: {one_line(exc)}')
            continue
        results.append(result)
        print(result.line(), flush=True)
    done = [r for r in results if r.state not in ('intact', 'busy')]
    busy = sum(r.state == 'busy' for r in results)
    episodes = sum(len(r.episodes) for r in done)
    print(f'{PROG}: {len(done)} bag(s) {"to recover" if args.dry_run else "recovered"} '
          f'({sum(r.messages for r in done)} messages, {episodes} episodes), '
          f'{len(results) - len(done) - busy} intact, ' + (f'{busy} being written, ' if busy
                                                          else '') +
          f'{len(bags) - len(results)} failed')
    return code


if __name__ == '__main__':
    sys.exit(main())
