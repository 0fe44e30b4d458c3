#!/usr/bin/env python3
"""Compares the records of two sets of runs, message by message, with python `mcap`.

    tests/same-records.py BEFORE_DIR AFTER_DIR

Each `*.mcap` in BEFORE_DIR is read beside the file of the same name in AFTER_DIR. What a
run computes must be the same byte for byte: every message of every topic, in order,
but for what the host's clock decides:

- `/log` lines carry the wall-clock time they were said;
- `/loop/timing` in a threaded pace (`asap`) holds the host's latencies (in `lockstep`
  it is virtual time, and compared);
- heartbeats on the frame topics come on the tokio side's timers, so where they fall
  between the cycle's frames is the host's: frames are compared per CANopen function,
  heartbeats left out.

Prints one line per file and topic; exits 1 if any differ, 2 on bad input.
"""
import json
import pathlib
import sys

from mcap.reader import make_reader

FRAME_TOPICS = {"/daemon/can/rx", "/daemon/can/tx", "/emulator/can/rx", "/emulator/can/tx"}


def streams(path, lockstep):
    """The file's comparable message streams: name -> list of message bytes."""
    out = {}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            topic = channel.topic
            if topic == "/log" or (topic == "/loop/timing" and not lockstep):
                continue
            key = topic
            if topic in FRAME_TOPICS:
                function = json.loads(message.data).get("function", "?")
                if function == "HEARTBEAT":
                    continue
                key = f"{topic} {function}"
            out.setdefault(key, []).append(message.data)
    return out


def main():
    if len(sys.argv) != 3:
        print(__doc__, file=sys.stderr)
        return 2
    before, after = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
    files = sorted(before.glob("*.mcap"))
    if not files:
        print(f"same-records: no .mcap in {before}", file=sys.stderr)
        return 2
    differ = 0
    for a in files:
        b = after / a.name
        if not b.exists():
            print(f"{a.name}: missing in {after}")
            differ += 1
            continue
        lockstep = "lockstep" in a.name
        x, y = streams(a, lockstep), streams(b, lockstep)
        for key in sorted(set(x) | set(y)):
            p, q = x.get(key, []), y.get(key, [])
            first = next((i for i, (m, n) in enumerate(zip(p, q)) if m != n), None)
            if first is None and len(p) == len(q):
                print(f"{a.name} {key}: {len(p)} identical")
            else:
                differ += 1
                at = first if first is not None else min(len(p), len(q))
                print(f"{a.name} {key}: DIFFER ({len(p)} vs {len(q)}, first at {at})")
    print(f"{len(files)} files: {'all identical' if differ == 0 else f'{differ} streams differ'}")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
