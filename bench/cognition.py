"""`make bench-cognition`: the case library measured on success (issue 13), in three parts, each
its own process (each uses its own PostgreSQL bench database) and its own section of
docs/benchmarks.md:
- `python -m bench.transfer`: env steps until 80 % validation success on scenarios not in the
  library, for the library's pick (with its warm start), the same configuration from scratch
  (the pick without transfer, here also the registry defaults) and cold Optuna TPE;
- `python -m bench.self_learning`: a library seeded from six presets by `cogrl library seed`, then
  self-learning cycles on a real worker, and the choices they change;
- selection latency (`bench.cognition_latency`): `POST /v1/recommendations` at 1k to 100k cases,
  after library changes, idle and under load.

The first two keep every finished run under bench/out/ and resume where they stopped; run the
same command again. An earlier version of this bench measured a reward target on tiny
formations, because nothing succeeded then; it is gone with the reason for it.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    for module in ("bench.transfer", "bench.self_learning"):
        subprocess.run([sys.executable, "-m", module], cwd=ROOT, check=True)
    from bench.cognition_latency import latency, say
    from bench.cognition_report import write_report

    pg = os.environ.get("COGRL_BENCH_PG", "postgresql+psycopg://postgres@127.0.0.1:5432")
    say(f"selection latency; load average before: {os.getloadavg()}")
    write_report(latency(pg, (1_000, 10_000, 100_000), 400, say, load=True))


if __name__ == "__main__":
    main()
