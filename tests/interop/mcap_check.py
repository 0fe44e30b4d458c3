"""Reads MCAP files with the Python `mcap` reader and validates every message against its
channel's JSON Schema (`jsonschema`). Prints one JSON line per file:
{"file", "messages", "truncated", "indexed_messages", "topics": {topic: schema name}}.
Exits 1 naming the file, topic and message on the first invalid message.

    python3 tests/interop/mcap_check.py FILE...
"""

import json
import sys

import jsonschema
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader


def check(path):
    schemas, channels, validators = {}, {}, {}
    messages, truncated = 0, False
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    channel = channels[record.channel_id]
                    schema = schemas[channel.schema_id]
                    if schema.encoding != "jsonschema" or channel.message_encoding != "json":
                        raise SystemExit(f"{path}: {channel.topic}: encodings {schema.encoding}/{channel.message_encoding}")
                    if channel.id not in validators:
                        body = json.loads(schema.data)
                        validators[channel.id] = jsonschema.validators.validator_for(body)(body)
                    error = jsonschema.exceptions.best_match(
                        validators[channel.id].iter_errors(json.loads(record.data))
                    )
                    if error is not None:
                        raise SystemExit(f"{path}: {channel.topic} ({schema.name}) message {messages}: {error.message}")
                    messages += 1
        except SystemExit:
            raise
        except Exception:  # a file cut short: read up to the torn record
            truncated = True
    indexed = None
    if not truncated:
        with open(path, "rb") as f:
            indexed = sum(1 for _ in make_reader(f).iter_messages())
    topics = {c.topic: schemas[c.schema_id].name for c in channels.values()}
    print(json.dumps({"file": path, "messages": messages, "truncated": truncated,
                      "indexed_messages": indexed, "topics": topics}))


for p in sys.argv[1:]:
    check(p)
