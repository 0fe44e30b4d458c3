"""A SYNC producer that is not the daemon (a PLC's, say), timed by the kernel.

    sync_producer.py IFACE PERIOD_S

Sends SYNC (COB-ID 0x080, no data) every PERIOD_S seconds through python-can's periodic
send (SocketCAN's broadcast manager: the kernel's timer, on an absolute schedule, as a
hardware SYNC master's) until it is killed. Prints "ready" once the first is on its way.
"""

import signal
import sys

import can


def main() -> None:
    if len(sys.argv) != 3:
        sys.exit(f"usage: {sys.argv[0]} IFACE PERIOD_S")
    iface, period = sys.argv[1], float(sys.argv[2])
    bus = can.Bus(channel=iface, interface="socketcan")
    sync = can.Message(arbitration_id=0x080, data=[], is_extended_id=False)
    task = bus.send_periodic(sync, period)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    print("ready", flush=True)
    try:
        while True:
            signal.pause()
    finally:
        task.stop()
        bus.shutdown()


if __name__ == "__main__":
    main()
