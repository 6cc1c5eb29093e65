"""`edge-pred log recover BROKEN.mcap -o FIXED.mcap`: rewrite what is readable of a log whose writer died.

A killed serve leaves a file without summary or footer, possibly cut inside a record. mcap's StreamReader
reads it record by record; every schema, channel, message and metadata record up to the first record that
cannot be read (the cut) is written to a new, finished file with the same profile (`ros2` for a log of the
autoware interface) and channel layout. Chunk CRCs are checked, so a damaged chunk ends the recovery there
rather than passing on corrupt data.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)


@dataclass
class RecoveryReport:
    messages: int = 0
    channels: int = 0
    metadata: int = 0
    stopped_at: str | None = None  # why reading stopped before a footer, None for a complete file


def readable_records(records: Iterator, report: RecoveryReport) -> Iterator:
    """The records up to the first that cannot be read (why reading stopped: report.stopped_at)."""
    while True:
        try:
            yield next(records)
        except StopIteration:
            return
        except Exception as exc:  # mcap raises many kinds (EndOfFile, CRC, struct errors) at a cut
            report.stopped_at = f"{type(exc).__name__}: {exc}"[:200]
            return


def recover(broken: Path, fixed: Path) -> RecoveryReport:
    """Copy every readable record of `broken` into a finished MCAP file `fixed`."""
    from mcap.records import Channel, Footer, Header, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    report = RecoveryReport()
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    with open(broken, "rb") as source, open(fixed, "wb") as target:
        writer = Writer(target, compression=CompressionType.ZSTD)
        records = readable_records(StreamReader(source, validate_crcs=True).records, report)
        header = next(records, None)  # an MCAP file's first record
        writer.start(profile=header.profile if isinstance(header, Header) else "", library="edge-pred log recover")
        for record in records:
            if isinstance(record, Schema) and record.id not in schema_ids:
                schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel) and record.id not in channel_ids:
                channel_ids[record.id] = writer.register_channel(
                    record.topic, record.message_encoding, schema_ids.get(record.schema_id, 0), record.metadata
                )
                report.channels += 1
            elif isinstance(record, Message) and record.channel_id in channel_ids:
                writer.add_message(channel_ids[record.channel_id], record.log_time, record.data,
                                   record.publish_time, record.sequence)
                report.messages += 1
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, record.metadata)
                report.metadata += 1
            elif isinstance(record, Footer):
                break
        writer.finish()
    return report


def run(args: argparse.Namespace) -> int:
    if args.output.resolve() == args.broken.resolve():
        log.error("the output must be another file than %s", args.broken)
        return 2
    try:
        report = recover(args.broken, args.output)
    except OSError as exc:
        log.error("cannot recover %s: %s", args.broken, exc)
        return 2
    ending = f"stopped at the cut ({report.stopped_at})" if report.stopped_at else "the file was complete"
    print(f"recovered {report.messages} messages on {report.channels} channels and {report.metadata} metadata "
          f"records from {args.broken} into {args.output}; {ending}")
    return 0
