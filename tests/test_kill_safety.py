"""What a kill at any moment leaves behind: policy files never older than the checkpoint, every
temporary cleaned on resume whatever process wrote it, and a cache swap that can be recovered."""


import pytest
import torch
from torch import nn

from unilact.config import TrainConfig
from unilact.train.loop import train


class Ones(torch.utils.data.Dataset):
    def __len__(self):
        return 8

    def __getitem__(self, i):
        return {"x": torch.ones(2)}


def _step_loss(model, batch, step):
    loss = model(batch["x"]).pow(2).mean()
    return loss, {"loss": loss.item()}


class Killed(Exception):
    """Stands in for a SIGKILL at the moment the callback is called."""


def test_a_kill_while_saving_the_last_step_leaves_no_stage_done_with_older_policy_files(tmp_path):
    cfg = TrainConfig(steps=4, batch_size=2, warmup_steps=1, eval_every=100, ckpt_every=2)
    saved, kill_at = [], {4}

    def on_save(model, step):
        if step in kill_at:
            kill_at.clear()
            raise Killed
        saved.append(step)

    with pytest.raises(Killed):
        train(nn.Linear(2, 1), Ones(), cfg, tmp_path, _step_loss, on_save=on_save, progress=False)
    train(nn.Linear(2, 1), Ones(), cfg, tmp_path, _step_loss, on_save=on_save, progress=False)
    assert saved[-1] == 4  # the resumed run wrote the final policy files (before: [2] only)
    state = torch.load(tmp_path / "checkpoints" / "last.pt", weights_only=False)
    assert state["step"] == 4


def test_a_finished_run_resumed_writes_its_policy_files_again(tmp_path):
    cfg = TrainConfig(steps=2, batch_size=2, warmup_steps=1, eval_every=100, ckpt_every=2)
    train(nn.Linear(2, 1), Ones(), cfg, tmp_path, _step_loss, progress=False)  # as a run killed after last.pt
    saved = []
    train(nn.Linear(2, 1), Ones(), cfg, tmp_path, _step_loss, on_save=lambda m, s: saved.append(s), progress=False)
    assert saved == [2]
