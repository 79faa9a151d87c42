"""Reads a `demait mission --record` MCAP file with the official `mcap` library and prints, as
JSON, what the recording test checks: per channel its schema (name, encoding), message encoding
and message count, the summary's statistics, whether the messages are in log-time order as
stored, whether every body is JSON whose header.sent_ns is the message's log time, and the
attachments (name, media type, size) and metadata records (name, entries) a replay reads.

Usage: python3 read_mcap.py FILE.mcap
"""

import json
import sys

from mcap.reader import make_reader


def main(path):
    channels = {}
    in_order = True
    bodies_ok = True
    last_log_time = None
    first_bad = None
    with open(path, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)
        summary = reader.get_summary()
        # file order, not sorted: the recorder writes in send order
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            entry = channels.setdefault(
                channel.topic,
                {
                    "schema_name": schema.name if schema else None,
                    "schema_encoding": schema.encoding if schema else None,
                    "message_encoding": channel.message_encoding,
                    "schema_is_json": False,
                    "messages": 0,
                    "first_log_time": message.log_time,
                    "last_log_time": message.log_time,
                },
            )
            if schema is not None and not entry["schema_is_json"]:
                entry["schema_is_json"] = isinstance(json.loads(schema.data), dict)
            entry["messages"] += 1
            entry["last_log_time"] = message.log_time
            if last_log_time is not None and message.log_time < last_log_time:
                in_order = False
            last_log_time = message.log_time
            try:
                body = json.loads(message.data)
                ok = body["header"]["sent_ns"] == message.log_time
            except (ValueError, KeyError, TypeError):
                ok = False
            if not ok and first_bad is None:
                first_bad = {"topic": channel.topic, "log_time": message.log_time}
            bodies_ok = bodies_ok and ok
        attachments = [
            {"name": a.name, "media_type": a.media_type, "bytes": len(a.data)} for a in reader.iter_attachments()
        ]
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    statistics = summary.statistics if summary else None
    counts_by_id = dict(statistics.channel_message_counts) if statistics else {}
    topics_by_id = {cid: c.topic for cid, c in summary.channels.items()} if summary else {}
    print(
        json.dumps(
            {
                "channels": channels,
                "statistics": {
                    "message_count": statistics.message_count if statistics else None,
                    "channel_message_counts": {topics_by_id.get(k, str(k)): v for k, v in counts_by_id.items()},
                    "chunk_count": statistics.chunk_count if statistics else None,
                },
                "compressions": sorted({c.compression for c in summary.chunk_indexes}) if summary else [],
                "in_log_time_order": in_order,
                "bodies_ok": bodies_ok,
                "first_bad_body": first_bad,
                "attachments": attachments,
                "metadata": metadata,
            }
        )
    )


if __name__ == "__main__":
    main(sys.argv[1])
