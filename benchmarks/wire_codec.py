"""Cost of the wire format: encode and decode time per output sample, and its size.

The observer decodes and validates every sample on one thread; this bounds how many samples
per second one observer process can take before any estimation work.

Usage::

    python benchmarks/wire_codec.py [--outputs R] [--n N]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from etpo.shared.event_law import TRIGGER_LOWER, Event  # noqa: E402
from etpo.shared.wire import decode_sample, encode_sample  # noqa: E402

DESIGN_ID = "f5c715ffed5f71da"
SESSION = 0x9ABCDEF0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--outputs", type=int, default=1, help="outputs per sample (r)")
    p.add_argument("--n", type=int, default=100_000, help="samples per measurement")
    args = p.parse_args()
    rng = np.random.default_rng(0)
    events = [Event(k, 0.01 * k, rng.uniform(0, 1, args.outputs), TRIGGER_LOWER, 0) for k in range(args.n)]
    t0 = time.perf_counter()
    payloads = [encode_sample(DESIGN_ID, SESSION, ev) for ev in events]
    t1 = time.perf_counter()
    for b in payloads:
        decode_sample(b, design_id=DESIGN_ID, n_outputs=args.outputs)
    t2 = time.perf_counter()
    sizes = [len(b) for b in payloads]
    print(f"r = {args.outputs}, {args.n} samples")
    print(f"  size    min {min(sizes)} B, max {max(sizes)} B, mean {np.mean(sizes):.1f} B")
    print(f"  encode  {1e6 * (t1 - t0) / args.n:.2f} us per sample")
    print(f"  decode  {1e6 * (t2 - t1) / args.n:.2f} us per sample (with full validation)")


if __name__ == "__main__":
    main()
