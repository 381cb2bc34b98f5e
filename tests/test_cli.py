"""Bad input: one-line errors naming the thing and the problem, non-zero exits, nothing overwritten."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from test_lerobot import make_episode, write_dataset
from unilact.cli import main


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize(
    "args, message",
    [
        (["--tasks", "reach,pick-plac"], "unknown Meta-World task 'pick-plac'"),
        (["--camera", "corner9"], "unknown camera 'corner9'"),
        (["--resolution", "8"], "collect.resolution=8 is outside 16-1024"),
        (["--resolution", "2000"], "collect.resolution=2000 is outside 16-1024"),
        (
            ["collect.episodes_per_tsk=3"],
            "unknown key 'collect.episodes_per_tsk' (did you mean 'collect.episodes_per_task'?)",
        ),
    ],
)
def test_collect_rejects_bad_settings(tmp_path, capsys, args, message):
    out = tmp_path / "ds"
    code, _, err = run(capsys, "collect", "--out", str(out), "--quiet", *args)
    assert code == 2
    assert message in err and err.count("\n") == 1
    assert not out.exists()


def test_collect_refuses_foreign_directory(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("precious")
    code, _, err = run(capsys, "collect", "--out", str(out), "--quiet", "--tasks", "reach")
    assert code == 2 and "exists and is not a unilact dataset" in err
    assert [p.name for p in out.iterdir()] == ["notes.txt"] and (out / "notes.txt").read_text() == "precious"


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    rng = np.random.default_rng(0)
    return write_dataset(tmp_path_factory.mktemp("v") / "ds", [make_episode(rng, index=i) for i in range(3)])


def test_validate_summary(good, capsys):
    code, out, _ = run(capsys, "validate", str(good))
    assert code == 0
    assert "3 episodes, 90 frames" in out and "depth observation.images.cam_depth (mm)" in out


def test_validate_lists_every_problem(good, tmp_path, capsys):
    bad = tmp_path / "bad"
    shutil.copytree(good, bad)
    (bad / "videos/observation.images.cam/chunk-000/file-001.mp4").unlink()
    info = json.loads((bad / "meta/info.json").read_text())
    info["total_frames"] = 91
    (bad / "meta/info.json").write_text(json.dumps(info))
    code, out, _ = run(capsys, "validate", str(bad))
    assert code == 1
    assert "2 problem(s)" in out
    assert "total_frames=91 but episode lengths sum to 90" in out
    assert "file-001.mp4: video file missing" in out


@pytest.mark.parametrize(
    "damage, message",
    [
        (
            lambda d: (d / "data/chunk-000/file-000.parquet").write_bytes(
                (d / "data/chunk-000/file-000.parquet").read_bytes()[:500]
            ),
            "unreadable parquet",
        ),
        (lambda d: (d / "meta/info.json").write_text("{not json"), "info.json: not valid JSON"),
        (lambda d: (d / "meta/info.json").unlink(), "info.json: missing"),
        (
            lambda d: (d / "videos/observation.images.cam/chunk-000/file-000.mp4").write_bytes(b"\0" * 100),
            "cannot decode video",
        ),
    ],
)
def test_validate_corrupt(good, tmp_path, capsys, damage, message):
    bad = tmp_path / "bad"
    shutil.copytree(good, bad)
    damage(bad)
    code, out, _ = run(capsys, "validate", str(bad))
    assert code == 1 and message in out


def test_validate_missing_path(tmp_path, capsys):
    code, out, _ = run(capsys, "validate", str(tmp_path / "nope"))
    assert code == 1 and "no such dataset directory" in out


def test_console_script_exit_code(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "unilact.cli", "collect", "--out", str(tmp_path / "x"), "--tasks", "nope"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and proc.stderr.startswith("unilact collect: error: unknown Meta-World task 'nope'")


@pytest.mark.parametrize(
    "argv, message",
    [
        (["finetune", "--dataset", "D", "--out", "O", "finetune.stepz=3"], "did you mean 'finetune.steps'?"),
        (["pretrain", "--lam", "L", "--dataset", "D", "--out", "O", "--task", "both"], "policy.task='both'"),
        (["pretrain", "--lam", "L", "--dataset", "D", "--out", "O", "policy.targets=[u,x]"], "not among u, r, d"),
        (["finetune", "--dataset", "D", "--out", "O", "--init", "nowhere"], "nowhere: not a trained policy"),
    ],
)
def test_policy_stages_reject_bad_settings(tmp_path, capsys, monkeypatch, argv, message):
    monkeypatch.chdir(tmp_path)
    code, _, err = run(capsys, *argv)
    assert code == 2 and message in err, err
    assert not (tmp_path / "O").exists()  # nothing created on a bad setting


def test_info_of_a_paper_preset_with_its_checkpoint_directories_filled_in(tmp_path, capsys):
    """What the paper presets ask for (lam.mae_dir, policy.mae_dir, policy.text_dir set): `info`
    counts the loaded encoders instead of refusing to load them on the meta device."""
    from fixtures.tiny_models import save_tiny_mae, save_tiny_text_model
    from test_cross_dataset import tiny

    mae, t5 = str(save_tiny_mae(tmp_path / "mae")), str(save_tiny_text_model(tmp_path / "t5", kind="t5"))
    assert main(["info", "--preset", "paper", *tiny(mae, t5)]) == 0
    out = capsys.readouterr().out
    assert "stage 1 UniLARN (unilarn, encoder mae): 0.08 M trainable, 0.02 M frozen" in out  # the tiny MAE, loaded
