"""The pipeline runner: stages skipped once done, an interrupted run resumes at the stage it was in."""

import json
import sys
import time
from pathlib import Path

import pytest

from unilact.config import load_config
from unilact.errors import ConfigError, UnilactError
from unilact.pipeline import Pipeline, build_pipeline


def make(out, calls, fail_at=None, cfg=None):
    p = Pipeline(out, cfg or load_config("smoke"), progress=False)
    for name in ("a", "b", "c"):

        def fn(n=name):
            if n == fail_at:
                raise KeyboardInterrupt  # as if Ctrl-C'd inside the stage
            calls.append(n)

        p.add(name, fn)
    return p


def test_interrupted_pipeline_resumes_at_the_interrupted_stage(tmp_path, capsys):
    calls = []
    with pytest.raises(KeyboardInterrupt):
        make(tmp_path, calls, fail_at="b").run()
    assert calls == ["a"]
    status = json.loads((tmp_path / "pipeline.json").read_text())
    assert status["stages"]["a"]["state"] == "done" and status["stages"]["b"]["state"] == "running"
    make(tmp_path, calls).run()
    assert calls == ["a", "b", "c"]  # a was not run again
    marks = {n: json.loads((tmp_path / ".done" / f"{n}.json").read_text()) for n in ("b", "c")}
    assert marks["b"]["resumed"] is True and "resumed" not in marks["c"]  # b's time is the second run's part only
    out = capsys.readouterr().out
    assert "[1/3] a: done earlier, skipped" in out
    make(tmp_path, calls).run()
    assert calls == ["a", "b", "c"]


def test_pipeline_refuses_a_directory_with_other_settings(tmp_path):
    make(tmp_path, []).run()
    with pytest.raises(ConfigError, match="other settings"):
        make(tmp_path, [], cfg=load_config("smoke", ["eval.episodes=3"])).run()


def _write_after(path: Path, seconds: float) -> list[str]:
    """A background stage's command: sleeps, then writes `path` (so its order is observable)."""
    code = f"import time, pathlib; time.sleep({seconds}); pathlib.Path({str(path)!r}).write_text('x')"
    return [sys.executable, "-c", code]


def test_background_stage_runs_beside_the_next_and_finishes_before_a_waiting_one(tmp_path):
    calls, flag = [], tmp_path / "bg.txt"
    p = Pipeline(tmp_path / "run", load_config("smoke"), progress=False)
    p.add("train", lambda: calls.append("train"))
    p.add_background("eval", lambda: _write_after(flag, 1.0), then=lambda: calls.append(("then", flag.is_file())))
    p.add("next", lambda: calls.append(("next", flag.is_file())))  # runs while eval still sleeps
    p.add("report", lambda: calls.append(("report", flag.is_file())), wait=True)
    p.run()
    assert calls == ["train", ("next", False), ("then", True), ("report", True)]
    status = json.loads((tmp_path / "run" / "pipeline.json").read_text())["stages"]
    assert status["eval"]["state"] == "done" and status["eval"]["seconds"] >= 1.0
    assert (tmp_path / "run" / ".done" / "eval.json").is_file()
    p2 = Pipeline(tmp_path / "run", load_config("smoke"), progress=False)
    p2.add_background("eval", lambda: pytest.fail("a finished background stage must be skipped"))
    p2.run()


def test_a_background_stage_records_its_own_time_not_the_longer_stage_beside_it(tmp_path):
    seen = {}
    p = Pipeline(tmp_path, load_config("smoke"), progress=False)
    p.add_background(
        "eval", lambda: _write_after(tmp_path / "x", 0.2), then=lambda: seen.update(p.status["stages"]["eval"])
    )
    p.add("train", lambda: time.sleep(2.5))  # the run looks at the evaluation again only after this
    p.add("report", lambda: None, wait=True)
    p.run()
    marker = json.loads((tmp_path / ".done" / "eval.json").read_text())
    assert marker["seconds"] < 2.0 and seen["seconds"] == marker["seconds"]  # `then` already sees it
    train_end = json.loads((tmp_path / ".done" / "train.json").read_text())["finished"]
    assert marker["finished"] < train_end - 1.0  # when the process ended, not when it was reaped


def test_a_failed_background_stage_stops_the_run_with_its_log_and_no_marker(tmp_path):
    calls = []
    p = Pipeline(tmp_path, load_config("smoke"), progress=False)
    p.add_background(
        "eval",
        lambda: [sys.executable, "-c", "import sys; print('boom in eval'); sys.exit(3)"],
        then=lambda: calls.append("then"),
    )
    p.add("report", lambda: calls.append("report"), wait=True)
    with pytest.raises(UnilactError, match=r"(?s)eval failed \(exit 3\).*boom in eval"):
        p.run()
    assert calls == [] and not (tmp_path / ".done" / "eval.json").exists()
    assert json.loads((tmp_path / "pipeline.json").read_text())["stages"]["eval"]["state"] == "failed"


def test_an_interrupted_run_stops_its_background_stage(tmp_path):
    flag = tmp_path / "late.txt"
    p = Pipeline(tmp_path / "run", load_config("smoke"), progress=False)
    p.add_background("eval", lambda: _write_after(flag, 3.0))

    def interrupt():
        raise KeyboardInterrupt

    p.add("train", interrupt)
    with pytest.raises(KeyboardInterrupt):
        p.run()
    time.sleep(3.5)
    assert not flag.exists() and not (tmp_path / "run" / ".done" / "eval.json").exists()


def variant_stages(variant: str) -> list[str]:
    return [f"{s}-{variant}" for s in ("train-lam", "label", "pretrain", "finetune", "eval")]


def test_default_pipeline_has_every_stage_and_the_baselines(tmp_path):
    cfg = load_config("cpu", ["eval.pipeline_parallel=false", "eval.baselines=[rgb,none,none-ft]"])
    names = [n for n, _ in build_pipeline(tmp_path, cfg, progress=False).stages]
    assert names == [
        "collect",
        *variant_stages("unilact"),
        *variant_stages("rgb"),
        "finetune-none",
        "eval-none",
        "finetune-none-ft",
        "eval-none-ft",
        "report",
    ]


def test_parallel_pipeline_runs_the_baselines_as_one_background_lane(tmp_path):
    cfg = load_config("cpu", ["eval.baselines=[rgb,none,none-ft]"])
    p = build_pipeline(tmp_path, cfg, progress=False)
    # every LAM first, one after the other at every thread, and the lane's labels; then the lane
    # and the no-latent rows' evaluations here, each once the lane has fine-tuned its policy
    assert [n for n, _ in p.stages] == [
        "collect",
        "cache",
        "train-lam-unilact",
        "train-lam-rgb",
        "label-rgb",
        "baselines",
        *variant_stages("unilact")[1:],
        "eval-none",
        "eval-none-ft",
        "report",
    ]
    assert p.needs == {"eval-none": "finetune-none", "eval-none-ft": "finetune-none-ft"}
    assert list(p.background) == ["baselines"] and "report" in p.barriers  # the report waits for the lane
    cmd = dict(p.stages)["baselines"]()
    assert cmd[-5:] == ["--preset", str(tmp_path / "config.yaml"), "--lane", "baselines", "--quiet"]
    lane = build_pipeline(tmp_path, cfg, progress=False, lane="baselines")
    assert lane.status_path.name == "pipeline-baselines.json"  # never the main process's status file
    # the no-latent fine-tunings first (the main process waits for them); its LAM stages are done
    # when the main process starts it
    assert [n for n, _ in lane.stages] == ["finetune-none", "finetune-none-ft", *variant_stages("rgb")]
    with pytest.raises(ConfigError, match="lane"):
        build_pipeline(tmp_path, cfg, progress=False, lane="rgb")


# ---------------------------------------------------------------- the evaluation protocol of a policy


@pytest.fixture
def collected_policy(tmp_path, text_dir, monkeypatch):
    """A tiny no-latent policy fine-tuned (1 step) on a dataset given by a *relative* path, whose
    meta/unilact.json gives a protocol unlike the preset's: camera corner2, 40 px, seen = reach only."""
    import numpy as np

    from test_lerobot import make_episode, write_dataset
    from test_policy import stage_cfg
    from unilact.train.stage3 import finetune

    rng = np.random.default_rng(0)
    root = write_dataset(tmp_path / "ds", [make_episode(rng, t=12, index=i, role="demo") for i in range(2)])
    protocol = {"collect": {"camera": "corner2", "resolution": 40}, "seen_tasks": ["reach-v3"]}
    (root / "meta" / "unilact.json").write_text(json.dumps(protocol))
    monkeypatch.chdir(tmp_path)
    run = finetune("ds", tmp_path / "ft", stage_cfg(text_dir, steps=1), progress=False)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # the policy is evaluated from another folder
    return run, root


def test_eval_takes_the_protocol_from_the_policys_dataset(collected_policy, capsys):
    from unilact.cli import main

    run, root = collected_policy
    assert json.loads((run / "config.json").read_text())["dataset"] == str(root.resolve())
    args = [
        "eval",
        "--policy",
        str(run),
        "--out",
        "ev",
        "--tasks",
        "reach-v3,drawer-close-v3",
        "--episodes",
        "1",
        "--quiet",
        "--preset",
        "smoke",
        "eval.max_steps=2",
        "eval.videos_per_task=0",
    ]
    assert main(args) == 0
    result = json.loads(Path("ev/eval.json").read_text())
    assert result["settings"]["camera"] == "corner2" and result["settings"]["resolution"] == 40  # not the preset's
    assert result["tasks"]["reach-v3"]["seen"] and not result["tasks"]["drawer-close-v3"]["seen"]


def test_eval_of_a_policy_whose_dataset_moved_is_an_error_naming_what_to_pass(collected_policy, capsys):
    from unilact.cli import main

    run, root = collected_policy
    moved = root.rename(root.with_name("moved"))
    args = [
        "eval",
        "--policy",
        str(run),
        "--out",
        "ev",
        "--tasks",
        "reach-v3",
        "--episodes",
        "1",
        "--quiet",
        "--preset",
        "smoke",
        "eval.max_steps=2",
        "eval.videos_per_task=0",
    ]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert str(root.resolve()) in err and "is not there" in err and "pass --dataset PATH" in err
    assert not Path("ev/eval.json").exists()
    assert main([*args, "--dataset", str(moved)]) == 0
    assert json.loads(Path("ev/eval.json").read_text())["settings"]["camera"] == "corner2"


def test_a_dataset_without_the_collectors_protocol_is_an_error(tmp_path):
    from unilact.errors import DatasetError
    from unilact.pipeline import dataset_protocol

    (tmp_path / "meta").mkdir()
    with pytest.raises(DatasetError, match="no meta/unilact.json"):
        dataset_protocol(tmp_path / "nothing")
    (tmp_path / "meta" / "unilact.json").write_text(json.dumps({"collect": {"camera": "corner2"}}))
    with pytest.raises(DatasetError, match="field 'seen_tasks' is missing"):
        dataset_protocol(tmp_path)


def test_old_runs_with_a_relative_dataset_path_resolve_from_the_current_folder(tmp_path, monkeypatch):
    from unilact.errors import DatasetError
    from unilact.pipeline import policy_dataset

    (tmp_path / "data").mkdir()
    monkeypatch.chdir(tmp_path)
    assert (
        policy_dataset(tmp_path / "run", {"dataset": "data"}) == tmp_path / "data"
    )  # as older runs stored it: relative
    monkeypatch.chdir(tmp_path / "data")
    with pytest.raises(DatasetError, match="a relative path, resolved from"):
        policy_dataset(tmp_path / "run", {"dataset": "data"})


def test_the_no_latent_baseline_gets_the_same_total_optimiser_steps(tmp_path, monkeypatch):
    from unilact import ablate, pipeline
    from unilact.train import stage3

    cfg = load_config("smoke", ["pretrain.steps=30", "finetune.steps=20", "eval.baselines=[rgb,none,none-ft]"])
    steps = {}
    for build in (
        lambda: pipeline.build_pipeline(tmp_path / "p", cfg, progress=False).stages,
        lambda: pipeline.build_pipeline(tmp_path / "p", cfg, progress=False, lane="baselines").stages,
        lambda: (
            ablate.build_ablation(
                tmp_path / "a", cfg, tables=["modality"], dataset=tmp_path / "d", progress=False
            ).stages
        ),
    ):
        monkeypatch.setattr(
            stage3, "finetune", lambda data, out, c, **kw: steps.__setitem__(str(out), c.finetune.steps)
        )
        for name, fn in build():
            if name.startswith("finetune-"):
                fn()
    assert steps[str(tmp_path / "p" / "finetune-none")] == 50 and steps[str(tmp_path / "p" / "finetune-unilact")] == 20
    assert steps[str(tmp_path / "p" / "finetune-none-ft")] == 20  # the no-latent row at the same action steps
    assert steps[str(tmp_path / "a" / "runs" / "none-s0" / "finetune")] == 50
    assert steps[str(tmp_path / "a" / "runs" / "rgb-s0" / "finetune")] == 20


def test_stage_times_of_both_processes_and_the_wall_span(tmp_path):
    from unilact.pipeline import stage_seconds, wall_minutes

    for name, stages in (
        ("pipeline.json", {"collect": 60, "baselines": 600, "train-lam-unilact": 300}),
        ("pipeline-baselines.json", {"train-lam-rgb": 240, "finetune-none": 120}),
    ):
        (tmp_path / name).write_text(
            json.dumps({"stages": {k: {"state": "done", "seconds": v} for k, v in stages.items()}})
        )
    procs = stage_seconds(tmp_path)
    assert procs == {
        "main": {"collect": 60, "train-lam-unilact": 300},
        "baselines": {"train-lam-rgb": 240, "finetune-none": 120},
    }
    (tmp_path / ".done").mkdir()
    for name, seconds, finished in (("collect", 60, 1060), ("baselines", 600, 1700), ("train-lam-unilact", 300, 1400)):
        (tmp_path / ".done" / f"{name}.json").write_text(json.dumps({"seconds": seconds, "finished": finished}))
    assert wall_minutes(tmp_path) == (1700 - 1000) / 60  # overlapping stages count once


def test_the_foreground_leaves_a_core_to_a_background_stage_and_takes_it_back(tmp_path, monkeypatch):
    import os

    import torch

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 3)
    before, seen = torch.get_num_threads(), []
    torch.set_num_threads(3)
    try:
        p = Pipeline(tmp_path / "run", load_config("smoke"), progress=False)
        p.add("first", lambda: seen.append(torch.get_num_threads()))
        p.add_background("bg", lambda: _write_after(tmp_path / "bg.txt", 1.0))
        p.add("beside", lambda: seen.append(torch.get_num_threads()))
        p.add("needs-bg", lambda: seen.append(torch.get_num_threads()), needs="bg")  # runs once bg has ended
        p.add("after", lambda: seen.append(torch.get_num_threads()), wait=True)
        p.run()
        # the core comes back at the stage that waits for bg, not when bg happens to end
        assert seen == [3, 2, 2, 3] and torch.get_num_threads() == 3
        assert p.done("bg") and json.loads((tmp_path / "run" / ".done" / "bg.json").read_text())["seconds"] >= 1.0
        seen.clear()  # resumed with every stage but the last two done: the same threads as a fresh run
        for name in ("needs-bg", "after"):
            (tmp_path / "run" / ".done" / f"{name}.json").unlink()
        p.run()
        assert seen == [2, 3]
    finally:
        torch.set_num_threads(before)


def test_a_stage_needing_what_the_background_never_made_is_an_error(tmp_path):
    p = Pipeline(tmp_path / "run", load_config("smoke"), progress=False)
    p.add_background("bg", lambda: _write_after(tmp_path / "bg.txt", 0.2))
    p.add("eval-none", lambda: None, needs="finetune-none")  # the background stage makes no such marker
    with pytest.raises(UnilactError, match="eval-none needs finetune-none"):
        p.run()
    assert p.done("bg") and not p.done("eval-none")
