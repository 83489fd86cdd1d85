"""`make bench-sim`: agent-steps per second of sim.World beside mpe2 and VMAS, measured in one run.

A step here is everything a learner gets: move, collisions, slots, the optimal assignment, reward,
success, auto-reset of finished environments and the full observation (grid, vector, adjacency).
The peers are timed by their own scripts in ../shared/peers (imported, not copied), with random
actions and reset excluded, as their README describes. Writes its section of docs/benchmarks.md.

    python -m bench.sim [--seconds 2] [--repeats 3] [--no-peers] [--no-write]
"""

from __future__ import annotations

import contextlib
import importlib
import itertools
import platform
import statistics
import sys
import tracemalloc
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from bench import report
from bench.runner import Host, Stopwatch, time_case
from sim import World, preset, set_threads
from sim.assignment import match, slots
from sim.observation import observe
from sim.spec import ScenarioSpec
from sim.world import agent_contacts, move

ROOT = Path(__file__).resolve().parent.parent
PEERS = ROOT.parent / "shared" / "peers"
TEAMS = (5, 15, 50)
BATCHES = (1, 64, 1024)


def scenario(n: int) -> ScenarioSpec:
    """The formation presets; 50 agents need the 6 m map (their ring, R_k = 2.4 m, fits no 3 m map)."""
    if n in (5, 10, 15):
        return preset(f"formation-{n}")
    return preset("formation-5-6m", n_agents=n)


def time_ours(spec: ScenarioSpec, batch: int, seconds: float, threads: int = 1) -> float:
    """Agent-steps per second of World.step over about `seconds`, on `threads` of numba's."""
    set_threads(threads)
    try:
        world = World(spec, batch, seed=0)
        bank = np.random.default_rng(1).integers(0, 5, (32, batch, spec.n_agents))
        calls = itertools.count()
        timing = time_case(
            lambda: world.step(bank[next(calls) % 32]), seconds=seconds, min_calls=3, warmup=3
        )
    finally:
        set_threads(1)
    return timing.rate(batch * spec.n_agents)


def step_memory(spec: ScenarioSpec, batch: int) -> tuple[float, float]:
    """(MB held by the world between steps, peak MB while stepping), traced by tracemalloc."""
    tracemalloc.start()
    world = World(spec, batch, seed=0)
    actions = np.random.default_rng(1).integers(0, 5, (batch, spec.n_agents))
    out = world.step(actions)
    del out
    held = tracemalloc.get_traced_memory()[0]
    tracemalloc.reset_peak()
    _held_result = world.step(actions)  # alive while the peak is read
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return held / 2**20, peak / 2**20


def step_parts(spec: ScenarioSpec, batch: int) -> dict[str, float]:
    """Milliseconds of each part of a step (the profile the optimisation started from)."""
    world = World(spec, batch, seed=0)
    for a in np.random.default_rng(2).integers(0, 5, (10, batch, spec.n_agents)):
        world.step(a)
    state = world.state
    actions = np.random.default_rng(3).integers(0, 5, (batch, spec.n_agents))
    pos, _ = move(spec, state, actions)
    s = slots(spec, pos, state.landmarks)
    parts = {
        "move (walls, obstacles)": lambda: move(spec, state, actions),
        "agent contacts": lambda: agent_contacts(spec, pos),
        "ring slots": lambda: slots(spec, pos, state.landmarks),
        "assignment (compiled, batched)": lambda: match(pos, s),
        "observation (grid, vector, adjacency)": lambda: observe(spec, state._replace(pos=pos), s),
        "whole step": lambda: world.step(actions),
    }
    return {name: time_case(fn, repeats=5).median_ms for name, fn in parts.items()}


def assignment_methods(n: int, batch: int) -> dict[str, float]:
    """Milliseconds per batch: scipy once per environment against our batched compiled solver."""
    from scipy.optimize import linear_sum_assignment

    spec = scenario(n)
    world = World(spec, batch, seed=0)
    for a in np.random.default_rng(2).integers(0, 5, (10, batch, n)):
        world.step(a)
    pos = world.state.pos
    s = slots(spec, pos, world.state.landmarks)

    def scipy_loop() -> None:
        diff = pos[:, :, None, :] - s[:, None, :, :]
        cost = np.sqrt(np.einsum("bijd,bijd->bij", diff, diff))
        for b in range(batch):
            linear_sum_assignment(cost[b])

    return {
        "scipy per env": time_case(scipy_loop, repeats=3).median_ms,
        "batched": time_case(lambda: match(pos, s), repeats=3).median_ms,
    }


@contextlib.contextmanager
def peer_module(name: str) -> Iterator[Any]:
    """Import a peer script; they read sys.argv at import, so give them a bare one."""
    argv, sys.argv = sys.argv, [name]
    sys.path.insert(0, str(PEERS))
    try:
        yield importlib.import_module(name)
    finally:
        sys.argv = argv
        sys.path.remove(str(PEERS))


def time_peers(seconds: float, repeats: int) -> dict[str, list[float]]:
    """Agent-steps/s of mpe2 (1 env), VMAS (CPU) and the bare NumPy ceiling, one value per repeat."""
    out: dict[str, list[float]] = {}
    with peer_module("bench_mpe") as mpe:
        from mpe2 import simple_formation_v1, simple_spread_v3

        for _ in range(repeats):
            for mod in (simple_formation_v1, simple_spread_v3):
                for n in (5, 15):
                    r = mpe.bench(mod, n, 25, seconds)
                    out.setdefault(f"mpe2 {r['env']}|{n}|1", []).append(r["agent_steps_per_s"])
    with peer_module("bench_vmas") as vmas_bench:
        import torch

        torch.set_grad_enabled(False)
        vmas_bench.SCEN = "simple_spread"
        threads = torch.get_num_threads()
        # Its default (one torch thread a core) and one thread, as our step uses: on a loaded
        # machine the default suffers most from oversubscription.
        for label, count in ((f"{threads} torch threads", threads), ("1 torch thread", 1)):
            torch.set_num_threads(count)
            for _ in range(repeats):
                for n in (5, 15):
                    for envs in (1, 1024):
                        r = vmas_bench.bench(n, envs, seconds)
                        out.setdefault(f"VMAS simple_spread (CPU, {label})|{n}|{envs}", []).append(
                            r["agent_steps_per_s"]
                        )
        torch.set_num_threads(threads)
    with peer_module("bench_numpy_opt") as bare:
        for _ in range(repeats):
            for n in (5, 15):
                r = bare.bench(1024, n, seconds)
                out.setdefault(
                    f"bare NumPy step, no observation or assignment (ceiling)|{n}|1024", []
                ).append(r["agent_steps_per_s"])
    return out


def fmt(x: float) -> str:
    if x >= 1e6:
        return f"{x / 1e6:.2f}M"
    if x >= 1e3:
        return f"{x / 1e3:.1f}k"
    return f"{x:.0f}"


def main(argv: list[str] | None = None) -> None:
    ap = report.parser(__doc__)
    ap.add_argument(
        "--seconds", type=float, default=2.0, help="timing per configuration and repeat"
    )
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-peers", action="store_true", help="skip mpe2 and VMAS (no ratios then)")
    args = ap.parse_args(argv)
    before, clock = Host.now(), Stopwatch()

    # Ours on one thread (what a worker uses) and on every core, as VMAS is timed on 1 and 2.
    threads = sorted({1, min(2, before.cores)})
    for t in threads:  # compile (or load) the kernels, serial and threaded
        set_threads(t)
        World(scenario(5), 2, seed=0).step(np.zeros((2, 5), dtype=int))
    set_threads(1)
    ours: dict[tuple[int, int, int], list[float]] = {}
    for rep in range(args.repeats):
        for t in threads:
            for n in TEAMS:
                for b in BATCHES:
                    rate = time_ours(scenario(n), b, args.seconds, t)
                    ours.setdefault((t, n, b), []).append(rate)
                    print(f"ours rep {rep} threads={t} N={n} B={b}: {fmt(rate)} agent-steps/s")
    by_threads = {k: statistics.median(v) for k, v in ours.items()}
    med = {(n, b): by_threads[(1, n, b)] for n in TEAMS for b in BATCHES}
    best = {(n, b): max(by_threads[(t, n, b)] for t in threads) for n in TEAMS for b in BATCHES}
    peers = {} if args.no_peers else time_peers(args.seconds, args.repeats)
    peer_med = {k: statistics.median(v) for k, v in peers.items()}
    held, peak = step_memory(scenario(15), 1024)
    parts = step_parts(scenario(15), 1024)
    assign = {n: assignment_methods(n, 1024) for n in TEAMS}

    lines = [
        f"Measured by `make bench-sim` ({clock.wall_s:.0f} s) on {before.describe(Host.now())}, "
        f"Python {platform.python_version()}, NumPy {np.__version__}. What else shares the cores "
        "(the load average over 1 / 5 / 15 min) moves the figures, the ratios less so, since every "
        f"column ran in this one run. Medians of {args.repeats} repeats of ~{args.seconds:g} s each.",
        "",
        "Agent-steps per second (environment steps x N over all environments of a batch). Ours: a full step "
        "(move, collisions, assignment, reward, auto-reset, full observation) of formation control, N = 5 and "
        "15 on the 3 m presets, N = 50 on a 6 m map (its ring does not fit in 3 m). Peers: random actions, "
        "reset excluded; VMAS's actions are Discrete(9), ours and mpe2's Discrete(5).",
        "",
    ]
    sims = [
        (
            "cogrl sim" + ("" if t == 1 else f" ({t} numba threads, sim.set_threads)"),
            n,
            *(fmt(by_threads[(t, n, b)]) for b in BATCHES),
        )
        for t in threads
        for n in TEAMS
    ]
    for key in sorted({k.rsplit("|", 1)[0] for k in peer_med}):
        name, team = key.split("|")
        cells = [fmt(peer_med[f"{key}|{b}"]) if f"{key}|{b}" in peer_med else "" for b in BATCHES]
        sims.append((name, team, *cells))
    lines += [*report.table(("simulator", "N", *(f"B = {b}" for b in BATCHES)), sims), ""]
    growth = (1 / med[(50, 1024)]) / (1 / med[(5, 1024)])
    rows = [
        (
            "memory at B = 1024, N = 15: held between steps / peak during a step (tracemalloc)",
            f"{held:.0f} MB / {peak:.0f} MB",
            "< 300 MB",
        ),
        ("cost per agent-step, N = 50 over N = 5, B = 1024", f"{growth:.1f}x", "< 3x"),
    ]
    if peer_med:
        vmas, vmas5 = (
            max(
                (v for k, v in peer_med.items() if k.startswith("VMAS") and k.endswith(end)),
                default=None,
            )
            for end in ("|15|1024", "|5|1024")
        )
        form15, form5 = (
            peer_med.get("mpe2 simple_formation_v1|15|1"),
            peer_med.get("mpe2 simple_formation_v1|5|1"),
        )
        for place, (n, ref, goal) in enumerate(((15, vmas, 5), (5, vmas5, 2))):
            if ref:
                rows.insert(
                    place,
                    (
                        f"B = 1024, N = {n} over VMAS at 1024 envs (each at its faster thread "
                        "setting)",
                        f"{best[(n, 1024)] / ref:.1f}x",
                        f">= {goal}x",
                    ),
                )
        if form15:
            rows.insert(
                1,
                (
                    "B = 1024, N = 15 over mpe2 simple_formation_v1, 1 env",
                    f"{med[(15, 1024)] / form15:.0f}x",
                    ">= 100x",
                ),
            )
        for n, ref in ((5, form5), (15, form15)):
            if ref:
                rows.insert(
                    3,
                    (
                        f"B = 1, N = {n}: step time of mpe2 simple_formation_v1 over ours",
                        f"{med[(n, 1)] / ref:.1f}x",
                        ">= 1x",
                    ),
                )
    lines += report.table(("ratio", "measured", "target"), rows)
    lines += [
        "",
        "Where a step's time goes at B = 1024, N = 15 (median ms of 5 calls):",
        "",
        *report.table(("part", "ms"), ((k, f"{v:.1f}") for k, v in parts.items())),
    ]
    lines += [
        "",
        "The assignment, ms per batch of 1024 environments (states after 10 random steps): scipy's "
        "`linear_sum_assignment` called once per environment against our compiled batch running the "
        "same algorithm:",
        "",
        *report.table(
            ("N", "scipy per environment", "batched"),
            ((n, f"{a['scipy per env']:.1f}", f"{a['batched']:.1f}") for n, a in assign.items()),
        ),
    ]
    print()
    report.publish(
        "sim", "\n".join(lines), "Simulator (`make bench-sim`)", write_docs=not args.no_write
    )


if __name__ == "__main__":
    main()
