"""The oracle-plan diagnostic: a fine-tuned latent policy's action error on held-out seen-task demos
and video-only-task video, acting from its generated latents, from the LAM's labels, or none."""

import numpy as np
import pytest
import torch

from test_latent_transfer import pretrained  # noqa: F401  (the module-scoped stage-2 fixture)
from test_policy import stage_cfg
from unilact.errors import UnilactError
from unilact.eval.oracle_plan import MODES, oracle_plan, oracle_plan_markdown, route_errors
from unilact.train.stage1 import ensure_labels
from unilact.train.stage3 import finetune


@pytest.fixture(scope="module")
def finetuned(pretrained, text_dir, tmp_path_factory):  # noqa: F811
    run2, lam, dataset = pretrained
    cfg = stage_cfg(text_dir, steps=3, holdout=0.25)
    return finetune(dataset, tmp_path_factory.mktemp("oracle") / "ft", cfg, init=run2, progress=False), run2


def test_oracle_plan_on_a_finetuned_policy(finetuned):
    run, _ = finetuned
    result = oracle_plan(run)
    for group in ("seen", "unseen"):
        g = result[group]
        assert g["episodes"] >= 1 and g["windows"] > 0 and g["slots"] > 0
        assert set(MODES) <= set(g) and all(np.isfinite(g[k]["l1_arm"]) for k in MODES)
        assert 0.0 <= g["generated"]["gripper_acc"] <= 1.0
    rows = oracle_plan_markdown({"unilact-alldemos-s0": result})
    assert sum(r.startswith("| unilact-alldemos-s0 |") for r in rows) == 2


def test_a_pretraining_run_is_refused(finetuned):
    _, run2 = finetuned
    with pytest.raises(UnilactError, match="not a fine-tuned latent policy"):
        oracle_plan(run2)


def test_oracle_mode_feeds_the_labels_and_mean_action_is_the_floor(finetuned, pretrained):  # noqa: F811
    """With the policy's action route replaced by one that returns each window's true actions when
    it is fed that window's own labels (and zeros otherwise), the oracle plan scores 0 and the
    generated latents (here: labels shifted by one code) score what zero actions do."""
    run, _ = finetuned
    _, lam, dataset = pretrained
    from unilact.data.windows import PolicyWindows
    from unilact.train.stage2 import load_policy

    model, meta = load_policy(run)
    cache, label_set = ensure_labels(lam, dataset, progress=False)
    names = [f"{label_set}/z_{c}" for c in model.latent.sizes]
    windows = PolicyWindows(cache, meta["chunk"], labels=names)
    code = f"{label_set}/z_{model.input_code(model.latent.primary)}"
    truth = {windows[i]["rgb"].numpy().tobytes(): windows[i] for i in range(len(windows))}

    def normalised(rgb, key="actions"):  # the windows' true actions as the model's arm output
        acts = torch.stack([truth[r.numpy().tobytes()][key] for r in rgb])
        g = model.gripper_dim
        arm = torch.cat([acts[..., :g], acts[..., g + 1 :]], -1)
        return {"arm": (arm - model.arm_mean) / model.arm_std, "gripper": acts[..., g] * 10}

    class StandIn(torch.nn.Module):  # the policy's interface: right actions only from the right plan
        latent, gripper_dim, arm_mean, arm_std = model.latent, model.gripper_dim, model.arm_mean, model.arm_std
        input_code, actions = model.input_code, model.actions

        def __init__(self):
            super().__init__()
            self.p = torch.nn.Parameter(torch.zeros(1))

        def generate(self, rgb, texts, decode=True):
            return {"arm": torch.zeros_like(normalised(rgb)["arm"]), "gripper": normalised(rgb)["gripper"]}

        def forward(self, rgb, texts, target, codes_in, with_actions, plan_source=None):
            own = torch.stack([truth[r.numpy().tobytes()]["targets"][code] for r in rgb]).clamp(min=0)
            out = normalised(rgb)
            if not torch.equal(codes_in, own):
                out["arm"] = torch.zeros_like(out["arm"])
            return out

    r = route_errors(StandIn(), windows, label_set, max_windows=40, batch_size=7)
    assert r["oracle"]["l1_arm"] == pytest.approx(0.0, abs=1e-5)
    assert r["generated"]["l1_arm"] == pytest.approx(r["blocked"]["l1_arm"])
    assert r["generated"]["l1_arm"] == pytest.approx(r["mean_action"]["l1_arm"], rel=1e-5)  # zeros = the mean
    assert r["generated"]["l1_arm"] > 0.01 and r["oracle"]["gripper_acc"] == 1.0


def test_the_oracle_feeds_the_lams_labels_to_a_policy_reading_its_predictions(pretrained, text_dir, tmp_path):  # noqa: F811
    """plan_source=predicted trains the skip route on the GPT's argmax codes; the oracle plan still
    feeds it the LAM's labels (before, it fed the argmax: no oracle at all)."""
    import copy
    import dataclasses

    from unilact.data.windows import PolicyWindows
    from unilact.train.stage2 import load_policy

    _, lam, dataset = pretrained
    cfg = stage_cfg(text_dir, steps=3, holdout=0.25, action_skip=True, action_context="codes", plan_source="predicted")
    run = finetune(dataset, tmp_path / "ft", cfg, lam_run=lam, progress=False)
    model, meta = load_policy(run)
    cache, label_set = ensure_labels(lam, dataset, progress=False)
    windows = PolicyWindows(cache, meta["chunk"], labels=[f"{label_set}/z_{c}" for c in model.latent.sizes])
    reads_labels = copy.deepcopy(model)
    reads_labels.cfg = dataclasses.replace(model.cfg, plan_source="labels")
    got, want = (route_errors(m, windows, label_set, max_windows=24) for m in (model, reads_labels))
    assert got["oracle"] == want["oracle"] and got["generated"] == want["generated"]


def test_unseen_episodes_are_the_fine_tuning_datasets_own_held_out_ones(finetuned, tmp_path):
    """Not the --init run's val_episodes, which index another dataset when stage 2 ran on one."""
    import json
    import shutil

    from unilact.config import DataConfig
    from unilact.data.cache import FrameCache, default_cache_dir
    from unilact.data.windows import split_episodes
    from unilact.eval.latent_transfer import task_split

    run, run2 = finetuned
    init, ft = tmp_path / "pre", tmp_path / "ft"
    shutil.copytree(run2, init)
    shutil.copytree(run, ft)
    meta2 = json.loads((init / "config.json").read_text())
    (init / "config.json").write_text(json.dumps({**meta2, "val_episodes": [0]}))  # another dataset's numbers
    meta = json.loads((ft / "config.json").read_text())
    (ft / "config.json").write_text(json.dumps({**meta, "init": str(init)}))
    cache = FrameCache(default_cache_dir(meta["dataset"]))
    data = DataConfig(**meta["data"])
    unseen = task_split(cache.episodes, split_episodes(cache, data.holdout, seed=data.split_seed)[1])["unseen"]
    assert unseen and oracle_plan(ft)["unseen"]["episodes"] == len(unseen)
