"""One-off timing (2026-12-17; not part of the package): the matcher's own work after one
library change at 100,000 random rows, `matcher.apply` and `matcher.nearest` called directly,
median and max of 20 calls in ms (docs/benchmarks.md, "The matcher's own work is not that tail").
Run from the checkout root: PYTHONPATH=. .venv/bin/python docs/results/matcher-after-change.py
"""

import time
import uuid
from collections.abc import Callable

import numpy as np

from app.library import matcher
from app.library.features import FEATURES


def timed(f: Callable[[], object], reps: int = 20) -> tuple[float, float]:
    ms = []
    for _ in range(reps):
        t = time.perf_counter()
        f()
        ms.append(1000 * (time.perf_counter() - t))
    return round(float(np.median(ms)), 2), round(max(ms), 2)


rng = np.random.default_rng(0)
n, w = 100_000, len(FEATURES)
ids = sorted(uuid.uuid4().hex for _ in range(n))
features = rng.random((n, w))
snap = matcher.build("t", ids, ["crl_cbam"] * n, features, version=1)
new, old = uuid.uuid4().hex, ids[500]
inside = rng.random((1, w)) * 0.5 + 0.25
wider = inside.copy()
wider[0, 0] = 1.5  # past every row's maximum: the range, and so the scaling, moves


def change(changed: list[str], rows: list[str], matrix: np.ndarray) -> matcher.Snapshot:
    algorithms = ["crl_cbam"] * len(rows)
    return matcher.apply(snap, changed, rows, algorithms, matrix, token="u", version=2)


print("append inside the range", timed(lambda: change([new], [new], inside)))
print("append widening the range", timed(lambda: change([new], [new], wider)))
print("replaced choice (same row)", timed(lambda: change([old], [old], features[500:501].copy())))
print("quarantine", timed(lambda: change([old], [], np.zeros((0, w)))))
query = {f: float(v) for f, v in zip(FEATURES, rng.random(w) * 0.5 + 0.25, strict=True)}
print("query, fresh tree", timed(lambda: matcher.nearest(snap, query, 5)))
after_inside, after_wider = change([new], [new], inside), change([new], [new], wider)
print("query after the append inside", timed(lambda: matcher.nearest(after_inside, query, 5)))
print("query after the widening append", timed(lambda: matcher.nearest(after_wider, query, 5)))
