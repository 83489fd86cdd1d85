"""`make bench-torchrl`: TorchRL's MAPPO (examples/torchrl_mappo.py) on formation-5, beside ours.

The same budget (40,000 env steps), training seeds (0, 1, 2) and evaluation (100 greedy episodes
on the test seeds 2e9 + i) as the CRL-CBAM rows of docs/results.md's formation table, with the
tutorial's untuned hyperparameters. Writes the "TorchRL MAPPO on our env" section of
docs/results.md; one seed after another, so the wall times are one process's on this host.
"""

from __future__ import annotations

import logging
from dataclasses import replace

from bench.learn import spread
from bench.report import DOCS, parser, table, write
from bench.runner import Host

SEEDS = (0, 1, 2)
BUDGETS = (40_000,)


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--frames", type=int, nargs="*", default=list(BUDGETS))
    ap.add_argument("--seeds", type=int, nargs="*", default=list(SEEDS))
    args = ap.parse_args()
    from examples.torchrl_mappo import Config, train  # torch and torchrl load only here

    logging.getLogger("torchrl").setLevel(logging.WARNING)

    before = Host.now()
    rows = []
    for frames in args.frames:
        outcomes = [train(replace(Config(), frames=frames, seed=s), 100)[0] for s in args.seeds]
        judged = [o.evaluation for o in outcomes if o.evaluation]
        curve = [[b["validation_success"] for b in o.batches] for o in outcomes]
        print(frames, [j["success_rate"] for j in judged], curve)
        rows.append(
            (
                "formation-5",
                "TorchRL MAPPO (tutorial settings)",
                f"{frames:,}",
                len(outcomes),
                spread([j["success_rate"] for j in judged], 0),
                spread([j["mean_reward"] for j in judged]),
                spread([j["mean_steps"] for j in judged], 1),
                spread([j["collisions"] for j in judged], 1),
                spread([o.wall_s for o in outcomes], 0),
            )
        )
    after = Host.now()
    head = (
        "preset",
        "algorithm",
        "env steps",
        "seeds",
        "success % (test)",
        "reward",
        "steps",
        "collisions",
        "wall s",
    )
    text = "\n".join(
        [
            f"Seeds {list(args.seeds)}; 100 greedy episodes on test seeds 2,000,000,000 + i, "
            "scored by sim.evaluation.evaluate, the function that scores the service's policies; "
            "mean ± standard deviation over seeds (as the formation table's). Hyperparameters: TorchRL's multi-agent PPO "
            "tutorial's, untuned (examples/torchrl_mappo.py `Config`); wall s covers training "
            "and the validation point after each batch. "
            f"Host: {before.describe(after)}.",
            "",
            *table(head, rows, "llrrrrrrr"),
        ]
    )
    print(text)
    if not args.no_write:
        write("torchrl", text, "TorchRL MAPPO on our env", doc=DOCS / "results.md")
        print("\nwrote the bench-torchrl section of docs/results.md")


if __name__ == "__main__":
    main()
