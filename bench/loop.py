"""`make bench-loop`: the speed of the whole training loop (collection, updates and curve points)
per algorithm at N = 8 (containment-8) and N = 15 (formation-15), and crl_cbam's time to success.

Loop speed keeps the learning goals' settings: registry defaults, so n_envs 8, batch 32 and one
update per vector step for the replay learners, at one torch thread (what each of the bench's two
parallel runs gets). Time to success trains crl_cbam at its defaults on formation-5 and evaluates
30 validation episodes every `--every` env steps, outside the clock: the figure is the training
wall time at the first point at or above 90 %.

    python -m bench.loop [--budget 3000] [--threads 1] [--label after] [--time-to-success] [--algorithms a,b]
                         [--device cuda]

`--label` names the column; run the same script from an older checkout (PYTHONPATH=that tree) for
the "before" column. `--device cuda` trains the same runs on a GPU (COGRL_DEVICE's values), the
card named in the label's host line: run it beside a `--device cpu` label on the same machine. Results go to bench/out/loop/<label>.json; `--report` writes the table into
docs/benchmarks.md from every label there.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from bench import report
from bench.runner import Host, Stopwatch
from learn import registry
from sim import preset

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "out" / "loop"
PRESETS = ("containment-8", "formation-15")


def loop_speed(
    algorithm: str, preset_name: str, budget: int, device: str = "cpu"
) -> dict[str, Any]:
    from learn.training import train

    spec = preset(preset_name)
    # Updates from the first vector step that has a minibatch, so the figure is the steady loop.
    replay = "learning_starts" in registry.get(algorithm).params.model_fields
    clock = Stopwatch()
    hp = {"learning_starts": 256} if replay else {}
    out = train(spec, algorithm, hp, budget, seed=0, device=device)
    wall = clock.wall_s
    return {
        "algorithm": algorithm,
        "preset": preset_name,
        "n_agents": spec.n_agents,
        "env_steps": out.env_steps,
        "updates": out.updates,
        "wall_s": round(wall, 2),
        "agent_steps_per_s": round(out.env_steps * spec.n_agents / wall, 1),
    }


def time_to_success(
    budget: int,
    every: int,
    seed: int,
    threads: int,
    target: float = 90.0,
    hp: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Training wall time until 30 validation episodes first reach `target` % success, at the
    registry defaults or with `hp` over them."""
    import torch

    torch.set_num_threads(threads)
    from learn.common import Cancelled, Progress
    from learn.training import train
    from sim.evaluation import evaluate, validation_seeds

    spec = preset("formation-5")
    points: list[dict[str, float]] = []
    clock = Stopwatch()
    state: dict[str, Any] = {"next": every}

    def progress(p: Progress) -> None:
        if p.env_steps < state["next"] or p.policy is None:
            return
        state["next"] += every
        with clock.paused():
            result, _ = evaluate(p.policy(), spec, 30, validation_seeds(30))
        points.append(
            {
                "env_steps": p.env_steps,
                "wall_s": round(clock.wall_s, 1),
                "success_rate": result.success_rate,
            }
        )
        print(
            f"  {p.env_steps} env steps, {points[-1]['wall_s']} s: {result.success_rate:.0f} %",
            flush=True,
        )
        if result.success_rate >= target:
            raise Cancelled()

    try:
        train(spec, "crl_cbam", hp or {}, budget, seed, progress=progress)
    except Cancelled:
        pass
    hit = next((p for p in points if p["success_rate"] >= target), None)
    return {
        "seed": seed,
        "target": target,
        "every": every,
        "threads": threads,
        "budget": budget,
        "hp": hp or {},
        "points": points,
        "wall_s": hit["wall_s"] if hit else None,
        "env_steps": hit["env_steps"] if hit else None,
    }


def card(device: str) -> str:
    """The GPU a label's runs trained on, for its host line ("" on the CPU)."""
    from learn.common import resolve_device

    where = resolve_device(device)  # a device this machine lacks is refused by name, here
    if where.type == "cpu":
        return ""
    import torch

    return f", trained on {torch.cuda.get_device_name(where)} ({where})"


def label_host(label: dict[str, Any]) -> str:
    """Where a label ran; labels from before `host` was kept name the machine and load apart."""
    if "host" in label:
        return label["host"]
    return (
        f"{label['machine']}, {label['threads']} torch thread(s), load before "
        f"{label['load_before']}"
    )


def table(out: Path) -> str:
    labels = {p.stem: json.loads(p.read_text()) for p in sorted(out.glob("*.json"))}
    if not labels:
        return ""
    # By thread count, the older code ("before...") first within each.
    names = sorted(labels, key=lambda n: (labels[n]["threads"], not n.startswith("before"), n))
    rows = []
    for a in registry.ALGORITHMS:
        for p in PRESETS:
            cells = []
            for n in names:
                row = next(
                    (r for r in labels[n]["loop"] if r["algorithm"] == a and r["preset"] == p), None
                )
                cells.append(f"{row['agent_steps_per_s']:,.0f}" if row else "–")
            rows.append((a, preset(p).n_agents, *cells))
    head = ("algorithm", "N", *(f"{n} (agent-steps/s)" for n in names))
    notes = [
        f"- `{n}`: {label_host(labels[n])}, {labels[n]['budget']:,} env steps per run, finished "
        f"{labels[n]['finished_at']}"
        for n in names
    ]

    def settings(t: dict[str, Any]) -> str:
        return (
            f"{json.dumps(t['hp'])} over the registry defaults"
            if t.get("hp")
            else "registry defaults"
        )

    tts = [
        f"- `{n}`: crl_cbam on formation-5 (seed {t['seed']}, budget {t.get('budget', 0):,}, {t.get('threads', 1)} "
        f"threads, {settings(t)}) first reached {t['target']:.0f} % on 30 validation episodes after {t['wall_s']} s of training "
        f"({t['env_steps']:,} env steps); points: "
        + ", ".join(f"{p['env_steps']:,}: {p['success_rate']:.0f} %" for p in t["points"])
        for n in names
        for t in labels[n].get("time_to_success", [])
        if t.get("wall_s") is not None
    ]
    return "\n".join(report.table(head, rows) + [""] + notes + ([""] + tts if tts else []))


def main(argv: list[str] | None = None) -> None:
    ap = report.parser(__doc__)
    ap.add_argument("--budget", type=int, default=3000, help="env steps per loop-speed run")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--label", default="after")
    ap.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (COGRL_DEVICE's values)")
    ap.add_argument("--algorithms", default=",".join(registry.ALGORITHMS))
    ap.add_argument(
        "--time-to-success", action="store_true", help="also time crl_cbam to 90 %% on formation-5"
    )
    ap.add_argument("--tts-seeds", type=int, default=1)
    ap.add_argument(
        "--tts-hp",
        type=json.loads,
        default={},
        help="hyperparameters over the registry defaults for the time to success (JSON)",
    )
    ap.add_argument("--tts-every", type=int, default=4000)
    ap.add_argument("--tts-budget", type=int, default=40000)
    ap.add_argument(
        "--tts-threads",
        type=int,
        default=2,
        help="torch threads for the time to success (2 idle cores)",
    )
    ap.add_argument(
        "--report", action="store_true", help="only write docs/benchmarks.md from bench/out/loop"
    )
    args = ap.parse_args(argv)
    OUT.mkdir(parents=True, exist_ok=True)
    if not args.report:
        import torch

        torch.set_num_threads(args.threads)
        path = OUT / f"{args.label}.json"
        # A later call with the same label adds to it (e.g. the time to success on its own).
        record: dict[str, Any] = (
            json.loads(path.read_text())
            if path.exists()
            else {
                "host": Host.now().describe() + card(args.device),
                "threads": args.threads,
                "budget": args.budget,
                "loop": [],
            }
        )
        for a in [a for a in args.algorithms.split(",") if a]:
            for p in PRESETS:
                row = loop_speed(a, p, args.budget, args.device)
                print(json.dumps(row), flush=True)
                record["loop"] = [
                    r for r in record["loop"] if (r["algorithm"], r["preset"]) != (a, p)
                ] + [row]
        if args.time_to_success:
            record["time_to_success"] = [
                time_to_success(
                    args.tts_budget, args.tts_every, s, args.tts_threads, hp=args.tts_hp
                )
                for s in range(args.tts_seeds)
            ]
        record["finished_at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        path.write_text(json.dumps(record, indent=1))
    heading = "Training loop (`make bench-loop`)"
    report.publish("loop", table(OUT), heading, write_docs=not args.no_write)


if __name__ == "__main__":
    main()
