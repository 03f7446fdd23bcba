#!/usr/bin/env python3
"""Write a long 16-bit SER video with a timestamp trailer and a TOML sidecar, for measuring what a
night's video costs satd (the reader's peak memory and time).

The frames are 256x256: a Gaussian blob drifting across sensor noise, one frame every 0.1 s from
2026-12-11T14:40:00Z. The sidecar names the target 99001, so the frames form one pass.

Usage (numpy needed; about 14 s and 1.3 GB for 10 000 frames):
    python3 scripts/make_long_ser.py DROP/night.ser 10000
    /usr/bin/time -f '%M KiB %e s' target/release/satd --state-dir ST ingest DROP
    /usr/bin/time -f '%M KiB %e s' target/release/satd --state-dir ST --output-dir OUT \
        --set train.time_budget_s=20 reprocess 99001-20261211T144000Z
    /usr/bin/time -f '%M KiB %e s' target/release/satd --set train.time_budget_s=20 train DROP/night.ser --out M
"""
import struct
import sys

import numpy as np

TICKS_AT_UNIX_EPOCH = 621355968000000000  # .NET ticks (100 ns since 0001-01-01) at 1970-01-01
START_UNIX_S = 1797000000                 # 2026-12-11T14:40:00Z


def main():
    out, n = sys.argv[1], int(sys.argv[2])
    w = h = 256
    ticks0 = TICKS_AT_UNIX_EPOCH + START_UNIX_S * 10_000_000
    # LuID, ColorID 0 (mono), LittleEndian flag 0 (little-endian data, the de-facto convention),
    # width, height, depth 16, frame count; observer/instrument/telescope; local and UTC start.
    header = (b"LUCAM-RECORDER" + struct.pack("<7i", 0, 0, 0, w, h, 16, n)
              + b"satd".ljust(40, b"\0") * 3 + struct.pack("<2q", ticks0, ticks0))
    assert len(header) == 178
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:h, 0:w]
    with open(out, "wb") as f:
        f.write(header)
        for k in range(n):
            cx = 60 + 136 * k / n
            img = 500 + 20000 * np.exp(-((xx - cx) ** 2 + (yy - 128) ** 2) / 200.0) + rng.normal(0, 20, (h, w))
            f.write(np.clip(img, 0, 65535).astype("<u2").tobytes())
        f.write(np.array([ticks0 + k * 1_000_000 for k in range(n)], dtype="<i8").tobytes())
    with open(out[:-4] + ".toml", "w") as f:
        f.write('target = "99001"\nexposure_s = 0.05\n')


if __name__ == "__main__":
    main()
