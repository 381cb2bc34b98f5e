"""`unilact ablate`: the variants of the paper's three tables, shared LAMs, deduplicated runs, report."""

import json

import pytest

from unilact.ablate import build_ablation, variants, write_ablation_report
from unilact.config import load_config
from unilact.errors import ConfigError


def test_tables_hold_the_papers_rows():
    names = {t: [v.name for v in variants((t,))] for t in ("modality", "outputs", "task")}
    assert names["modality"] == ["none", "rgb", "depth", "rgb+depth", "unified", "unilarn"]
    assert names["outputs"] == ["pre-urd-ft-urd", "pre-urd-ft-u", "pre-u-ft-urd", "pre-u-ft-u"]
    assert names["task"] == ["single-task", "multi-task"]


def test_one_lam_per_mode_and_identical_variants_trained_once(tmp_path):
    stages = [
        n
        for n, _ in build_ablation(
            tmp_path, load_config("smoke"), seeds=2, dataset=tmp_path / "d", progress=False
        ).stages
    ]
    assert [n for n in stages if n.startswith("train-lam-")] == [
        "train-lam-rgb",
        "train-lam-depth",
        "train-lam-rgb+depth",
        "train-lam-unified",
        "train-lam-unilarn",
    ]
    # unilarn (defaults) == pretrain U->{U,R,D} + finetune U->U == single-task: one run per seed, two aliases
    assert "finetune-unilarn-s1" in stages and "same-pre-urd-ft-u-s1" in stages and "same-single-task-s0" in stages
    assert "finetune-pre-urd-ft-u-s0" not in stages
    assert "pretrain-none-s0" not in stages and "finetune-none-s0" in stages  # no latents: no stage 2
    with pytest.raises(ConfigError, match="not among"):
        build_ablation(tmp_path, load_config("smoke"), tables=["modality", "speed"], progress=False)


def test_stage2_runs_shared_by_variants_that_differ_only_in_finetuning(tmp_path):
    stages = [
        n for n, _ in build_ablation(tmp_path, load_config("smoke"), dataset=tmp_path / "d", progress=False).stages
    ]
    # pre-urd-ft-urd fine-tunes from unilarn's stage-2 run; pre-u-ft-u from pre-u-ft-urd's
    assert "finetune-pre-urd-ft-urd-s0" in stages and "pretrain-pre-urd-ft-urd-s0" not in stages
    assert "pretrain-pre-u-ft-urd-s0" in stages and "pretrain-pre-u-ft-u-s0" not in stages
    assert "finetune-pre-u-ft-u-s0" in stages


def test_given_lams_are_used_instead_of_training_them(tmp_path, data_and_lam):
    _, lam = data_and_lam  # a unilarn LAM
    stages = [
        n
        for n, _ in build_ablation(
            tmp_path, load_config("smoke"), dataset=tmp_path / "d", lams={"unilarn": lam}, progress=False
        ).stages
    ]
    assert "train-lam-unilarn" not in stages and "label-unilarn" in stages and "train-lam-rgb" in stages
    with pytest.raises(ConfigError, match="trained in mode 'unilarn'"):
        build_ablation(tmp_path, load_config("smoke"), dataset=tmp_path / "d", lams={"rgb": lam}, progress=False)
    with pytest.raises(ConfigError, match="not a trained LAM"):
        build_ablation(tmp_path, load_config("smoke"), dataset=tmp_path / "d", lams={"rgb": tmp_path}, progress=False)


def test_report_averages_seeds(tmp_path):
    for name, seed, seen in (("rgb", 0, 0.2), ("rgb", 1, 0.4), ("unilarn", 0, 0.6)):
        d = tmp_path / "runs" / f"{name}-s{seed}" / "eval"
        d.mkdir(parents=True)
        tasks = {"reach-v3": {"rate": seen, "seen": True}, "drawer-close-v3": {"rate": 0.0, "seen": False}}
        (d / "eval.json").write_text(json.dumps({"seen": seen, "unseen": 0.0, "overall": seen / 2, "tasks": tasks}))
    text = write_ablation_report(tmp_path, load_config("smoke"), variants(("modality",)), seeds=2).read_text()
    assert "| RGB (Moto-style) | 30.0 ± 10.0 | 0.0 ± 0.0 | 15.0 ± 5.0 | 2 |" in text
    assert "| unified + modality-specific (UniLARN) | 60.0 | 0.0 | 30.0 | 1 |" in text
    assert "| depth | – | – | – | 0 |" in text
    assert "Policy head: the cpu presets' skip route" in text
    assert (tmp_path / "taskwise.png").is_file()
