"""InOutDoor-Sim generation speed (frames/s) and peak memory, at two dataset sizes.

Runs `adafuse synth` in fresh processes so that each size's peak memory is its own; memory
that stays flat between the sizes shows that frames stream to disk.

    .venv/bin/python benchmarks/synth_speed.py [--frames 120 480] [--size 640x480] [--workers N]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _child(frames: int, size: str, workers: int | None) -> None:
    from adafuse.data.synth.dataset import SynthConfig, generate_dataset, parse_size

    cfg = SynthConfig.resolve(preset="default", frames=frames, size=parse_size(size))
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        generate_dataset(Path(tmp) / "ds", cfg, workers=workers, progress=False,
                         contact_sheet=False)
        elapsed = time.perf_counter() - start
    peak_self = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    peak_child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(json.dumps({"frames": frames, "seconds": elapsed, "fps": frames / elapsed,
                      "peak_mib_main": peak_self, "peak_mib_worker": peak_child}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, nargs="+", default=[240, 1408])
    parser.add_argument("--size", default="640x480")
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        _child(args.child, args.size, args.workers)
        return
    # Warm the numba cache once so no size pays the one-off compilation.
    subprocess.run([sys.executable, __file__, "--child", "24", "--size", "160x120"], check=True,
                   capture_output=True)
    print(f"InOutDoor-Sim at {args.size}, default preset route")
    print(f"{'frames':>7} {'seconds':>8} {'frames/s':>9} {'peak MiB main':>14} "
          f"{'peak MiB worker':>16}")
    for n in args.frames:
        cmd = [sys.executable, __file__, "--child", str(n), "--size", args.size]
        if args.workers:
            cmd += ["--workers", str(args.workers)]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        r = json.loads(out.strip().splitlines()[-1])
        print(f"{r['frames']:7d} {r['seconds']:8.1f} {r['fps']:9.1f} {r['peak_mib_main']:14.0f} "
              f"{r['peak_mib_worker']:16.0f}")


if __name__ == "__main__":
    main()
