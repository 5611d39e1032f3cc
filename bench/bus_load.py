"""What a control period puts on a real CAN bus, and which periods the device accepts at which bit rate.

    python -m bench.bus_load [--rates-hz 100,250,500,1000] [--bitrates 125000,250000,500000,1000000]

The frames of one period are the contract's (``protocol.can_frames.SYNC_ANSWER`` and
``PERIOD_COMMANDS``: a SYNC, the six TPDOs the master waits for, both drives' RPDOs and the
heartbeats), each counted at its worst-case length on the wire (``frame_bits``: stuff bits
included, 55 + 10 n bits for n data bytes) and, for comparison, without stuffing. Printed per bit
rate and period: the SYNC's answer (after one 8-byte frame already on the wire) against the
master's PDO window (``can.pdo_deadline_fraction`` of the period, the default config's), the whole
period's frames against the period, and whether ``device.config`` accepts the period on a
``socketcan`` bus of that bit rate (it validates the same sums; the emulated bus, socketcand, has no
bit time and is not checked). Arithmetic only: no bus is opened.
"""

from __future__ import annotations

import argparse
import sys

from device.config import load_config
from device.errors import ConfigError
from protocol import can_frames as cf


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rates-hz", default="100,250,500,1000")
    p.add_argument("--bitrates", default="125000,250000,500000,1000000")
    ns = p.parse_args(argv)
    fraction = load_config().can.pdo_deadline_fraction
    print("frames of one period (bits each: worst case with stuffing / without):")
    for g in (*cf.SYNC_ANSWER, *cf.PERIOD_COMMANDS):
        print(f"  {g.count} x {g.what}, {g.data_bytes} B: {cf.frame_bits(g.data_bytes)} / "
              f"{cf.frame_bits(g.data_bytes, worst_case=False)}")
    bits = cf.bus_time(1_000_000)  # the bit counts are the same at any rate
    plain_bits = cf.bus_time(1_000_000, worst_case=False).period_bits
    print(f"  the SYNC's answer after one blocking frame: {bits.sync_answer_bits} bits; the busiest period: "
          f"{bits.period_bits} bits ({plain_bits} without stuffing)")
    print(f"PDO window: can.pdo_deadline_fraction {fraction:g} of the period")
    print("  bit/s     rate  period   answer / window      period's frames / period   device accepts")
    for bitrate in (int(b) for b in ns.bitrates.split(",")):
        t = cf.bus_time(bitrate)
        for rate in (float(r) for r in ns.rates_hz.split(",")):
            period = 1.0 / rate
            window = fraction * period
            try:
                load_config(None, {"can.interface": "socketcan", "can.channel": "can0", "can.bitrate": bitrate,
                                   "loop.period_s": period})
                verdict = "yes"
            except ConfigError:
                verdict = "no (refused at start)"
            print(f"  {bitrate:>8} {rate:6.0f} {period * 1e3:5.1f} ms  {t.sync_answer_s * 1e3:6.3f} / "
                  f"{window * 1e3:6.3f} ms ({100 * t.sync_answer_s / window:4.0f} %)  "
                  f"{t.period_s * 1e3:6.3f} / {period * 1e3:5.1f} ms ({100 * t.period_s / period:4.0f} %)"
                  f"   {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
