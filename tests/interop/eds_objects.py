#!/usr/bin/env python3
"""Reads an EDS with python canopen's import_od and prints its objects as JSON lines.

Usage: eds_objects.py FILE NODE_ID

One line per sub-entry: {"index", "sub", "name", "data_type", "access", "default",
"pdo_mappable", "min", "max"}. Used by the interop test (tests/tests/eds_interop.rs) to
check that the EDS plant-emulator exports reads the same in the tool people use.
"""
import json
import sys

import canopen


def entries(od):
    for obj in od.values():
        if isinstance(obj, canopen.objectdictionary.ODVariable):
            yield obj.index, 0, obj
        else:
            for sub in obj.values():
                yield obj.index, sub.subindex, sub


def main():
    path, node = sys.argv[1], int(sys.argv[2])
    od = canopen.import_od(path, node)
    seen = set()
    for index, sub, var in entries(od):
        if (index, sub) in seen:
            continue
        seen.add((index, sub))
        default = var.default
        if isinstance(default, (bytes, bytearray)):
            default = default.hex().upper()
        print(json.dumps({
            "index": index,
            "sub": sub,
            "name": var.name,
            "data_type": var.data_type,
            "access": var.access_type,
            "default": default,
            "pdo_mappable": bool(var.pdo_mappable),
            "min": var.min,
            "max": var.max,
        }))


if __name__ == "__main__":
    main()
