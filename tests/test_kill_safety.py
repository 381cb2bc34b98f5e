"""What a kill at any moment leaves behind: policy files never older than the checkpoint, every
temporary cleaned on resume whatever process wrote it, and a cache swap that can be recovered."""

import numpy as np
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


def dead_pid() -> int:
    """The pid of a process that has ended."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_every_temporary_is_cleaned_on_resume_whatever_its_pid(tmp_path):
    import os
    import time

    from unilact.config import load_config
    from unilact.pipeline import Pipeline

    dead, me = dead_pid(), os.getpid()
    left = [
        f"pipeline.json.tmp-{dead}-1",
        f".done/cache.json.tmp-{dead}-2",
        f"data.cache/labels/lam-x/z_rgb.npy.tmp-{dead}-3",
        f"finetune-unilact/checkpoints/last.pt.tmp-{me}-4",  # this pid, from a process of it that was killed
        f"eval-unilact/eval.json.tmp-{dead}-5",
        f"finetune-unilact/tb/events.tmp-{dead}-6",
    ]
    for name in left:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("partial")
    an_hour_ago = time.time() - 3600  # before this process started: another process wrote it
    os.utime(tmp_path / left[3], (an_hour_ago, an_hour_ago))
    build = tmp_path / f"data.cache.tmp-{dead}"  # a cache build's folder
    (build / "labels").mkdir(parents=True)
    (build / "rgb.npy").write_bytes(b"partial")
    live = tmp_path / f"eval-rgb/eval.json.tmp-{me}-7"  # this process is writing it now: kept
    live.parent.mkdir()
    live.write_text("being written")
    p = Pipeline(tmp_path, load_config("smoke"), progress=False)
    p.add("nothing", lambda: None)
    p.run()
    rest = sorted(str(x.relative_to(tmp_path)) for x in tmp_path.rglob("*") if ".tmp-" in x.name)
    assert rest == [str(live.relative_to(tmp_path))]


def test_a_kill_between_the_two_renames_of_a_cache_swap_is_recovered(tmp_path, monkeypatch):
    import os

    from test_lerobot import make_episode, write_dataset
    from unilact.config import DataConfig
    from unilact.data import cache as cache_mod

    rng = np.random.default_rng(0)
    dataset = write_dataset(tmp_path / "ds", [make_episode(rng, t=6, index=i) for i in range(2)])
    cfg = DataConfig(resolution=16)
    built = cache_mod.build_cache(dataset, None, cfg, progress=False)
    built.write_labels("lam-x/z_rgb", np.zeros((len(built), 4), np.int16), {"lam": "x"})
    real, calls = os.replace, []

    def replace(src, dst):  # the first rename happens, the process dies before the second
        calls.append(src)
        if len(calls) == 2:
            raise Killed
        real(src, dst)

    monkeypatch.setattr(cache_mod.os, "replace", replace)
    with pytest.raises(Killed):
        cache_mod._swap_into_place(tmp_path / "new", built.path)
    monkeypatch.setattr(cache_mod.os, "replace", real)
    moved = built.path.with_name(f"{built.path.name}.old-{os.getpid()}")
    assert not built.path.exists() and moved.is_dir()
    moved.rename(built.path.with_name(f"{built.path.name}.old-{dead_pid()}"))  # its writer has ended
    again = cache_mod.build_cache(dataset, None, cfg, progress=False)
    assert again.labels("lam-x/z_rgb") is not None  # the LAM's labels are back, not rebuilt away
    assert [p.name for p in tmp_path.iterdir() if ".old-" in p.name or ".tmp-" in p.name] == []
