"""hope-convert egopressure on synthetic sequences in the release's layout, one worker: camera-frames per second
(the target is 200 per core), and the peak resident memory as the number of sequences grows (flat: a sequence
is read batch by batch and only one is in memory). Runs in under a minute.

    python benchmarks/bench_egopressure.py [--sequences 4] [--frames 60]
"""
from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sequences", type=int, default=4)
    parser.add_argument("--frames", type=int, default=60)
    args = parser.parse_args()

    from converters.conversion import run_conversion
    from converters.egopressure import synth
    from converters.egopressure.convert import EgoPressureConverter
    from hope_data.standin import write_standin_mano
    from hope_data.synth.world import make_sequences

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        write_standin_mano(tmp / "mano", seed=0)
        seqs = make_sequences(synth.PLAN, args.sequences, args.frames, 0, tmp / "mano", width=640, height=360,
                              constraints=synth.release_constraints, render=True)
        synth.write(tmp / "raw", seqs, mano_dir=tmp / "mano", participants=[f"p_{i + 1:03d}" for i in range(len(seqs))])
        results = []
        for n in (1, args.sequences):
            conv = EgoPressureConverter(tmp / "raw", tmp / "mano", mano_uv=tmp / "raw" / "mano_uv")
            start = time.perf_counter()
            report = run_conversion(conv, tmp / f"out{n}", limit=n, progress=False)
            seconds = time.perf_counter() - start
            results.append((n, report.frames, seconds, _rss_mb()))
        for n, frames, seconds, rss in results:
            print(f"{n} sequence(s): {frames} camera-frames in {seconds:.2f} s = {frames / seconds:.0f} "
                  f"camera-frames/s (1 worker), peak RSS so far {rss:.0f} MB")
        _, frames, seconds, _ = results[-1]
        print(f"egopressure: {frames / seconds:.0f} camera-frames/s per core (target 200)")


if __name__ == "__main__":
    main()
