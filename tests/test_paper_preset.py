"""The paper presets at their real shapes through the CLI (scripts/check_paper_preset.sh): every
stage of paper, paper_calvin and paper_oxe finishes. About an hour on one thread of a busy 2-core CPU; peak RSS 5.6 GB, ~33 GB of disk."""

import importlib.util
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow
SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "paper_preset_check.py"


def test_every_stage_of_the_paper_presets_runs_at_paper_size(tmp_path):
    spec = importlib.util.spec_from_file_location("paper_preset_check", SCRIPT)
    check = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(check)
    r = check.run_check(tmp_path, threads=2)
    names = {(s["preset"], s["name"]) for s in r["stages"]}
    for preset, stages in (
        ("paper", ("collect", "cache", "train-lam", "label", "pretrain", "finetune", "eval", "act", "serve")),
        ("paper_calvin", ("cache", "train-lam", "label", "pretrain", "finetune", "serve")),
        ("paper_oxe", ("train-lam", "pretrain", "ft-calvin")),
    ):
        assert {(preset, s) for s in stages} <= names
    gpt = r["params"]["paper preset"]["trainable_m"][3]
    assert abs(gpt - check.PAPER_PARAMS_M) < 2.0  # 88.2 M against the paper's 89.8 M
    feats = r["paper"]["features"]
    assert set(feats) == {"rgb", "depth"} and all(f["shape"] == [197, 1024] for f in feats.values())
    assert r["paper"]["act"]["chunk"][0] == 5 and r["paper"]["serve"]["actions"] == [5, 4]
    assert r["paper_calvin"]["serve"]["actions"] == [5, 7]
