"""`finetune.task_balance`: every task's frames drawn equally often, not in proportion to its episode lengths."""

import numpy as np
import pytest
import torch
from torch import nn

from unilact.config import TrainConfig, load_config
from unilact.errors import ConfigError
from unilact.train.loop import balanced_order, batch_indices, group_members, train


def test_balanced_order_gives_every_group_an_equal_share():
    groups = np.repeat([0, 1, 2], [2, 5, 13])  # n = 20: shares 7, 7, 6
    order = balanced_order(group_members(groups), np.random.default_rng(0))
    assert len(order) == 20
    assert np.bincount(groups[order]).tolist() == [7, 7, 6]
    small = np.bincount(order[groups[order] == 0], minlength=2)
    assert sorted(small.tolist()) == [3, 4]  # 7 slots over 2 samples: each 3 or 4 times
    big = order[groups[order] == 2]
    assert len(set(big.tolist())) == 6  # a larger group: a subset, no repeats
    assert np.array_equal(order, balanced_order(group_members(groups), np.random.default_rng(0)))
    assert not np.array_equal(order, balanced_order(group_members(groups), np.random.default_rng(1)))


def test_batch_indices_balanced_over_an_epoch_and_unchanged_without_groups():
    cfg = TrainConfig(batch_size=10, seed=3)
    groups = np.repeat([0, 1], [90, 10])  # one task has 90% of the frames
    drawn = np.concatenate([batch_indices(100, s, 0, cfg, 0, 1, group_members(groups)) for s in range(10)])  # one epoch
    assert np.bincount(groups[drawn]).tolist() == [50, 50]
    plain = np.concatenate([batch_indices(100, s, 0, cfg, 0, 1) for s in range(10)])
    assert np.array_equal(plain, np.random.default_rng((3, 0)).permutation(100))  # the default order, bit for bit


class TaskSet(torch.utils.data.Dataset):
    """Task 0 has 30 frames, task 1 has 6."""

    tasks = np.repeat([0, 1], [30, 6])

    def __len__(self):
        return len(self.tasks)

    def __getitem__(self, i):
        return {"x": torch.ones(2), "task": int(self.tasks[i])}

    def sample_tasks(self):
        return self.tasks


@pytest.mark.parametrize("balance", [False, True])
def test_training_loop_draws_tasks_equally_with_task_balance(tmp_path, balance):
    seen = []

    def step_loss(model, batch, step):
        seen.extend(batch["task"].tolist())
        loss = model(batch["x"]).pow(2).mean()
        return loss, {"loss": loss.item()}

    cfg = TrainConfig(steps=12, batch_size=12, warmup_steps=1, eval_every=100, ckpt_every=100, task_balance=balance)
    train(nn.Linear(2, 1), TaskSet(), cfg, tmp_path, step_loss, progress=False)
    share = np.bincount(seen) / len(seen)
    assert share[1] == pytest.approx(0.5 if balance else 6 / 36)


def test_task_balance_is_a_fine_tuning_key_only(tmp_path):
    from unilact.train.stage2 import pretrain

    assert load_config("smoke", ["finetune.task_balance=true"]).finetune.task_balance
    with pytest.raises(ConfigError, match="pretrain.task_balance=true: stages 1-2 draw every"):
        pretrain(tmp_path / "lam", tmp_path / "d", tmp_path / "p", load_config("smoke", ["pretrain.task_balance=true"]))
    assert not (tmp_path / "p").exists()


def test_policy_windows_number_each_sample_by_its_episodes_task(tmp_path):
    from test_lerobot import make_episode, write_dataset
    from unilact.config import DataConfig
    from unilact.data.cache import build_cache
    from unilact.data.windows import PolicyWindows

    rng = np.random.default_rng(0)
    lengths = [12, 7, 9, 5]  # episodes 0, 2 are task-0; 1, 3 task-1 (make_episode alternates)
    dataset = write_dataset(tmp_path / "ds", [make_episode(rng, t=t, index=i) for i, t in enumerate(lengths)])
    cache = build_cache(dataset, None, DataConfig(resolution=32, frame_offset=2), progress=False)
    windows = PolicyWindows(cache, 5, episodes=[1, 2, 3])
    tasks = windows.sample_tasks()
    names = list(dict.fromkeys(e["task_name"] for e in cache.episodes))
    assert [names[k] for k in tasks] == [
        cache.episodes[windows[i]["episode"]]["task_name"] for i in range(len(windows))
    ]
    assert np.bincount(tasks).tolist() == [9, 12]
