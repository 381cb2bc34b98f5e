"""The routes between stages: a refused run leaves nothing that blocks its corrected rerun, a new
action head frees the gripper, datasets are one by content, the camera travels with the policy."""

import dataclasses

import pytest

from test_policy import stage_cfg
from unilact.errors import ConfigError
from unilact.train.stage2 import pretrain


def test_a_refused_pretrain_leaves_no_run_folder_and_its_corrected_rerun_runs(data_and_lam, text_dir, tmp_path):
    dataset, lam = data_and_lam
    wrong = stage_cfg(text_dir, steps=1)
    wrong.data = dataclasses.replace(wrong.data, frame_offset=3)  # the LAM labels at H = 2
    with pytest.raises(ConfigError, match="data.frame_offset=3"):
        pretrain(lam, dataset, tmp_path / "pre", wrong, progress=False)
    assert not (tmp_path / "pre").exists()
    run = pretrain(lam, dataset, tmp_path / "pre", stage_cfg(text_dir, steps=1), progress=False)
    assert (run / "model.safetensors").is_file()


def test_a_robot_without_a_gripper_fine_tunes_a_new_head_on_a_pretrained_policy(data_and_lam, text_dir, tmp_path):
    """gripper_dim is the action head's, which fine-tuning learns anew for another robot: here
    every dimension continuous (policy.gripper_dim=null), no BCE target and no ±1 outputs."""
    import json

    import numpy as np

    from unilact.policy import Policy
    from unilact.train.stage3 import finetune

    dataset, lam = data_and_lam
    pre = pretrain(lam, dataset, tmp_path / "pre", stage_cfg(text_dir, steps=1), progress=False)
    cfg = stage_cfg(text_dir, steps=2, gripper_dim=None)
    ft = finetune(dataset, tmp_path / "ft", cfg, init=pre, progress=False)
    assert json.loads((ft / "config.json").read_text())["policy"]["gripper_dim"] is None
    rows = [json.loads(x) for x in (ft / "metrics.jsonl").read_text().splitlines()]
    assert not any("train/bce_gripper" in r for r in rows)
    policy = Policy.from_pretrained(ft)
    assert policy.model.gripper_head is None and policy.model.arm_head.out_features == 4
    chunk = policy.act(np.zeros((32, 32, 3), np.uint8), "do thing 0")
    assert not set(np.unique(chunk[:, 3])) <= {-1.0, 1.0}  # the last dimension is continuous


def test_held_out_checks_know_a_dataset_by_its_content_wherever_it_lies(tmp_path):
    """A copy of the dataset elsewhere, or a run that recorded no `dataset`, is the same dataset
    (before, both counted as another one, so an older LAM trained on held-out episodes passed)."""
    import json
    import shutil

    from unilact.data.cache import content_fingerprint
    from unilact.errors import UnilactError
    from unilact.train.stage3 import check_held_out_unseen

    data, other = tmp_path / "data", tmp_path / "other"
    for root, text in ((data, "mt10"), (other, "calvin")):
        (root / "meta").mkdir(parents=True)
        (root / "meta" / "info.json").write_text(json.dumps({"name": text}))
        (root / "videos.mp4").write_bytes(b"frames")
    copy = tmp_path / "mounted" / "data"
    shutil.copytree(data, copy)  # new modification times, the same files
    lam = tmp_path / "lam"
    lam.mkdir()
    for info in (
        {"dataset": str(data)},
        {"dataset": str(tmp_path / "gone"), "dataset_fingerprint": content_fingerprint(data)},
        {},
    ):
        (lam / "config.json").write_text(json.dumps({**info, "train_episodes": [0, 1, 2, 3]}))
        with pytest.raises(UnilactError, match=r"the LAM run trained on episodes \[2, 3\] that stage 3 holds out"):
            check_held_out_unseen([2, 3], lam, None, copy)
    (lam / "config.json").write_text(json.dumps({"dataset": str(other), "train_episodes": [0, 1, 2, 3]}))
    check_held_out_unseen([2, 3], lam, None, copy)  # another dataset: its episode numbers are other episodes


def test_the_policy_carries_its_training_camera_to_evaluate_the_server_and_the_robot_loop(
    data_and_lam, text_dir, tmp_path
):
    """Its config.json records the camera of its frames; `evaluate`, the server's metadata and
    examples/robot_loop.py use it by default, and a camera other than it is named."""
    import importlib.util
    import json
    import shutil
    from pathlib import Path

    from unilact.eval.rollout import evaluate
    from unilact.policy import Policy
    from unilact.serve.server import policy_metadata
    from unilact.train.stage3 import finetune

    dataset, _ = data_and_lam
    data = Path(shutil.copytree(dataset, tmp_path / "data"))
    (data / "meta" / "unilact.json").write_text(json.dumps({"collect": {"camera": "near", "resolution": 48}}))
    run = finetune(data, tmp_path / "ft", stage_cfg(text_dir, steps=1), progress=False)
    assert json.loads((run / "config.json").read_text())["camera"] == {"name": "near", "resolution": 48}
    policy = Policy.from_pretrained(run)
    result = evaluate(
        policy, ["reach-v3"], tmp_path / "eval", episodes=1, max_steps=2, videos_per_task=0, progress=False
    )
    s = result["settings"]
    assert (s["camera"], s["resolution"], s["policy_camera"]) == ("near", 48, {"name": "near", "resolution": 48})
    metadata = policy_metadata(policy, "observation/image", "prompt", None)
    assert metadata["camera"] == {"name": "near", "resolution": 48}
    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("robot_loop", root / "examples" / "robot_loop.py")
    loop = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(loop)
    assert loop.frames_camera(metadata, None, None) == ("near", 48)
    assert loop.frames_camera(metadata, "workspace", 128) == ("workspace", 128)  # asked for: named, not refused
    with pytest.raises(SystemExit, match="records no camera"):
        loop.frames_camera({"camera": None}, None, None)
