"""`unilact study`: demo budgets, the stages it schedules, committed cells reused by later runs, its report."""

import dataclasses
import json
import re
import shutil
import zlib
from types import SimpleNamespace

import numpy as np
import pytest

from test_paired import result
from unilact.config import load_config
from unilact.data.windows import cap_demos, demos_per_task, split_episodes
from unilact.errors import ConfigError
from unilact.eval.provenance import cpu_name
from unilact.study import (
    Cell,
    build_study,
    busy_wall_seconds,
    cell_config,
    cell_settings,
    stage_kind,
    study_cells,
    study_config,
    verdict,
)

# ---------------------------------------------------------------- demo budgets (finetune.demos_per_task)


def fake_cache(per_task: dict[str, tuple[int, int]]):
    """A stand-in with `.episodes` only: per task (demos, videos), interleaved as a collector writes them."""
    eps = [
        {"task_name": t, "role": "demo" if k < d else "video"} for t, (d, v) in per_task.items() for k in range(d + v)
    ]
    return SimpleNamespace(episodes=eps)


def test_demo_cap_is_per_task_nested_and_never_touches_held_out_episodes():
    cache = fake_cache({"reach-v3": (50, 50), "push-v3": (50, 50), "drawer-close-v3": (0, 100)})
    train, held = split_episodes(cache, 0.15, seed=0, roles=("demo",))
    assert demos_per_task(cache, train) == {"reach-v3": 42, "push-v3": 42}
    kept = {n: cap_demos(cache, train, n, seed=0) for n in (1, 5, 10, 42, 100)}
    for n, eps in kept.items():
        assert demos_per_task(cache, eps) == {"reach-v3": min(n, 42), "push-v3": min(n, 42)}  # per task
        assert set(eps) <= set(train) and not set(eps) & set(held)  # drawn from the training split only
    assert set(kept[1]) < set(kept[5]) < set(kept[10]) < set(kept[42]) == set(train)  # nested
    assert cap_demos(cache, train, None) == train and cap_demos(cache, train, 10, seed=0) == kept[10]  # fixed
    assert cap_demos(cache, train, 10, seed=1) != kept[10]  # the order comes from the split seed
    # video episodes pass unchanged; the held-out split of stages 1-2 (all roles) is the same with any cap
    everything, held_all = split_episodes(cache, 0.15, seed=0)
    capped = cap_demos(cache, everything, 3)
    assert [i for i in capped if cache.episodes[i]["role"] == "video"] == [
        i for i in everything if cache.episodes[i]["role"] == "video"
    ]
    assert set(held) <= set(held_all)


def test_demo_budget_is_a_fine_tuning_key_only(tmp_path):
    from unilact.train.stage1 import train_lam
    from unilact.train.stage2 import pretrain

    with pytest.raises(ConfigError, match="pretrain.demos_per_task=3: stage 2 trains on every non-held-out"):
        pretrain(tmp_path / "lam", tmp_path / "d", tmp_path / "p", load_config("smoke", ["pretrain.demos_per_task=3"]))
    with pytest.raises(ConfigError, match="lam_train.demos_per_task=3: stage 1"):
        train_lam(tmp_path / "d", tmp_path / "l", load_config("smoke", ["lam_train.demos_per_task=3"]))
    with pytest.raises(ConfigError, match="demos_per_task=0 must be >= 1"):
        load_config("smoke", ["finetune.demos_per_task=0"])
    assert not (tmp_path / "p").exists() and not (tmp_path / "l").exists()  # refused before any run folder


def test_finetune_keeps_the_budget_and_records_it(tmp_path, text_dir):
    from test_lerobot import make_episode, write_dataset
    from test_policy import stage_cfg
    from unilact.data.cache import build_cache
    from unilact.train.stage2 import policy_data
    from unilact.train.stage3 import finetune

    rng = np.random.default_rng(0)
    dataset = write_dataset(tmp_path / "ds", [make_episode(rng, t=12, index=i, role="demo") for i in range(8)])
    cfg = stage_cfg(text_dir, steps=1, holdout=0.25)  # per task 4 demos: 1 held out, 3 to fine-tune on
    cache = build_cache(dataset, None, cfg.data, progress=False)
    *_, train_all, val_all, _ = policy_data(cache, cfg, "finetune", ("demo",), [], require_labels=False)
    capped = dataclasses.replace(cfg, finetune=dataclasses.replace(cfg.finetune, demos_per_task=2))
    meta = json.loads((finetune(dataset, tmp_path / "ft", capped, progress=False) / "config.json").read_text())
    assert demos_per_task(cache, train_all) == {"task-0": 3, "task-1": 3}
    assert meta["demos_per_task"] == {"task-0": 2, "task-1": 2} and meta["demos_per_task_cap"] == 2
    assert meta["val_episodes"] == val_all and set(meta["train_episodes"]) < set(train_all)
    assert "Demos per task (at most 2" in (tmp_path / "ft" / "report.md").read_text()


def test_finetune_tasks_keeps_one_task_and_refuses_unknown_ones(tmp_path, text_dir):
    from test_lerobot import make_episode, write_dataset
    from test_policy import stage_cfg
    from unilact.data.cache import build_cache
    from unilact.errors import DatasetError
    from unilact.train.stage2 import policy_data
    from unilact.train.stage3 import finetune

    rng = np.random.default_rng(0)
    dataset = write_dataset(tmp_path / "ds", [make_episode(rng, t=12, index=i, role="demo") for i in range(8)])
    cfg = stage_cfg(text_dir, steps=1, holdout=0.25)
    cache = build_cache(dataset, None, cfg.data, progress=False)
    *_, train_all, val_all, _ = policy_data(cache, cfg, "finetune", ("demo",), [], require_labels=False)
    one = dataclasses.replace(cfg, finetune=dataclasses.replace(cfg.finetune, tasks=["task-1"]))
    meta = json.loads((finetune(dataset, tmp_path / "ft", one, progress=False) / "config.json").read_text())
    assert meta["tasks"] == ["task-1"] and demos_per_task(cache, meta["train_episodes"]) == {"task-1": 3}
    assert meta["train_episodes"] == [i for i in train_all if cache.episodes[i]["task_name"] == "task-1"]
    assert meta["val_episodes"] == [i for i in val_all if cache.episodes[i]["task_name"] == "task-1"]
    typo = dataclasses.replace(cfg, finetune=dataclasses.replace(cfg.finetune, tasks=["task-7"]))
    with pytest.raises(DatasetError, match="finetune.tasks names 'task-7', which no episode has.*task-0, task-1"):
        finetune(dataset, tmp_path / "ft-typo", typo, progress=False)
    assert not (tmp_path / "ft-typo").exists()  # refused before a run folder: fixed, the same --out works
    from unilact.train.stage2 import pretrain

    with pytest.raises(ConfigError, match="pretrain.tasks=.*a fine-tuning key, finetune.tasks"):
        pretrain(tmp_path / "lam", dataset, tmp_path / "p", load_config("smoke", ["pretrain.tasks=[task-1]"]))
    assert not (tmp_path / "p").exists()
    with pytest.raises(ConfigError, match=r"tasks=\[\] keeps no demos"):
        load_config("smoke", ["finetune.tasks=[]"])


# ---------------------------------------------------------------- the study's config and stages


def test_study_config_section_and_misspelt_keys():
    cfg = load_config("cpu")
    assert (cfg.study.seeds, cfg.study.budgets, cfg.study.episodes_per_task) == (3, [10, "all"], 50)
    assert cfg.study.variants[:3] == ["unilact", "rgb", "none"]
    eff = study_config(cfg)
    assert (eff.collect.episodes_per_task, eff.collect.demo_fraction, eff.eval.comparison_episodes) == (100, 0.5, 50)
    with pytest.raises(ConfigError, match=r"unknown key 'study.seed'.*did you mean 'study.seeds'"):
        load_config("cpu", ["study.seed=3"])
    with pytest.raises(ConfigError, match="study.budgets"):
        load_config("cpu", ["study.budgets=[10,most]"])
    with pytest.raises(ConfigError, match="study.variants"):
        load_config("cpu", ["study.variants=[unilact,moto]"])


def test_cell_configs_vary_seed_budget_and_steps():
    cfg = study_config(load_config("smoke"))
    uni, none, none_ft = (cell_config(cfg, Cell(v, 1, 1)) for v in ("unilact", "none", "none-ft"))
    assert uni.lam.mode == "unilarn" and (uni.pretrain.seed, uni.finetune.seed, uni.finetune.demos_per_task) == (
        1,
        1,
        1,
    )
    assert none.finetune.steps == cfg.pretrain.steps + cfg.finetune.steps  # the same total optimiser steps
    assert none_ft.finetune.steps == cfg.finetune.steps  # the same action steps
    assert cell_config(cfg, Cell("rgb", "all", 0)).finetune.demos_per_task is None
    assert cell_config(cfg, Cell("rgb", "all", 0)).lam.mode == "rgb" and cfg.lam_train.seed == 0  # one LAM seed


def names(p) -> list[str]:
    return [n for n, _ in p.stages]


def test_the_study_schedules_one_lam_per_mode_and_one_pretraining_per_seed(tmp_path):
    stages = names(build_study(tmp_path, load_config("smoke"), progress=False))
    cells = study_cells(load_config("smoke"))
    assert len(cells) == 4 * 2 * 2 and stages[:2] == ["collect", "cache"] and stages[-1] == "report"
    assert stages[2:6] == ["train-lam-unilarn", "label-unilarn", "train-lam-rgb", "label-rgb"]
    assert [n for n in stages if n.startswith("pretrain-")] == [
        "pretrain-unilact-s0",
        "pretrain-rgb-s0",
        "pretrain-unilact-s1",
        "pretrain-rgb-s1",
    ]
    # each stage-2 run's latent-transfer diagnostic right after it
    assert [stages[stages.index(n) + 1] for n in stages if n.startswith("pretrain-")] == [
        "transfer-unilact-s0",
        "transfer-rgb-s0",
        "transfer-unilact-s1",
        "transfer-rgb-s1",
    ]
    assert [n for n in stages if n.startswith("eval-")] == [f"eval-{c.name}" for c in cells]
    # each latent policy's oracle-plan diagnostic right after its fine-tuning; none for the no-latent ones
    after = {n: stages[stages.index(n) + 1] for n in stages if n.startswith("finetune-")}
    assert all(nxt == f"oracle-plan-{n.removeprefix('finetune-')}" for n, nxt in after.items() if "-none" not in n)
    assert not any(n.startswith("oracle-plan-none") for n in stages)
    assert "finetune-none-ft-alldemos-s1" in stages and not any(n.startswith("pretrain-none") for n in stages)
    assert not tmp_path.joinpath("config.yaml").exists()  # building (e.g. --list) writes nothing


def test_the_study_units_group_every_stage_but_the_report_after_what_it_needs(tmp_path):
    from unilact.lanes import check_units

    p = build_study(tmp_path, load_config("smoke"), progress=False)
    check_units(p, p.units)  # needs name earlier units, no stage in two
    in_units = [s for u in p.units for s in u.stages]
    assert sorted(in_units + ["report"]) == sorted(names(p))
    by = {u.name: u for u in p.units}
    assert by["data"].stages == ["collect", "cache"] and by["lam-rgb"].needs == ["data"]
    assert by["pretrain-rgb-s1"].stages == ["pretrain-rgb-s1", "transfer-rgb-s1"]
    assert by["pretrain-rgb-s1"].needs == ["lam-rgb"]
    assert by["cell-rgb-1demos-s1"].stages == [
        "finetune-rgb-1demos-s1",
        "oracle-plan-rgb-1demos-s1",
        "eval-rgb-1demos-s1",
    ]
    assert by["cell-rgb-1demos-s1"].needs == ["pretrain-rgb-s1"] and by["cell-none-alldemos-s0"].needs == ["data"]


def finish(results, cfg, cell: Cell, seen_rate=0.5, seed0=0, rng=None):
    """Write `cell` as finished into results/cells/, as export_cell does (its settings, an eval.json)."""
    folder = results / "cells" / cell.name
    folder.mkdir(parents=True, exist_ok=True)
    rng = rng or np.random.default_rng(zlib.crc32(cell.name.encode()))
    r = result(
        {t: list(rng.random(10) < seen_rate * (t == "reach-v3")) for t in ("reach-v3", "drawer-close-v3")},
        {"reach-v3"},
        seed0=seed0,
    )
    (folder / "eval.json").write_text(json.dumps(r))
    demos = {"reach-v3": 1 if cell.budget == 1 else 2}
    (folder / "cell.json").write_text(
        json.dumps({"cell": cell.__dict__, "settings": cell_settings(cfg, cell), "demos_per_task": demos})
    )


def test_cells_finished_in_the_results_folder_are_not_scheduled_again(tmp_path):
    raw = load_config("smoke")
    cfg, results = study_config(raw), tmp_path / "committed"
    for c in study_cells(cfg):
        if c.variant == "rgb" or c.seed == 0:
            finish(results, cfg, c)
    stages = names(build_study(tmp_path / "s", raw, results=results, progress=False))
    assert not any("rgb" in n for n in stages)  # every rgb cell is done: no LAM, labels, pretraining
    assert not any(n.endswith("-s0") for n in stages)  # nor anything of seed 0
    assert stages[:4] == ["collect", "cache", "train-lam-unilarn", "label-unilarn"] and "pretrain-unilact-s1" in stages
    assert [n for n in stages if n.startswith("eval-")] == [
        f"eval-{v}-{b}demos-s1" for b in (1, "all") for v in ("unilact", "none", "none-ft")
    ]
    for c in study_cells(cfg):
        finish(results, cfg, c)
    assert names(build_study(tmp_path / "s2", raw, results=results, progress=False)) == ["report"]
    # a finished cell of other settings is an error naming the key, never silently mixed in or overwritten
    with pytest.raises(
        ConfigError,
        match=r"unilact-1demos-s0/cell.json: a finished cell with other settings "
        r"\(config.finetune.steps: 20 there, 21 now",
    ):
        build_study(tmp_path / "s3", load_config("smoke", ["finetune.steps=21"]), results=results, progress=False)
    more = names(build_study(tmp_path / "s4", load_config("smoke", ["study.seeds=3"]), results=results, progress=False))
    assert [n for n in more if n.startswith("eval-")] == [  # a third seed: only its cells
        f"eval-{v}-{b}demos-s2" for b in (1, "all") for v in ("unilact", "rgb", "none", "none-ft")
    ]


def test_a_cell_recorded_before_a_key_existed_matches_at_that_keys_default(tmp_path):
    """A key added to the config since a cell finished is absent from its record: at its default it is
    the setting the cell ran with, set to anything else it differs (and the error names it)."""
    raw = load_config("smoke")
    cfg, results = study_config(raw), tmp_path / "committed"
    for c in study_cells(cfg):
        finish(results, cfg, c)
        record = json.loads((results / "cells" / c.name / "cell.json").read_text())
        del record["settings"]["config"]["policy"]["plan_source"], record["settings"]["config"]["eval"]["decode"]
        (results / "cells" / c.name / "cell.json").write_text(json.dumps(record))
    assert names(build_study(tmp_path / "s", raw, results=results, progress=False)) == ["report"]
    with pytest.raises(ConfigError, match=r"config.eval.decode: True there, False now"):
        build_study(tmp_path / "s2", load_config("smoke", ["eval.decode=false"]), results=results, progress=False)


@pytest.fixture
def fake_stages(monkeypatch):
    """Every stage function of the study replaced by one that writes what the next stage reads."""
    from unilact import pipeline
    from unilact.data import cache
    from unilact.eval import latent_transfer, oracle_plan
    from unilact.sim import collect
    from unilact.train import stage1, stage2, stage3

    calls = []
    rng = np.random.default_rng(0)

    def fake_finetune(data, out, cfg, init=None, progress=True):
        out.mkdir(parents=True)
        (out / "config.yaml").write_text("finetune: {}\n")
        demos = {"reach-v3": cfg.finetune.demos_per_task or 2}
        (out / "config.json").write_text(
            json.dumps({"demos_per_task": demos, "train_episodes": [0], "val_episodes": [1]})
        )
        calls.append(("finetune", out.parent.name, cfg.finetune.steps, init is not None))

    def fake_eval(run, out, cfg, progress, episodes=None):
        out.mkdir(parents=True)
        p = 0.8 if "unilact" in str(run) else 0.3
        solved = int(p * episodes) + bool(re.search(r"-s1(/|$)", str(run)))  # seen task: seeds one episode apart
        r = result(
            {"reach-v3": list(np.arange(episodes) < solved), "drawer-close-v3": list(rng.random(episodes) < p)},
            {"reach-v3"},
        )
        (out / "eval.json").write_text(json.dumps({**r, "wall_s": 1.0}))

    def fake_transfer(run, results, name):
        group = {
            "episodes": 1,
            "windows": 8,
            "generated": 0.5,
            "teacher_forced": 0.75,
            "majority": 0.25,
            "generated_exact": 0.125,
            "per_task": {},
        }
        (results / "transfer").mkdir(parents=True, exist_ok=True)
        (results / "transfer" / f"{name}.json").write_text(json.dumps({"seen": group, "unseen": None}))
        calls.append(("transfer", name))

    def fake_oracle_plan(run, results, name):
        route = {"windows": 8, "slots": 40, **{m: {"l1_arm": 0.1 * (i + 1)} for i, m in enumerate(oracle_plan.MODES)}}
        (results / "oracle-plan").mkdir(parents=True, exist_ok=True)
        (results / "oracle-plan" / f"{name}.json").write_text(json.dumps({"seen": route, "unseen": None}))
        calls.append(("oracle-plan", name))

    monkeypatch.setattr(latent_transfer, "export_transfer", fake_transfer)
    monkeypatch.setattr(oracle_plan, "export_oracle_plan", fake_oracle_plan)
    monkeypatch.setattr(collect, "collect", lambda *a, **k: calls.append(("collect",)))
    monkeypatch.setattr(cache, "build_cache", lambda *a, **k: calls.append(("cache",)))
    monkeypatch.setattr(stage1, "train_lam", lambda data, run, cfg, progress: calls.append(("lam", cfg.lam.mode)))
    monkeypatch.setattr(stage1, "ensure_labels", lambda *a, **k: None)
    monkeypatch.setattr(stage2, "pretrain", lambda lam, data, out, cfg, progress: calls.append(("pretrain", out)))
    monkeypatch.setattr(stage3, "finetune", fake_finetune)
    monkeypatch.setattr(pipeline, "evaluate_stage", fake_eval)
    return calls


def test_a_study_exports_each_cell_and_reports_partial_results_as_partial(tmp_path, fake_stages, capsys):
    from unilact.cli import main

    # in-process evaluations: the fakes are monkeypatched here (the background path: the smoke study)
    cfg = load_config("smoke", ["study.episodes_per_task=20", "study.background_eval=false"])
    results = tmp_path / "committed"
    build_study(tmp_path / "s", cfg, results=results, progress=False).run()
    cells = study_cells(cfg)
    assert sorted(p.name for p in (results / "cells").iterdir()) == sorted(c.name for c in cells)  # no .tmp left
    record = json.loads((results / "cells" / "none-1demos-s1" / "cell.json").read_text())
    assert record["demos_per_task"] == {"reach-v3": 1} and record["settings"] == cell_settings(
        study_config(cfg), Cell("none", 1, 1)
    )
    assert ("finetune", "none-1demos-s1", 40, False) in fake_stages  # none: pretrain + finetune steps, from scratch
    assert not list(results.glob("cells/*/*.safetensors")) and (results / "stages.json").is_file()
    times = json.loads((results / "stages.json").read_text())
    assert set(times["finetune-none-1demos-s1"]) == {"seconds", "finished", "cpu"} and "eval-none-1demos-s1" in times
    s = json.loads((results / "study.json").read_text())
    assert times["eval-none-1demos-s1"]["cpu"] == cpu_name() and all(s["stage_cpus"].values())  # each stage's CPU
    assert s["busy_wall_seconds"] is not None and s["busy_wall_seconds"] <= sum(s["stage_seconds"].values()) + 1e-6
    assert s["complete"] and set(s["variants"]) == {"unilact", "rgb", "none", "none-ft"}
    row = s["variants"]["unilact"]["budgets"]["1"]["seeds"][0]
    assert set(row) >= {"seed", "seen", "unseen", "overall", "episodes_per_task"} and row["episodes_per_task"] == 20
    c = next(
        c for c in s["comparisons"] if (c["a"], c["b"], c["budget"], c["split"]) == ("unilact", "rgb", "1", "seen")
    )
    assert c["diff"] > 0 and c["ci95"][0] > 0 and c["differs"]  # 80% vs 30%: told apart
    assert c["df"] == pytest.approx(2.0) and not c["pooled"]  # Welch on the pair's own seeds: equal spreads, df 2
    assert c["mdd"] < 0.5 and c["seeds_for_10_points"] >= 2
    text = (results / "report.md").read_text()
    assert "(complete)" in text and "UniLACT (UniLARN latents) is above" in text
    assert "Coverage: intervals over training seeds" in text and "- Policy head: the cpu presets' skip route" in text
    assert (results / "success_vs_demos.png").is_file() and (results / "per_task.png").is_file()
    # one verdict per budget naming its comparison, the unseen tasks per policy, the latents' transfer
    assert "- At 1 demos per seen task, UniLACT (UniLARN latents) against no latent pretraining" in text
    assert "- What the seeds cover: each policy seed draws its stage-2 and stage-3 training" in text
    assert "one LAM per mode and one draw of the collected episodes" in text  # what they do not cover
    assert text.count("σ, the one seed-to-seed spread of this report") == 1 and "pooled over variants (and" not in text
    assert set(s["seed_sigma"]["variants"]["unilact"]["1"]) == {"seeds", "sigma", "sigma_eval", "sigma_train"}
    assert "| UniLACT (UniLARN latents) | 1 | 0 | " in text and "## Unseen tasks: successes per policy" in text
    assert s["unseen_successes"]["none"]["all"]["1"]["drawer-close-v3"][1] == 20
    assert (
        "reach-v3" in s["seen_successes"]["none"]["all"]["1"]
        and "drawer-close-v3" not in s["seen_successes"]["none"]["all"]["1"]
    )
    assert "## Seen tasks: successes per policy" in text
    row = re.search(
        r"\| UniLACT \(UniLARN latents\) \| 1 \| 2 of 2 \| (\S+) \[(\S+), (\S+)\] \| .+ \| (\S+) \(s0\), (\S+) \(s1\) \|",
        text,
    )
    mean, lo, hi, s0, s1 = map(float, row.groups())  # the seeds' own seen means beside their mean, the interval cut
    assert s0 != s1 and mean == pytest.approx((s0 + s1) / 2, abs=0.051) and 0 <= lo <= mean <= hi <= 100
    assert "| UniLACT (UniLARN latents), seed 1 | seen tasks | 8 | 0.500 | 0.750 | 0.250 | 0.125 |" in text
    assert "| RGB-only latents (Moto-style), seed 0 | unseen tasks | 0 | – |" in text
    assert "| unilact-1demos-s0 | seen tasks | 8 | 0.1000 | 0.2000 | 0.3000 | 0.4000 |" in text  # the oracle plan
    assert "| rgb-alldemos-s1 | unseen tasks | 0 | – | – | – | – |" in text
    assert ("oracle-plan", "unilact-1demos-s0") in fake_stages and not any(
        c[1:] == ("none-1demos-s0",) for c in fake_stages
    )
    assert (tmp_path / "s" / "report.md").read_text() == text
    assert load_config(str(results / "config.yaml")).study == study_config(cfg).study  # the report's own preset
    with pytest.raises(
        ConfigError, match="its finished cells were copied into"
    ):  # its skipped evals would never reach it
        build_study(tmp_path / "s", cfg, results=tmp_path / "elsewhere", progress=False)
    # a later run of the study: two cells lost; the report from what is there says it is partial
    for name in ("rgb-alldemos-s1", "none-1demos-s0"):
        shutil.rmtree(results / "cells" / name)
    assert (
        main(
            [
                "study",
                "--preset",
                "smoke",
                "study.episodes_per_task=20",
                "study.background_eval=false",
                "--out",
                str(tmp_path / "fresh"),
                "--results",
                str(results),
                "--report-only",
            ]
        )
        == 0
    )
    text = (results / "report.md").read_text()
    s = json.loads((results / "study.json").read_text())
    assert not s["complete"] and s["cells_finished"] == 14
    assert {"variant": "rgb", "budget": "all", "seed": 1} in s["missing"]
    assert "PARTIAL: 14 of 16 cells" in text and "- rgb, all demos per task, seed 1" in text
    assert "Partial results (14 of 16 cells), so provisional" in text
    assert "| RGB-only latents (Moto-style) | all (2) | 1 of 2 |" in text
    capsys.readouterr()
    assert (
        main(
            [
                "study",
                "--preset",
                "smoke",
                "study.episodes_per_task=20",
                "study.background_eval=false",
                "--out",
                str(tmp_path / "fresh"),
                "--results",
                str(results),
                "--list",
            ]
        )
        == 0
    )
    listing = capsys.readouterr().out
    assert "16 cells, 14 finished" in listing and "eval-rgb-alldemos-s1" in listing and "eval-unilact" not in listing


def test_the_cost_table_groups_each_kind_of_stage():
    names = [
        "finetune-none-ft-10demos-s2",
        "eval-rgb-alldemos-s0",
        "pretrain-unilact-s1",
        "oracle-plan-rgb-10demos-s0",
        "oracle-plan-unilact-alldemos-s1",
        "transfer-unilact-s1",
        "transfer-rgb-s0",
        "train-lam-unilarn",
    ]
    assert [stage_kind(n) for n in names] == [
        "finetune none-ft",
        "eval",
        "pretrain unilact",
        "oracle-plan",
        "oracle-plan",
        "transfer",
        "transfer",
        "train-lam-unilarn",
    ]


def summary(rows: list[tuple[str, str, float, float, float]], complete=True, seeds=3) -> dict:
    comps = [
        {
            "a": a,
            "b": b,
            "budget": "10",
            "split": sp,
            "diff": d,
            "ci95": [lo, hi],
            "differs": not lo <= 0 <= hi,
            "seeds_a": seeds,
            "seeds_b": seeds,
        }
        for a, b, d, lo, hi in rows
        for sp in ["seen"]
    ]
    return {"comparisons": comps, "complete": complete, "cells_finished": 3, "cells_expected": 24}


def test_the_verdict_claims_only_what_the_intervals_support():
    cfg = load_config("cpu")
    none = verdict(
        cfg,
        summary(
            [
                ("unilact", "rgb", 0.05, -0.01, 0.11),
                ("unilact", "none", -0.02, -0.08, 0.04),
                ("rgb", "none", 0.09, 0.02, 0.16),
            ]
        ),
    )
    assert "is not shown to differ from" in none and "above" not in none and "below" not in none
    assert "none of them resolved (an interval reaching ±10 points or a detectable difference" in none  # no MDD
    win = verdict(cfg, summary([("unilact", "rgb", 0.08, 0.02, 0.14), ("unilact", "none", 0.03, -0.03, 0.09)]))
    assert (
        "is above RGB-only latents (Moto-style) on seen tasks at 10 demos per task (+8.0 [+2.0, +14.0] points)" in win
    )
    assert "is not shown to differ in its other 1 comparisons (intervals contain 0, not resolved" in win
    loss = verdict(cfg, summary([("unilact", "none", -0.1, -0.15, -0.05)], complete=False))
    assert loss.startswith("Partial results (3 of 24 cells)") and "below no latent pretraining" in loss
    assert "nothing can be concluded" in verdict(cfg, {**summary([]), "complete": False})
    assert "(3 policy seeds per side × 50 episodes per task)" in win and "evaluation noise only" not in win
    one = verdict(cfg, summary([("unilact", "rgb", 0.08, 0.02, 0.14)], complete=False, seeds=1))
    assert "1 policy seed per side" in one and "covers evaluation noise only" in one  # not a seed-level claim


def test_an_interval_that_contains_0_is_no_difference_only_with_a_small_detectable_difference():
    from unilact.study import _difference, budget_verdicts

    cfg = load_config("cpu")
    s = summary([("unilact", "rgb", 0.01, -0.02, 0.04), ("unilact", "none", -0.11, -1.0, 1.0)])
    s["comparisons"][0]["mdd"], s["comparisons"][1]["mdd"] = 0.05, 1.70  # 5 and 170 points
    assert _difference(s["comparisons"][0]).endswith(", no difference")
    assert _difference(s["comparisons"][1]).endswith(", not resolved")
    assert _difference({**s["comparisons"][0], "mdd": None}).endswith(", not resolved")  # over episodes only
    text = verdict(cfg, s)
    assert "1 of them not resolved (an interval reaching ±10 points or a detectable difference of 10" in text
    wide = {**s["comparisons"][0], "ci95": [-0.104, 0.001]}  # a small MDD, but 10 points not ruled out
    assert _difference(wide).endswith(", not resolved")
    s = {**s, "variants": {}, "protocol": {"training_demos_per_seen_task": 42}}
    assert "not resolved on seen tasks (-11.0 points [-100.0, +100.0]; MDD 170.0 points)" in budget_verdicts(cfg, s)[0]


def test_each_budgets_sentence_says_what_is_not_measured_yet():
    from unilact.study import budget_verdicts

    cfg = load_config("cpu")  # budgets 10, all
    s = {
        **summary([("unilact", "none", 0.1, 0.05, 0.15)], complete=False),
        "variants": {},
        "protocol": {"training_demos_per_seen_task": 42},
    }
    ten, every = budget_verdicts(cfg, s)
    assert ten == (
        "At 10 demos per seen task, UniLACT (UniLARN latents) against no latent pretraining (4,000 steps): "
        "better on seen tasks (+10.0 points [+5.0, +15.0]); unseen tasks not measured yet."
    )
    assert every == (
        "At all (≈ 42) demos per seen task, UniLACT (UniLARN latents) against no latent pretraining "
        "(4,000 steps): not measured yet."
    )


def test_the_verdict_names_a_difference_once_when_it_holds_against_every_other_variant():
    cfg = load_config("cpu")
    rows = summary([("unilact", b, 0.067, 0.027, 0.113) for b in ["rgb", "none", "none-ft"]])["comparisons"]
    unseen = summary([("unilact", "rgb", 0.1, 0.06, 0.14), ("unilact", "none", 0.2, 0.16, 0.24)])["comparisons"]
    rows += [{**r, "split": "unseen"} for r in unseen] + [{**r, "budget": "all", "diff": 0.1} for r in rows]
    text = verdict(cfg, {**summary([]), "comparisons": rows})
    assert (
        "above each of the other 3 variants on seen tasks at 10 demos per task (+6.7 [+2.7, +11.3] points against each)"
        in text
    )
    assert text.count("+6.7") == 1  # not once per other variant
    assert (
        "(+6.7 [+2.7, +11.3] points against each) and at all demos per task (+10.0 [+2.7, +11.3] points against each)"
        in text
    )
    assert (
        "on unseen tasks at 10 demos per task (+10.0 [+6.0, +14.0] points against RGB-only latents (Moto-style); "
        "+20.0 [+16.0, +24.0] points against no latent pretraining (4,000 steps))"
    ) in text


def test_study_list_on_the_command_line(tmp_path, capsys):
    from unilact.cli import main

    assert main(["study", "--preset", "cpu", "--out", str(tmp_path / "s"), "--list"]) == 0
    out = capsys.readouterr().out
    assert "24 cells, 0 finished" in out and "[79/79] report" in out and "transfer-unilact-s2" in out  # + 6 transfers
    assert "oracle-plan-rgb-10demos-s1" in out  # + 12 oracle plans (the latent cells)
    assert main(["study", "--preset", "cpu", "--out", str(tmp_path / "s"), "study.seed=1", "--list"]) == 2


@pytest.mark.slow
def test_smoke_study_runs_every_stage_for_real(tmp_path):
    """The CI's `unilact study --preset smoke` (about 2.5 minutes on 2 cores)."""
    cfg = load_config("smoke")
    build_study(tmp_path, cfg, progress=False).run()
    s = json.loads((tmp_path / "study.json").read_text())
    assert s["complete"] and s["variants"]["unilact"]["budgets"]["1"]["seeds"][1]["demos_per_task"] == {"reach-v3": 1}
    assert s["variants"]["none"]["budgets"]["all"]["seeds"][0]["demos_per_task"] == {"reach-v3": 2}
    assert names(build_study(tmp_path, cfg, progress=False)) == ["report"]


def test_runs_made_before_the_new_keys_still_resume(tmp_path):
    """config.yaml of a run older than `study:` and `finetune.demos_per_task` is the same settings."""
    import yaml

    from unilact.config import StudyConfig, to_dict
    from unilact.pipeline import Pipeline
    from unilact.train.loop import prepare_run_dir

    cfg = dataclasses.replace(load_config("smoke"), study=StudyConfig())  # what an old run now loads as
    old = to_dict(cfg)
    del old["study"], old["finetune"]["demos_per_task"]
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(old))
    Pipeline(tmp_path, cfg).check_config()
    prepare_run_dir(tmp_path, cfg, ("policy", "finetune", "data"))
    with pytest.raises(ConfigError, match="different finetune settings"):
        prepare_run_dir(tmp_path, load_config("smoke", ["finetune.demos_per_task=1"]), ("finetune",))
    with pytest.raises(ConfigError, match="other settings"):
        Pipeline(tmp_path, load_config("smoke", ["study.seeds=3"])).check_config()


def test_the_clock_time_counts_overlapping_stages_once_and_not_the_gaps_between_runs():
    def t(start, end):
        return {"seconds": end - start, "finished": end}

    # a training 0-10 with an evaluation 5-20 beside it, then a later run 100-130; an old record
    times = {
        "finetune-a": t(0, 10),
        "eval-a": t(5, 20),
        "finetune-b": t(100, 130),
        "old": {"seconds": 7, "finished": None},
    }
    assert busy_wall_seconds(times) == 20 + 30
    assert busy_wall_seconds({"old": {"seconds": 7, "finished": None}}) is None


def test_list_notes_say_which_lane_runs_a_stage_its_step_and_time_left(tmp_path):
    from unilact.lanes import try_claim
    from unilact.study import running_notes

    p = build_study(tmp_path, load_config("smoke"), progress=False)
    stage, now = "finetune-none-alldemos-s0", 1_000_000.0
    tmp_path.joinpath("pipeline-lane1.json").write_text(
        json.dumps({"stages": {stage: {"state": "running", "started": now - 3600}}})
    )
    # lane 0 ran it first, was stopped, and lane 1 resumed it: the later start is the live one
    tmp_path.joinpath("pipeline.json").write_text(
        json.dumps({"stages": {stage: {"state": "running", "started": now - 9000}}})
    )
    run = tmp_path / "runs" / "none-alldemos-s0" / "finetune"
    run.mkdir(parents=True)
    run.joinpath("config.yaml").write_text("finetune:\n  steps: 1000\n  batch_size: 8\n  grad_accum: 1\n")
    rows = [
        {"step": 50, "train/samples_per_s": 3.0},
        {"step": 50, "eval/l1": 0.1},
        {"step": 100, "train/samples_per_s": 4.0},
    ]
    run.joinpath("metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    claim = try_claim(tmp_path / ".locks" / "cell-none-alldemos-s0.lock")  # the lane holds its unit
    assert running_notes(p, now) == {
        stage: "running in lane 1 for 1.0 h (60 min); step 100 of 1,000, about 30.0 min left at 0.50 steps/s"
    }
    claim.close()  # the lane has gone
    assert running_notes(p, now) == {stage: "started earlier, not running now (resumes from its checkpoints)"}


def test_the_cost_table_names_the_cpu_and_splits_stages_run_on_different_ones():
    from unilact.study import _cost_lines

    cfg = load_config("cpu_long")
    seconds = {"finetune-none-alldemos-s0": 3600.0, "finetune-none-alldemos-s1": 1800.0, "eval-none-alldemos-s0": 600.0}
    base = {
        "stage_seconds": seconds,
        "busy_wall_seconds": None,
        "complete": False,
        "missing": [{"variant": "none"}, {"variant": "none"}],
    }
    one = "\n".join(_cost_lines(cfg, {**base, "stage_cpus": dict.fromkeys(seconds, "Zen 5")}))
    assert "Wall time of the stages on Zen 5: **1.7 h (100 min)**" in one
    assert "| finetune none | 2 | 45.0 | 90.0 |" in one  # one row per kind
    assert "missing cells need about 55.0 min more of fine-tuning and evaluation, on 2 lanes" in one  # (2·45+2·10)/2
    two = "\n".join(
        _cost_lines(
            cfg, {**base, "stage_cpus": {**dict.fromkeys(seconds, "Zen 5"), "finetune-none-alldemos-s0": "Zen 1"}}
        )
    )
    unknown = "\n".join(
        _cost_lines(
            cfg,
            {
                **base,
                "stage_cpus": dict.fromkeys(seconds, "Zen 5"),
                "missing": [{"variant": "none"}, {"variant": "rgb"}],
            },
        )
    )
    assert (
        "the 1 missing cells need about 27.5 min more of fine-tuning and evaluation, on 2 lanes, besides the 1 "
        "cells of rgb, whose fine-tuning has no uninterrupted run timed yet"
    ) in unknown  # not counted as 0
    assert "on the CPUs named in the table" in two and "| finetune none (Zen 1) | 1 | 60.0 | 60.0 |" in two
    assert (
        "| finetune none (Zen 5) | 1 | 30.0 | 30.0 |" in two and "missing cells need" not in two
    )  # no mean across CPUs
    resumed = "\n".join(
        _cost_lines(
            cfg, {**base, "stage_cpus": dict.fromkeys(seconds, "Zen 5"), "stage_resumed": ["finetune-none-alldemos-s1"]}
        )
    )
    assert "| finetune none | 1 (+1 resumed) | 60.0 | 90.0 |" in resumed  # the mean is the uninterrupted run's
    assert "1 stage was stopped and resumed" in resumed
    assert "missing cells need about 1.2 h (70 min) more" in resumed  # (2·60+2·10)/2
