"""Scaling of ``sj.bundle_adjust``: seconds per LM iteration and peak memory against the observations.

Synthetic sequences of 2,000 frames (``sj.bundle.synthetic_sequence``, tracks of 10-40 frames, pinhole
camera with its intrinsics fixed) with 100k / 300k / 1M / 2.5M observations, PCG, a few LM steps with the
tolerances off, each size in a fresh process: seconds per LM and per CG iteration, one-shot time, peak RSS,
and the log-log slope of time per iteration against observations (1 is linear). The workers are those of
``bundle.py`` (its ``--scale`` part). Writes ``benchmarks/results/bundle_scale.json`` and ``.md``.

Usage::

    python benchmarks/bundle_scale.py [--sizes 100000 300000 1000000 2500000]
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bundle  # noqa: E402

if __name__ == "__main__":
    sys.argv[1:1] = ["--scale"]
    bundle.main()
