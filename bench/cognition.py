"""`make bench-cognition`: the case library measured on success, in three parts, each its own
process (each uses its own PostgreSQL bench database) and its own section of docs/benchmarks.md:
- `python -m bench.warm_start`: env steps until 80 % validation success on scenarios not in the
  library, for the library's pick (with its warm start), the same configuration from scratch
  (the pick without a warm start, here also the registry defaults) and cold Optuna TPE;
- `python -m bench.self_learning`: a library seeded from six presets by `cogrl library seed`, then
  self-learning cycles on a real worker, and the choices they change;
- selection latency (`bench.cognition_latency`): `POST /v1/recommendations` at 1k to 100k cases,
  after library changes, idle and under load.

The first two keep every finished run under bench/out/ and resume where they stopped; run the
same command again. An earlier version of this bench measured a reward target on tiny
formations, because nothing succeeded then; it is gone with the reason for it.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from bench import cognition_latency, report

ROOT = Path(__file__).resolve().parent.parent


def main(argv: list[str] | None = None) -> None:
    args = report.parser(__doc__).parse_args(argv)
    dry = ["--no-write"] if args.no_write else []
    for module in ("bench.warm_start", "bench.self_learning"):
        subprocess.run([sys.executable, "-m", module, *dry], cwd=ROOT, check=True)
    cognition_latency.main(["--load"] + ([] if args.no_write else ["--write"]))


if __name__ == "__main__":
    main()
