"""Pretraining on one dataset and fine-tuning on another: the paper's OXE -> CALVIN route, run
through the CLI with the `paper_oxe` and `paper_calvin` presets at tiny sizes."""

import json

import numpy as np
import pytest

from fixtures.calvin_layout import write_calvin_split
from fixtures.rlds_layout import encode_image, write_rlds_dataset
from fixtures.tiny_models import save_tiny_mae, save_tiny_text_model
from unilact.cli import main


def tiny(mae, t5) -> list[str]:
    """Overrides that shrink a paper preset to seconds on a CPU, its structure (frozen MAE and T5,
    min-max depth, H, chunk, heads) untouched."""
    lam = dict(
        mae_dir=mae,
        image_size=32,
        patch=8,
        fdm_patch=8,
        width=32,
        heads=2,
        idm_depth=1,
        fdm_width=32,
        fdm_depth=1,
        fdm_heads=2,
        queries=4,
        codebook_size=16,
        unified_codebook_size=16,
    )
    policy = dict(
        mae_dir=mae, text_dir=t5, image_size=32, patch=8, width=32, depth=1, heads=2, mlp_hidden=32, text_tokens=8
    )
    train = dict(steps=2, batch_size=4, precision="fp32", warmup_steps=1, eval_every=2, ckpt_every=2, log_every=1)
    out = ["data.resolution=32"]
    out += [f"lam.{k}={v}" for k, v in lam.items()] + [f"policy.{k}={v}" for k, v in policy.items()]
    return out + [f"{s}.{k}={v}" for s in ("lam_train", "pretrain", "finetune") for k, v in train.items()]


def moving_box_depth(i: int, feats: dict) -> dict:
    """Depth with a box that moves with the step (the fixture's plane alone is the same frame after
    min-max normalisation, so a LAM would have no depth motion to encode)."""
    frames = []
    for t in range(len(feats["steps/observation/depth"])):
        d = np.full((32, 32), 1500, np.uint16)
        d[8:16, 2 + 3 * t : 10 + 3 * t] = 900 + 50 * i
        frames.append(encode_image(d, "png"))
    return {**feats, "steps/observation/depth": frames}


@pytest.fixture(scope="module")
def route(tmp_path_factory):
    root = tmp_path_factory.mktemp("oxe2calvin")
    mae, t5 = str(save_tiny_mae(root / "mae")), str(save_tiny_text_model(root / "t5", kind="t5"))
    oxe = write_rlds_dataset(
        root / "fractal20220817_data" / "0.1.0",
        episodes=4,
        steps=(8, 9, 8, 9),
        size=32,
        depth=True,
        mutate=moving_box_depth,
    )
    calvin = write_calvin_split(root / "task_ABC_D" / "training", size=48)
    # the OXE side: depth from the dataset's own depth feature (after `unilact depth` it would be a LeRobot copy)
    oxe_args = ["--preset", "paper_oxe", *tiny(mae, t5), "data.depth_key=steps/observation/depth"]
    assert main(["train-lam", "--dataset", str(oxe), "--out", str(root / "lam"), "--quiet", *oxe_args]) == 0
    assert (
        main(
            [
                "pretrain",
                "--lam",
                str(root / "lam"),
                "--dataset",
                str(oxe),
                "--out",
                str(root / "pre"),
                "--quiet",
                *oxe_args,
            ]
        )
        == 0
    )
    return root, calvin, ["--preset", "paper_calvin", *tiny(mae, t5)]


def test_pretrained_on_oxe_fine_tunes_on_calvin(route):
    root, calvin, calvin_args = route
    assert (
        main(
            [
                "finetune",
                "--init",
                str(root / "pre"),
                "--dataset",
                str(calvin),
                "--out",
                str(root / "ft"),
                "--quiet",
                *calvin_args,
            ]
        )
        == 0
    )
    meta = json.loads((root / "ft" / "config.json").read_text())
    assert meta["init"] == str((root / "pre").resolve()) and meta["lam"] == str((root / "lam").resolve())
    assert meta["data"]["rgb_key"] == "rgb_static" and meta["action_dim"] == 7  # CALVIN's own camera and actions
    labels = json.loads(next((calvin.parent / "training.cache" / "labels").glob("*/set.json")).read_text())
    assert labels["frame_offset"] == 5  # the LAM's H of 0.1667 s at CALVIN's 30 Hz
    rows = [json.loads(x) for x in (root / "ft" / "metrics.jsonl").read_text().splitlines()]
    assert any("eval/l1_arm_decode" in r for r in rows)


def test_settings_that_must_match_across_datasets_are_still_checked(route, capsys):
    root, calvin, calvin_args = route
    for override, named in (
        ("data.frame_offset=3", "H = 3 frames at this dataset's 30 fps"),
        ("data.depth_norm=clip", "data.depth_norm='clip' (used: 'minmax')"),
    ):
        rc = main(
            [
                "finetune",
                "--init",
                str(root / "pre"),
                "--dataset",
                str(calvin),
                "--out",
                str(root / "bad"),
                "--quiet",
                *calvin_args,
                override,
            ]
        )
        assert rc == 2 and named in capsys.readouterr().err
        assert not (root / "bad").exists()
