"""`python -m bench.diagnose POLICY_FILE --preset containment-8`: why a trained policy fails.

Runs the evaluation protocol on validation seeds (never the test seeds the benchmarks report on),
records every episode and reads each failure with `sim.diagnosis`: near misses, agents stuck
against a wall or a body, and lost agents, with the farthest agent's behaviour over the last
steps and whether one move of it would have succeeded. POLICY_FILE is a policy as the service
stores it (`GET /v1/policies/{id}/checkpoint`, or bench/out/learn/policies/*.safetensors).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bench import report


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("policy", type=Path)
    ap.add_argument("--preset", required=True, help="scenario to evaluate on, e.g. containment-8")
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--json", action="store_true", help="one JSON object instead of the table")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from learn.training import evaluate, load_policy
    from sim import preset
    from sim.diagnosis import diagnose, summary
    from sim.evaluation import validation_seeds

    spec = preset(args.preset)
    result, recordings = evaluate(
        load_policy(args.policy.read_bytes()),
        spec,
        args.episodes,
        validation_seeds(args.episodes),
        record=args.episodes,
    )
    failures = diagnose(spec, recordings)
    total = summary(failures, args.episodes)
    if args.json:
        print(
            json.dumps(
                {
                    "evaluation": result.summary(),
                    "summary": total,
                    "failures": [f.to_dict() for f in failures],
                }
            )
        )
        return
    print(
        f"{args.preset}: {result.success_rate:.0f} % of {args.episodes} validation episodes, "
        f"{result.mean_steps:.1f} steps, {result.collisions:.1f} collisions per episode"
    )
    head = (
        "episode",
        "kind",
        "inside at end",
        "most inside",
        "farthest d (m)",
        "still",
        "blocked",
        "net move (m)",
        "one move succeeds",
        "anchor moves",
    )
    rows = [
        (
            f.episode,
            f.kind,
            f.inside_at_end,
            f.most_inside,
            f"{f.worst_distance:.2f}",
            f"{f.worst_still:.2f}",
            f"{f.worst_blocked:.2f}",
            f"{f.worst_net_move:.2f}",
            "yes" if f.one_move_succeeds else "no",
            f.anchor_moves,
        )
        for f in failures
    ]
    print("\n".join(report.table(head, rows)))
    print(json.dumps(total))


if __name__ == "__main__":
    main()
