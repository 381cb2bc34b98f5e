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
