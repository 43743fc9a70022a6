"""What a cut MCAP file holds: every complete record, read from the start (bag_recover, tests).

scan_mcap()     the schemas, channels, messages and metadata of an MCAP file as far as it is
                whole (a truncated file, a bad chunk skipped); McapScan is its result.
mcap_tail_ok()  the file ends like a finished MCAP (footer + magic).
serialized_metadata()  the rosbag2 metadata records of a scan.
No rclpy import.
"""
from __future__ import annotations

import dataclasses
import io
import pathlib
import struct

MCAP_MAGIC = b'\x89MCAP0\r\n'


@dataclasses.dataclass
class McapScan:
    """What scan_mcap() found, in file order."""
    size: int = 0
    profile: str = ''
    library: str = ''
    schemas: dict = dataclasses.field(default_factory=dict)    # id -> mcap Schema
    channels: dict = dataclasses.field(default_factory=dict)   # id -> mcap Channel
    messages: list = dataclasses.field(default_factory=list)   # (channel id, log_time, data)
    metadata: list = dataclasses.field(default_factory=list)   # mcap Metadata records
    chunks: int = 0
    bad_chunks: int = 0         # CRC mismatch or undecodable, skipped
    orphans: int = 0            # messages of a channel never defined (in a lost chunk)
    end: int = 0                # offset after the last record read
    complete: bool = False      # footer and closing magic found
    problem: str = ''           # why the scan stopped before a footer ('' if complete)

    @property
    def lost_bytes(self) -> int:
        return 0 if self.complete else self.size - self.end


class NotMcap(Exception):
    """The file is not an MCAP file at all (wrong magic)."""


_OPNAMES = {0x01: 'header', 0x02: 'footer', 0x03: 'schema', 0x04: 'channel', 0x05: 'message',
            0x06: 'chunk', 0x07: 'message index', 0x08: 'chunk index', 0x09: 'attachment',
            0x0A: 'attachment index', 0x0B: 'statistics', 0x0C: 'metadata',
            0x0D: 'metadata index', 0x0E: 'summary offset', 0x0F: 'data end'}


def mcap_tail_ok(path) -> bool:
    """The file ends like a finished MCAP: a footer record, then the magic."""
    try:
        with open(path, 'rb') as f:
            f.seek(0, 2)
            if f.tell() < 8 + 9 + 20 + 8 + 8:
                return False
            f.seek(-(9 + 20 + 8), 2)
            tail = f.read()
    except OSError:
        return False
    return tail[-8:] == MCAP_MAGIC and tail[0] == 0x02 and \
        struct.unpack_from('<Q', tail, 1)[0] == 20


def scan_mcap(path, data: bytes | None = None) -> McapScan:
    """Read an MCAP file record by record from the start, as far as it is whole.

    Stops at the end of the data (a record cut by the end of the file, or bytes that are no
    record: an opcode MCAP does not define) or at the footer. A chunk whose CRC does not match
    or that does not decode is skipped (counted in bad_chunks); its framing carries on.
    Raises NotMcap if the file does not start with the MCAP magic (an empty file is a scan
    with no records and problem 'empty file')."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Chunk, Header, Message, Metadata, Schema
    from mcap.stream_reader import breakup_chunk
    if data is None:
        data = pathlib.Path(path).read_bytes()
    scan = McapScan(size=len(data))
    if not data:
        scan.problem = 'empty file'
        return scan
    if len(data) < 8 and MCAP_MAGIC.startswith(data):
        scan.problem = 'cut inside the magic'
        return scan
    if data[:8] != MCAP_MAGIC:
        raise NotMcap(f'{path}: not an MCAP file (bad magic)')
    view = memoryview(data)
    pos = scan.end = 8

    def add(record):
        if isinstance(record, Schema):
            scan.schemas[record.id] = record
        elif isinstance(record, Channel):
            scan.channels[record.id] = record
        elif isinstance(record, Message):
            if record.channel_id in scan.channels:
                scan.messages.append((record.channel_id, record.log_time, bytes(record.data)))
            else:
                scan.orphans += 1

    while True:
        if pos == len(data):
            scan.problem = 'no footer (file ends after a whole record)'
            break
        if pos + 9 > len(data):
            scan.problem = f'record header cut at byte {pos}'
            break
        opcode, length = struct.unpack_from('<BQ', data, pos)
        name = _OPNAMES.get(opcode)
        if name is None and opcode < 0x80:
            scan.problem = f'no MCAP record at byte {pos} (opcode 0x{opcode:02x})'
            break
        body_end = pos + 9 + length
        if body_end > len(data):
            scan.problem = f'{name or "record"} at byte {pos} cut by the end of the file'
            break
        stream = ReadDataStream(io.BytesIO(view[pos + 9:body_end]))
        try:
            if opcode == 0x01:
                header = Header.read(stream)
                scan.profile, scan.library = header.profile, header.library
            elif opcode == 0x06:
                scan.chunks += 1
                try:
                    records = breakup_chunk(Chunk.read(stream), validate_crc=True)
                except Exception:  # noqa: BLE001 - CRC mismatch, bad compression, garbage
                    scan.bad_chunks += 1
                    records = []
                for record in records:
                    add(record)
            elif opcode in (0x03, 0x04):
                add((Schema if opcode == 0x03 else Channel).read(stream))
            elif opcode == 0x05:
                add(Message.read(stream, length))
            elif opcode == 0x0C:
                scan.metadata.append(Metadata.read(stream))
            elif opcode == 0x02:
                scan.end = body_end
                scan.complete = data[body_end:body_end + 8] == MCAP_MAGIC
                scan.problem = '' if scan.complete else 'footer without the closing magic'
                break
        except Exception as exc:  # noqa: BLE001 - a record that does not parse: stop here
            scan.problem = f'bad {name} record at byte {pos} ({type(exc).__name__})'
            break
        pos = scan.end = body_end
    return scan


def serialized_metadata(scan: McapScan) -> list[dict]:
    """The rosbag2_bagfile_information dicts of a scan's `rosbag2` metadata records."""
    from ruamel.yaml import YAML
    out = []
    for record in scan.metadata:
        if record.name != 'rosbag2' or 'serialized_metadata' not in record.metadata:
            continue
        try:
            info = YAML(typ='safe').load(record.metadata['serialized_metadata'])
        except Exception:  # noqa: BLE001 - a damaged copy: ignore it
            continue
        if isinstance(info, dict):
            out.append(info.get('rosbag2_bagfile_information', info))
    return out
