"""Run every benchmark script in this folder, one after the other (``make bench``).

Each script writes ``benchmarks/results/<name>.json`` and ``<name>.md``; see ``benchmarks/README.md``.
Pass script names to run a subset: ``python benchmarks/run_all.py factorization refine``.
"""

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
#: the benchmarks of benchmarks/README.md (the one-off measurements in experiments/ are run by hand)
SCRIPTS = ["factorization", "lowrank", "refine", "layout_crossover", "studies", "flow", "tracking"]
SCRIPTS += ["tracking_temple", "bundle", "bundle_scale", "colmap", "images_to_cameras", "compile"]
SCRIPTS += ["sift_tracks"]


def main(argv: list[str]) -> int:
    names = argv or SCRIPTS
    failed = []
    for name in names:
        script = HERE / f"{name}.py"
        if not script.exists():
            print(f"skip {name}: {script} not found")
            continue
        print(f"== {name}", flush=True)
        if subprocess.call([sys.executable, str(script)]) != 0:
            failed.append(name)
    if failed:
        print("failed:", ", ".join(failed))
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
