#!/usr/bin/env python3
"""python canopen as the master of a CiA 402 drive, the way its users drive one.

Usage: canopen_master.py IFACE NODE_ID EDS

A master this project did not write brings the drive up with python canopen's own means:
NMT reset communication and the wait for the boot-up message, SDO reads (the identity, the
device name by segmented upload), the heartbeat set and awaited, PDO maps written by
`PdoMap.save()` (its own remap procedure), the CiA 402 profile (`BaseNode402`): the mode
by `op_mode`, the state machine walked by `state`, the controlword and target torque in a
synchronous RPDO, the statusword and position from a synchronous TPDO, SYNC from python-can's
cyclic send. With the drive enabled it commands a small torque and watches the position move,
then disables the drive and stops SYNC.

Prints one JSON object: what it read, the PDO mappings it wrote as read back, the states
it saw, the position before and after the torque [counts] and the torque actual then, the
EMCY codes heard, and "error" with the exception if a step failed
(exit 1 then).
"""
import json
import sys
import time
import traceback

import canopen
from canopen.profiles.p402 import BaseNode402

PERIOD_S = 0.01
# Slack for the test machine (a VM in software emulation): python canopen's defaults are
# 0.4 s a transition and 0.8 s for a walk.
SLACK_S = 5.0


def remap(pdos, objects):
    """PDO 1 of `pdos` mapped to `objects`, synchronous (type 1), by python canopen's own
    procedure (`PdoMap.save()`); the others disabled."""
    first = pdos[1]
    first.clear()
    for index in objects:
        first.add_variable(index)
    first.trans_type = 1
    first.enabled = True
    first.save()
    for n in range(2, len(pdos) + 1):
        pdos[n].enabled = False
        pdos[n].save()
    return first


def main():
    iface, node_id, eds = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    out = {"states": []}
    network = canopen.Network()
    network.connect(interface="socketcan", channel=iface)
    node = BaseNode402(node_id, eds)
    node.TIMEOUT_SWITCH_STATE_SINGLE = SLACK_S
    node.TIMEOUT_SWITCH_STATE_FINAL = SLACK_S
    node.TIMEOUT_SWITCH_OP_MODE = SLACK_S
    node.TIMEOUT_CHECK_TPDO = SLACK_S
    node.sdo.RESPONSE_TIMEOUT = SLACK_S
    network.add_node(node)
    code = 0
    try:
        node.nmt.state = "RESET COMMUNICATION"
        node.nmt.wait_for_bootup(15)
        out["device_type"] = node.sdo[0x1000].raw
        out["vendor_id"] = node.sdo[0x1018][1].raw
        out["device_name"] = node.sdo[0x1008].raw
        node.sdo[0x1017].raw = 100
        node.nmt.wait_for_heartbeat(SLACK_S)
        out["nmt_after_bootup"] = node.nmt.state
        # The SYNC period, as a SYNC producer tells its drives: 0x1006 where it exists,
        # and the interpolation period (value, exponent) in a cyclic mode.
        if 0x1006 in node.object_dictionary:
            node.sdo[0x1006].raw = int(PERIOD_S * 1e6)
        if 0x60C2 in node.object_dictionary:
            node.sdo[0x60C2][1].raw = int(PERIOD_S * 1e3)
            node.sdo[0x60C2][2].raw = -3

        node.tpdo.read()
        node.rpdo.read()
        # Not the drive's default TPDO1 (statusword, position, torque): a remap that wrote
        # no entry would show.
        tpdo = remap(node.tpdo, [0x6041, 0x6077, 0x6064])
        rpdo = remap(node.rpdo, [0x6040, 0x6071])
        # What the drive holds now, read back entry by entry.
        out["tpdo1_mapping"] = [
            node.sdo[0x1A00][i].raw for i in range(1, node.sdo[0x1A00][0].raw + 1)
        ]
        out["rpdo1_mapping"] = [
            node.sdo[0x1600][i].raw for i in range(1, node.sdo[0x1600][0].raw + 1)
        ]
        node.setup_402_state_machine(read_pdos=False)
        rpdo[0x6071].raw = 0
        node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
        out["op_mode"] = node.op_mode

        node.nmt.state = "OPERATIONAL"
        network.sync.start(PERIOD_S)
        rpdo.start(PERIOD_S)
        node.check_statusword()
        out["states"].append(node.state)
        node.state = "OPERATION ENABLED"
        out["states"].append(node.state)
        tpdo.wait_for_reception(SLACK_S)
        out["position_before"] = tpdo[0x6064].raw
        # 20 % of the rated torque (past the breakaway torque) for half a second.
        rpdo[0x6071].raw = 200
        time.sleep(0.5)
        tpdo.wait_for_reception(SLACK_S)
        out["position_after"] = tpdo[0x6064].raw
        out["torque_actual"] = tpdo[0x6077].raw
        rpdo[0x6071].raw = 0
        node.state = "SWITCH ON DISABLED"
        node.check_statusword()
        out["states"].append(node.state)
    except Exception as e:  # the report says which step failed
        out["error"] = f"{type(e).__name__}: {e}"
        out["traceback"] = traceback.format_exc()
        code = 1
    finally:
        network.sync.stop()
        for m in node.rpdo.map.values():
            m.stop()
        out["emcy"] = [e.code for e in node.emcy.log]
        try:
            node.nmt.state = "PRE-OPERATIONAL"
        finally:
            network.disconnect()
    print(json.dumps(out))
    return code


if __name__ == "__main__":
    sys.exit(main())
