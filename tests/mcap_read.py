"""Reads a uav-rt flight.mcap with the Python `mcap` package (the independent reader of
tests/mcap.rs) and prints what it found as one JSON object.

    python mcap_read.py FILE indexed   # the seeking reader: summary, footer, every message
    python mcap_read.py FILE stream    # the stream reader, record by record, as far as it gets
    python mcap_read.py FILE messages  # every message decoded, per channel in file order

Exit status 3 when the package cannot be imported (the test says so), 0 otherwise; what the
reader could not read is in "error".
"""

import json
import sys

try:
    from mcap.reader import make_reader
    from mcap.records import Channel, DataEnd, Footer, Message, Schema
    from mcap.stream_reader import StreamReader
except ImportError as e:  # the test fails or skips with this
    print(f"python mcap package not importable: {e}", file=sys.stderr)
    sys.exit(3)


class Tally:
    def __init__(self):
        self.schemas = {}
        self.channels = {}
        self.by_id = {}

    def schema(self, s):
        try:
            parsed = json.loads(s.data.decode("utf-8"))
            title = parsed.get("title")
            ok = isinstance(parsed, dict) and parsed.get("type") == "object"
        except ValueError as e:
            title, ok = f"unparsable: {e}", False
        self.schemas[s.id] = {"name": s.name, "encoding": s.encoding, "parses": ok, "title": title}

    def channel(self, c):
        entry = {
            "schema": self.schemas.get(c.schema_id, {}).get("name"),
            "message_encoding": c.message_encoding,
            "count": 0,
            "monotonic": True,
            "payloads_parse": True,
            "log_time_is_sample_ns": True,
            "ticks": [],
            "seqs": [],
            "last_log_time": None,
        }
        self.channels[c.topic] = entry
        self.by_id[c.id] = entry

    def message(self, m):
        e = self.by_id[m.channel_id]
        e["count"] += 1
        if e["last_log_time"] is not None and m.log_time < e["last_log_time"]:
            e["monotonic"] = False
        e["last_log_time"] = m.log_time
        try:
            p = json.loads(m.data.decode("utf-8"))
        except ValueError:
            e["payloads_parse"] = False
            return
        if "tick" in p:
            e["ticks"].append(p["tick"])
        if "seq" in p:
            e["seqs"].append(p["seq"])
        if "sample_ns" in p and p["sample_ns"] != m.log_time:
            e["log_time_is_sample_ns"] = False


def indexed(path):
    t = Tally()
    out = {"complete": False, "error": None}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        for s in summary.schemas.values():
            t.schema(s)
        for c in summary.channels.values():
            t.channel(c)
        for _schema, _channel, message in reader.iter_messages(log_time_order=False):
            t.message(message)
        stats = summary.statistics
        out["summary_counts"] = {
            summary.channels[i].topic: n for i, n in stats.channel_message_counts.items()
        }
        out["chunks"] = stats.chunk_count
        out["metadata"] = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        out["complete"] = True
    out["schemas"] = list(t.schemas.values())
    out["channels"] = t.channels
    return out


def stream(path):
    t = Tally()
    out = {"complete": False, "error": None, "data_end": False}
    try:
        with open(path, "rb") as f:
            for r in StreamReader(f, validate_crcs=True).records:
                if isinstance(r, Schema):
                    t.schema(r)
                elif isinstance(r, Channel):
                    if r.topic not in t.channels:
                        t.channel(r)
                elif isinstance(r, Message):
                    t.message(r)
                elif isinstance(r, DataEnd):
                    out["data_end"] = True
                elif isinstance(r, Footer):
                    out["complete"] = True
    except Exception as e:  # a file cut by a kill ends here
        out["error"] = f"{type(e).__name__}: {e}"
    out["schemas"] = list(t.schemas.values())
    out["channels"] = t.channels
    return out


def messages(path):
    """Per channel topic, its messages in file order: sequence, log and publish time, payload."""
    out = {}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        for _schema, channel, m in reader.iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append(
                {
                    "sequence": m.sequence,
                    "log_time": m.log_time,
                    "publish_time": m.publish_time,
                    "data": json.loads(m.data.decode("utf-8")),
                }
            )
    return {"channels": out}


if __name__ == "__main__":
    path, mode = sys.argv[1], sys.argv[2]
    read = {"indexed": indexed, "stream": stream, "messages": messages}[mode]
    print(json.dumps(read(path)))
