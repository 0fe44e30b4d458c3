#!/usr/bin/env python3
"""A CiA 402 drive on python canopen's LocalNode: a CANopen stack this project did not write.

Usage: canopen_drive.py IFACE NODE_ID EDS [--counts-per-rev N] [--inertia KGM2]
                        [--damping NMS] [--rated-torque-unit mNm|uNm]
                        [--value INDEX[:SUB]=VALUE ...]

The SDO server (expedited and segmented transfers, its abort codes, its size checks), the
NMT slave, the heartbeat producer (python-can's cyclic send) and the PDO maps (their
configuration read from the object dictionary the master wrote, their packing) are python
canopen's own. On top of them, the least a drive in cyclic synchronous torque mode does:

- the CiA 402 state machine on controlword (0x6040) writes, statusword in 0x6041; quick
  stop active is left only by disable voltage; fault reset on a rising edge of bit 7;
- the mode of operation (0x6060) shown in 0x6061;
- NMT: a reset sends the boot-up message and enters pre-operational, as CiA 301 asks
  (python canopen's slave stays in "initialising" there); operational loads the PDO maps;
- at each SYNC in operational: the synchronous RPDOs received since the last SYNC take
  effect, a rigid motor (inertia and viscous damping, no friction, no backlash) moves one
  period under the target torque (0x6071 per mille of 0x6076, within 0x6072; 0x6076 in mNm
  as CiA 402 says, or in uNm as maxon's drives keep it: --rated-torque-unit) while
  operation is enabled, and the synchronous TPDOs go out with position (0x6064, counts),
  velocity (0x606C, in the unit 0x60A9 gives: rev/min with its prefix) and torque (0x6077);
- the period from 0x60C2 (value, exponent), else 0x1006 [us], else 1 ms.

`--value` sets what the EDS leaves without one (0x1000, 0x6502, 0x6076, the identity), as a
commissioned drive reads it. Prints "ready" once it has sent its boot-up message, and a line
for each NMT and CiA 402 state change. Ends on SIGTERM or SIGINT.
Used by the vcan0 test tests/tests/vcan/foreign_stack.rs.
"""
import argparse
import math
import signal
import struct
import sys
import threading

import canopen

SWITCH_ON_DISABLED = 0x0240
READY_TO_SWITCH_ON = 0x0231
SWITCHED_ON = 0x0233
OPERATION_ENABLED = 0x0237
QUICK_STOP_ACTIVE = 0x0217
FAULT = 0x0218

NAMES = {
    SWITCH_ON_DISABLED: "switch on disabled",
    READY_TO_SWITCH_ON: "ready to switch on",
    SWITCHED_ON: "switched on",
    OPERATION_ENABLED: "operation enabled",
    QUICK_STOP_ACTIVE: "quick stop active",
    FAULT: "fault",
}


def next_state(state, cw, rising_reset):
    """CiA 402's device control: the state after controlword `cw` in `state`."""
    if state == FAULT:
        return SWITCH_ON_DISABLED if rising_reset else FAULT
    if cw & 0x0002 == 0:  # disable voltage
        return SWITCH_ON_DISABLED
    if cw & 0x0006 == 0x0002:  # quick stop
        return QUICK_STOP_ACTIVE if state in (OPERATION_ENABLED, QUICK_STOP_ACTIVE) else SWITCH_ON_DISABLED
    if state == QUICK_STOP_ACTIVE:
        return state
    if cw & 0x0087 == 0x0006:  # shutdown
        return READY_TO_SWITCH_ON
    if cw & 0x008F == 0x0007:  # switch on, or disable operation
        return SWITCHED_ON if state in (READY_TO_SWITCH_ON, SWITCHED_ON, OPERATION_ENABLED) else state
    if cw & 0x008F == 0x000F:  # enable operation
        return OPERATION_ENABLED if state in (SWITCHED_ON, OPERATION_ENABLED) else state
    return state


def parse_value(text):
    key, _, value = text.partition("=")
    index, _, sub = key.partition(":")
    return int(index, 16), int(sub, 16) if sub else 0, int(value, 0)


class Drive:
    def __init__(self, args):
        self.node = canopen.LocalNode(args.node_id, args.eds)
        self.network = canopen.Network()
        self.counts_per_rad = args.counts_per_rev / (2 * math.pi)
        self.inertia = args.inertia
        self.damping = args.damping
        self.nm_per_rated_unit = {"mNm": 1e-3, "uNm": 1e-6}[args.rated_torque_unit]
        self.q = 0.0
        self.w = 0.0
        self.state = SWITCH_ON_DISABLED
        self.last_cw = 0
        self.pending = []
        self.operational = False
        for index, sub, value in map(parse_value, args.value):
            self.set(index, sub, value)
        self.set(0x6041, 0, self.state)
        self.node.add_write_callback(self.on_write)

    def raw(self, index, sub):
        """The object's value as its type decodes it, or None where the drive has none."""
        try:
            obj = self.node._find_object(index, sub)
            return obj.decode_raw(self.node.get_data(index, sub))
        except canopen.SdoAbortedError:
            return None

    def set(self, index, sub, value):
        obj = self.node._find_object(index, sub)
        self.node.data_store.setdefault(index, {})[sub] = obj.encode_raw(value)

    def say(self, text):
        print(text, flush=True)

    def on_write(self, index, subindex, od, data):
        if index == 0x6040:
            cw, = struct.unpack_from("<H", data)
            rising = cw & 0x80 and not self.last_cw & 0x80
            self.last_cw = cw
            new = next_state(self.state, cw, rising)
            if new != self.state:
                self.say(f"cia402 {NAMES[self.state]} -> {NAMES[new]}")
                self.state = new
                self.set(0x6041, 0, new)
        elif index == 0x6060:
            self.set(0x6061, 0, struct.unpack_from("<b", data)[0])

    def on_nmt(self, can_id, data, timestamp):
        # python canopen's NmtSlave has handled the command already (it subscribed first).
        command, target = data[0], data[1]
        if target not in (0, self.node.id):
            return
        if command in (0x81, 0x82):
            # CiA 301: after a reset the node sends its boot-up message and enters
            # pre-operational by itself.
            self.boot()
            return
        operational = self.node.nmt.state == "OPERATIONAL"
        if operational and not self.operational:
            self.node.tpdo.read(from_od=False)
            self.node.rpdo.read(from_od=False)
            for m in self.node.rpdo.map.values():
                if m.enabled and self.on_rpdo not in m.callbacks:
                    m.add_callback(self.on_rpdo)
        self.operational = operational
        self.say(f"nmt {self.node.nmt.state.lower()}")

    def boot(self):
        self.operational = False
        self.node.nmt.send_command(0x81)  # initialising: the boot-up message
        self.node.nmt.send_command(0x80)  # pre-operational, the heartbeat from 0x1017
        self.say("nmt pre-operational")

    def on_rpdo(self, pdo_map):
        values = [(v.index, v.subindex, bytes(v.get_data())) for v in pdo_map]
        if pdo_map.trans_type is not None and pdo_map.trans_type <= 240:
            self.pending.append(values)
        else:
            self.apply(values)

    def apply(self, values):
        for index, sub, data in values:
            self.node.set_data(index, sub, data)

    def period_s(self):
        value, exponent = self.raw(0x60C2, 1), self.raw(0x60C2, 2)
        if value:
            return value * 10.0 ** exponent
        us = self.raw(0x1006, 0)
        return us * 1e-6 if us else 1e-3

    def velocity_units(self, w):
        # 0x60A9: prefix (signed exponent of ten), unit, per time. rev/min is all this drive
        # knows; anything else reads as rev/min too.
        code = self.raw(0x60A9, 0)
        prefix = struct.unpack("b", bytes([code >> 24 & 0xFF]))[0] if code is not None else 0
        return round(w * 60.0 / (2 * math.pi) / 10.0 ** prefix)

    def on_sync(self, can_id, data, timestamp):
        if not self.operational:
            return
        for values in self.pending:
            self.apply(values)
        self.pending.clear()
        dt = self.period_s()
        torque = 0.0
        permille = self.raw(0x6071, 0) or 0
        if self.state == OPERATION_ENABLED:
            limit = self.raw(0x6072, 0)
            if limit is not None:
                permille = max(-limit, min(limit, permille))
            rated_nm = (self.raw(0x6076, 0) or 0) * self.nm_per_rated_unit
            torque = permille / 1000.0 * rated_nm
        else:
            permille = 0
        self.w += (torque - self.damping * self.w) / self.inertia * dt
        self.q += self.w * dt
        self.set(0x6064, 0, round(self.q * self.counts_per_rad))
        self.set(0x606C, 0, self.velocity_units(self.w))
        self.set(0x6077, 0, permille)
        for m in self.node.tpdo.map.values():
            if m.enabled and m.trans_type is not None and 1 <= m.trans_type <= 240:
                for v in m:
                    v.set_data(self.node.get_data(v.index, v.subindex))
                m.transmit()

    def run(self, iface):
        self.network.connect(interface="socketcan", channel=iface)
        self.network.add_node(self.node)
        self.network.subscribe(0, self.on_nmt)
        self.network.subscribe(0x80, self.on_sync)
        self.boot()
        self.say("ready")
        done = threading.Event()
        for s in (signal.SIGTERM, signal.SIGINT):
            signal.signal(s, lambda *_: done.set())
        done.wait()
        self.node.nmt.stop_heartbeat()
        self.network.disconnect()


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("iface")
    p.add_argument("node_id", type=int)
    p.add_argument("eds")
    p.add_argument("--counts-per-rev", type=int, default=1 << 20)
    p.add_argument("--inertia", type=float, default=0.03)
    p.add_argument("--damping", type=float, default=0.1)
    p.add_argument("--rated-torque-unit", choices=["mNm", "uNm"], default="mNm")
    p.add_argument("--value", action="append", default=[])
    args = p.parse_args()
    Drive(args).run(args.iface)


if __name__ == "__main__":
    sys.exit(main())
