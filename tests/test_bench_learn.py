"""make bench-learn: a run writes its JSON once, the report reads only the JSONs, and the tables
list every algorithm of the registry under its title."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import pytest

import bench.learn as bench_learn
from learn import registry
from tests.test_learning_algorithms import tiny


def plan_args(**over: Any) -> argparse.Namespace:
    """bench.learn's parsed arguments as plan() reads them: Table 2, no filter, unless told."""
    return argparse.Namespace(
        **{
            "budget": None,
            "seeds": 3,
            "curve_seeds": 1,
            "experiments": {"table2"},
            "presets": "",
            "algorithms": "",
            "runs": "",
            **over,
        }
    )


def test_runs_write_json_once_and_the_report_reads_them(tmp_path: Path) -> None:
    runs = [
        {
            "key": f"{a}_formation-5_s0_b64",
            "algorithm": a,
            "variant": "",
            "preset": "formation-5",
            "seed": 0,
            "hp": tiny(a),
            "budget": 64,
            "evals": ["formation-5", "formation-10"],
        }
        for a in ("crl_cbam", "maddpg")
    ]
    first = [bench_learn.execute(r, 2, tmp_path) for r in runs]
    assert "cores, load average" in first[0]["host"]  # where it trained, in the record itself
    assert first[0]["eval"]["formation-10"]["episodes"] == 2
    assert first[1]["eval"]["formation-10"] is None  # MADDPG's critics are sized for n = 5
    assert bench_learn.execute(runs[0], 2, tmp_path) == json.loads(
        json.dumps(first[0])
    )  # skipped, not rerun
    assert first[0]["observation"] == bench_learn.OBSERVATION_VERSION
    # A record of an earlier observation is neither reused nor reported: it is rerun.
    path = tmp_path / "runs" / f"{runs[1]['key']}.json"
    path.write_text(json.dumps({**first[1], "observation": 1, "finished_at": "then"}))
    assert bench_learn.load(tmp_path, 64)[0] == [json.loads(json.dumps(first[0]))]
    again = bench_learn.execute(runs[1], 2, tmp_path)
    assert again["finished_at"] != "then" and again["eval"] == first[1]["eval"]  # same seed
    bench_learn.references(["formation-5"], 2, tmp_path)
    text = bench_learn.write_report(tmp_path, 64, 2, write_docs=False)
    assert "| formation-5 | CRL-CBAM | 1 |" in text and "scripted reference" in text
    assert "random policy" in text and "stand-still policy" in text
    assert f"Observation version {bench_learn.OBSERVATION_VERSION} " in text


def test_a_resumed_run_is_evaluated_on_the_maps_it_lacks_from_its_kept_policy(
    tmp_path: Path,
) -> None:
    run = {
        "key": "crl_cbam_formation-5_s0_b64",
        "algorithm": "crl_cbam",
        "variant": "",
        "preset": "formation-5",
        "seed": 0,
        "hp": tiny("crl_cbam"),
        "budget": 64,
        "evals": ["formation-5"],  # Table 2 alone
    }
    first = bench_learn.execute(run, 2, tmp_path)
    assert list(first["eval"]) == ["formation-5"]
    # The robustness experiment asks for the same run with one map more: no retraining.
    later = bench_learn.execute({**run, "evals": ["formation-5", "formation-10"]}, 2, tmp_path)
    assert later["finished_at"] == first["finished_at"] and later["curve"] == first["curve"]
    assert later["eval"]["formation-5"] == first["eval"]["formation-5"]
    assert later["eval"]["formation-10"]["episodes"] == 2
    saved = json.loads((tmp_path / "runs" / f"{run['key']}.json").read_text())
    assert saved["eval"] == later["eval"]
    # The same evaluation as a run that asked for both maps from the start.
    both = bench_learn.execute(
        {**run, "evals": ["formation-5", "formation-10"]}, 2, tmp_path / "both"
    )
    assert both["eval"] == later["eval"]


def test_the_report_loads_each_run_at_its_planned_budget(tmp_path: Path) -> None:
    # formation-5's extra-team variant trains twice the preset's budget (both teams' env steps).
    (tmp_path / "runs").mkdir()
    for key, variant, budget in (
        ("crl_cbam_formation-5_s0_b40000", "", 40000),
        ("crl_cbam-extra_team_8_formation-5_s0_b80000", "extra_team_8", 80000),
        ("crl_cbam_formation-5_s0_b64", "", 64),  # another budget's run
    ):
        record = {"key": key, "preset": "formation-5", "variant": variant, "budget": budget}
        record["observation"] = bench_learn.OBSERVATION_VERSION
        (tmp_path / "runs" / f"{key}.json").write_text(json.dumps(record))
    assert [r["key"] for r in bench_learn.load(tmp_path, None)[0]] == [
        "crl_cbam-extra_team_8_formation-5_s0_b80000",
        "crl_cbam_formation-5_s0_b40000",
    ]
    assert [r["key"] for r in bench_learn.load(tmp_path, 64)[0]] == ["crl_cbam_formation-5_s0_b64"]


def test_plan_covers_every_experiment_once() -> None:
    args = plan_args(budget=100, experiments={"table2", "curves", "robustness", "ablation"})
    keys = [r["key"] for r in bench_learn.plan(args)]
    # Table 2, curves, the ablation's three variants, and the robustness variants' one run each.
    assert len(keys) == len(set(keys)) == 4 * 2 * 3 + 4 * 2 + 3 + 2
    c8 = next(r for r in bench_learn.plan(args) if r["key"] == "crl_cbam_containment-8_s0_b100")
    assert c8["evals"] == ["containment-8", "containment-10", "containment-10-6m"]
    extra = next(r for r in bench_learn.plan(args) if r["variant"] == "extra_team_8")
    assert extra["hp"] == {"extra_team": 8} and extra["preset"] == "formation-5"
    assert extra["budget"] == 200  # both teams' env steps: the preset's budget for each
    assert extra["evals"] == ["formation-5", "formation-10", "formation-10-6m"]
    twelve = next(r for r in bench_learn.plan(args) if r["variant"] == "extra_team_12")
    assert (twelve["hp"], twelve["preset"], twelve["budget"]) == (
        {"extra_team": 12},
        "containment-8",
        100,  # both teams' env steps: the preset's budget over the two (docs/decisions.md)
    )
    assert twelve["evals"] == ["containment-8", "containment-10", "containment-10-6m"]


def test_presets_keep_only_the_runs_on_them() -> None:
    args = plan_args(seeds=1, presets="containment-8")
    runs = bench_learn.plan(args)
    assert sorted(r["algorithm"] for r in runs) == sorted(bench_learn.ALGORITHMS)
    assert {r["preset"] for r in runs} == {"containment-8"}


def test_algorithms_and_run_keys_keep_only_those_runs() -> None:
    def plan(**filters: str) -> list[dict[str, Any]]:
        return bench_learn.plan(plan_args(**filters))

    assert {r["algorithm"] for r in plan(algorithms="maddpg,transfer")} == {"maddpg", "transfer"}
    assert len(plan(algorithms="maddpg")) == 2 * 3  # two presets, three seeds
    keys = ["maddpg_containment-8_s1_b120000", "transfer_containment-14_s2_b150000"]
    assert [r["key"] for r in plan(runs=",".join(keys))] == keys
    assert plan(algorithms="transfer", runs=keys[0]) == []  # the filters intersect
    for bad in ({"algorithms": "dqn"}, {"runs": "maddpg_containment-8_s9_b120000"}):
        with pytest.raises(SystemExit, match="not in the plan"):
            plan(**bad)


def test_list_prints_the_plan_and_trains_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "runs").mkdir()
    done = {"observation": bench_learn.OBSERVATION_VERSION}
    (tmp_path / "runs" / "maddpg_containment-8_s0_b120000.json").write_text(json.dumps(done))
    (tmp_path / "runs" / "maddpg_containment-14_s0_b150000.json").write_text("{}")  # version 1
    bench_learn.main(
        ["--experiments", "table2", "--seeds", "1", "--algorithms", "maddpg", "--list"]
        + ["--out", str(tmp_path)]
    )
    lines = capsys.readouterr().out.split("\n")
    assert "maddpg_containment-8_s0_b120000 (done)" in lines
    assert "maddpg_containment-14_s0_b150000 (earlier observation: reruns)" in lines
    assert sorted(p.name for p in tmp_path.iterdir()) == ["runs"]  # no meta, no report


def test_quick_plan_is_crl_cbam_on_two_presets_with_robustness() -> None:
    args = plan_args(experiments={"quick"})
    runs = bench_learn.plan(args)
    assert [(r["algorithm"], r["preset"], r["seed"], r["budget"]) for r in runs] == [
        ("crl_cbam", p, 0, bench_learn.BUDGETS[p]) for p in ("formation-5", "containment-8")
    ]
    assert runs[1]["evals"] == ["containment-8", "containment-10", "containment-10-6m"]
    three = bench_learn.plan(plan_args(curve_seeds=3, experiments={"quick"}))
    assert sorted((r["preset"], r["seed"]) for r in three) == sorted(
        (p, s) for p in ("formation-5", "containment-8") for s in range(3)
    )


def test_the_algorithms_and_their_titles_are_the_registrys() -> None:
    assert bench_learn.ALGORITHMS == tuple(registry.ALGORITHMS)
    assert [bench_learn.TITLES[a] for a in bench_learn.ALGORITHMS] == [
        a.title for a in registry.ALGORITHMS.values()
    ]
    lines = bench_learn.speed_table(
        [
            {
                "algorithm": a,
                "preset": "containment-8",
                "variant": "",
                "n_agents": 8,
                "env_steps": 100,
                "agent_steps_per_s": 10.0,
                "updates": 5,
                "train_wall_s": 1.0,
            }
            for a in registry.ALGORITHMS
        ]
    )
    assert [line.split(" | ")[0] for line in lines[2:]] == [
        f"| {a.title}" for a in registry.ALGORITHMS.values()
    ]


def test_the_robustness_table_shows_the_extra_team_variant_beside_the_defaults() -> None:
    def summary(success: float) -> dict[str, float]:
        return {"success_rate": success, "mean_reward": -0.3, "mean_steps": 20.0}

    def run(variant: str, seed: int, zero_shot: float) -> dict[str, Any]:
        return {
            "algorithm": "crl_cbam",
            "preset": "formation-5",
            "variant": variant,
            "seed": seed,
            "n_agents": 5,
            "eval": {"formation-5": summary(100.0), "formation-10": summary(zero_shot)},
        }

    runs = [run("", 0, 40.0), run("extra_team_8", 0, 90.0), run("extra_team_8", 1, 96.0)]
    scripted = {"random": {}, "stay": {}}
    rows = [r for r in bench_learn.robustness_table(runs, scripted) if "formation-10 |" in r]
    assert rows[0].startswith("| formation-5 | formation-10 | CRL-CBAM | 1 | 40")
    assert rows[1].startswith("| formation-5 (extra_team 8; there: 100")
    assert "| 2 | 93" in rows[1]


def test_updates_to_success_needs_the_level_held_to_the_end() -> None:
    def curve(success: list[float], reward: list[float]) -> list[dict[str, Any]]:
        return [
            {"updates": 100 * (i + 1), "success_rate": s, "mean_reward": r}
            for i, (s, r) in enumerate(zip(success, reward, strict=True))
        ]

    # Formation-15's shape: success climbs while the per-step reward falls (episodes end sooner).
    learned = curve([0, 0, 40, 90, 70, 90, 90], [-0.22, -0.16, -0.17, -0.21, -0.23, -0.22, -0.22])
    assert bench_learn.updates_to_success(learned) == 600  # the 90 at 400 fell back to 70
    assert bench_learn.convergence(learned) is None
    assert bench_learn.updates_to_success(curve([0, 80, 100], [0, 0, 0])) == 200
    assert bench_learn.updates_to_success(curve([0, 90, 70], [0, 0, 0])) is None
    lines = bench_learn.curves_table(
        [
            {
                "algorithm": "crl_cbam",
                "preset": "formation-15",
                "variant": "",
                "updates": 700,
                "curve": learned,
                "eval": {
                    "formation-15": {
                        "success_rate": 96.0,
                        "mean_reward": -0.25,
                        "mean_steps": 21.7,
                        "collisions": 10.5,
                    }
                },
            }
        ],
        {"random": {}, "stay": {}},
    )
    assert lines[-1].endswith("| not converged | 600 ± 0 |")


def test_a_mean_over_some_runs_says_how_many() -> None:
    assert bench_learn.of_runs([6126], 3, "not converged") == "6126 ± 0 (1 of 3 runs)"
    assert bench_learn.of_runs([100, 300], 2, "not reached") == "200 ± 141"
    assert bench_learn.of_runs([], 3, "not reached") == "not reached"
