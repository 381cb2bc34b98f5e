"""Stages 2-3 (the UniLACT GPT): attention structure, KV cache, learning, saving and the Policy API."""

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from fixtures.tiny_models import save_tiny_text_model
from test_lerobot import write_dataset
from test_stage1 import tiny_cfg
from unilact.config import Config, DataConfig, PolicyConfig, TrainConfig
from unilact.data.cache import FrameCache, default_cache_dir
from unilact.errors import ConfigError
from unilact.models.policy import LatentSpec, UniLACT
from unilact.models.text import TextEncoder
from unilact.policy import Policy
from unilact.train.stage1 import train_lam
from unilact.train.stage2 import load_policy, pretrain
from unilact.train.stage3 import finetune

SPEC = LatentSpec("unilarn", 4, {"rgb": 16, "depth": 16, "unified": 16})


def tiny_policy_cfg(text_dir, **kw) -> PolicyConfig:
    base = dict(
        text_dir=str(text_dir),
        image_size=32,
        patch=8,
        enc_width=32,
        enc_depth=1,
        enc_heads=2,
        width=32,
        depth=2,
        heads=2,
        mlp_hidden=32,
        dropout=0.0,
    )
    return PolicyConfig(**{**base, **kw})


def tiny_model(text_dir, spec=SPEC, targets=("u", "r", "d"), **kw) -> UniLACT:
    torch.manual_seed(0)
    return UniLACT(tiny_policy_cfg(text_dir, **kw), spec, 4, 5, list(targets)).eval()


def inputs(b=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.randint(0, 256, (b, 3, 32, 32), dtype=torch.uint8, generator=g)
    texts = ["open the drawer", "push", "reach the button door window"][:b]
    return rgb, texts, torch.randint(0, 16, (b, 4), generator=g)


KEYPOINT_SKIP = {
    "action_skip": True,
    "skip_input": "keypoints",
    "encoder": "conv",
    "conv_channels": [8, 8],
    "keypoints": 4,
}
HEADS = [{}, {"action_skip": True}] + [{"action_skip": True, "action_context": c} for c in ("latents", "codes")]
HEADS += [{**KEYPOINT_SKIP, "action_context": c} for c in ("latents", "codes")]


@pytest.mark.parametrize("head", HEADS)
def test_kv_cache_decoding_matches_full_recompute(text_dir, head):
    model = tiny_model(text_dir, **head)
    rgb, texts, _ = inputs()
    cached, full = model.generate(rgb, texts, use_cache=True), model.generate(rgb, texts, use_cache=False)
    assert torch.equal(cached["codes"], full["codes"])
    torch.testing.assert_close(cached["arm"], full["arm"], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(cached["gripper"], full["gripper"], rtol=1e-5, atol=1e-6)
    # greedy decoding is the argmax of the teacher-forced pass over its own codes
    tf = model(rgb, texts, "u", cached["codes"], True, torch.zeros(3, dtype=torch.bool))
    assert torch.equal(tf["logits"]["u"].argmax(-1), cached["codes"])
    torch.testing.assert_close(tf["arm"], cached["arm"], rtol=1e-5, atol=1e-6)


def test_latent_prediction_is_causal(text_dir):
    model = tiny_model(text_dir)
    rgb, texts, codes = inputs()
    a = model(rgb, texts, "r", codes, False)["logits"]["r"]
    changed = codes.clone()
    changed[:, 2:] = (changed[:, 2:] + 5) % 16
    b = model(rgb, texts, "r", changed, False)["logits"]["r"]
    torch.testing.assert_close(a[:, :3], b[:, :3])  # slot i sees z_1..z_i only
    assert not torch.allclose(a[:, 3], b[:, 3])


@pytest.mark.parametrize("head", HEADS)
def test_blocked_action_queries_ignore_the_latents_and_skip_mode_equals_blocking(text_dir, head):
    model = tiny_model(text_dir, **head)
    rgb, texts, codes = inputs()
    other = (codes + 7) % 16
    block = torch.ones(3, dtype=torch.bool)
    free = torch.zeros(3, dtype=torch.bool)
    blocked = [model(rgb, texts, "u", c, True, block)["arm"] for c in (codes, other)]
    seen = [model(rgb, texts, "u", c, True, free)["arm"] for c in (codes, other)]
    torch.testing.assert_close(blocked[0], blocked[1])
    assert not torch.allclose(seen[0], seen[1])
    torch.testing.assert_close(model.generate(rgb, texts, decode=False)["arm"], blocked[0], rtol=1e-5, atol=1e-6)


def test_action_skip_route_reads_the_image_and_text_past_the_transformer(text_dir):
    rgb, texts, _ = inputs()
    other = torch.flip(rgb, dims=[-1])
    for skip in (False, True):
        model = tiny_model(text_dir, action_skip=skip, encoder="conv", conv_channels=[8, 8], keypoints=4)
        model.gpt.forward = lambda x, **kw: torch.zeros_like(x)  # cut the transformer's route
        a, b = (model.generate(x, texts, decode=False)["arm"] for x in (rgb, other))
        c = model.generate(rgb, ["close the window"] * 3, decode=False)["arm"]
        assert torch.equal(a, b) != skip and torch.equal(a, c) != skip  # exact: no other route exists


def test_keypoint_skip_reads_the_raw_keypoints_not_the_tokens(text_dir):
    rgb, texts, _ = inputs()
    other = torch.flip(rgb, dims=[-1])
    for source in ("tokens", "keypoints"):
        kw = {**KEYPOINT_SKIP, "skip_input": source, "action_context": "latents"}
        model = tiny_model(text_dir, **kw)
        assert model.skip_proj.in_features == 32 + (2 * 4 if source == "keypoints" else 5 * 32)
        with torch.no_grad():  # kill the token route: every visual token is the same constant
            for p in (model.image.kp_proj, model.image.pool_proj.weight, model.visual_proj.weight):
                p.zero_()
        a, b = (model.generate(x, texts, decode=False)["arm"] for x in (rgb, other))
        assert torch.equal(a, b) == (source == "tokens")  # only the raw (x, y) still carry o_t
    with pytest.raises(ConfigError, match="skip_input"):
        tiny_policy_cfg(text_dir, skip_input="keypoints", action_skip=True)  # the vit encoder has no keypoints


@pytest.mark.parametrize("context", ["all", "latents", "codes"])
def test_action_context_latents_hides_the_prefix_from_the_action_queries(text_dir, context):
    model = tiny_model(text_dir, action_skip=True, action_context=context)
    torch.nn.init.zeros_(model.skip_proj.weight)  # cut the skip route: o_t can only arrive through attention
    rgb, texts, codes = inputs()
    other = torch.flip(rgb, dims=[-1])
    block = torch.ones(3, dtype=torch.bool)  # latents hidden too: with `latents` nothing but the queries is seen
    for run in (lambda x: model.generate(x, texts, decode=False), lambda x: model(x, texts, "u", codes, True, block)):
        assert torch.equal(run(rgb)["arm"], run(other)["arm"]) == (context != "all")
    # (with the latents visible, o_t still reaches the queries through the latent tokens' own attention)
    with pytest.raises(ConfigError, match="action_skip"):
        tiny_policy_cfg(text_dir, action_context="latents")


@pytest.mark.parametrize("context", ["latents", "codes"])
def test_no_latent_queries_alone_equal_the_full_masked_pass(text_dir, context):
    # a no-latent policy runs only its action queries through the transformer; that must be the
    # masked pass over [prefix | queries] (text, o_t hidden from the queries, causal among them)
    model = tiny_model(text_dir, spec=None, targets=(), action_skip=True, action_context=context)
    rgb, texts, _ = inputs()
    x, valid, xy = model.prefix(rgb, texts)
    queries = model.action_queries.expand(3, -1, -1)
    full = model._run(torch.cat([x, queries], 1), valid, None, hide_prefix=model.chunk)[:, -model.chunk :]
    ref = model.action_out(full, model.skip(x, valid, xy))
    for out in (model(rgb, texts, None, None, True), model.generate(rgb, texts)):
        torch.testing.assert_close(out["arm"], ref["arm"], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(out["gripper"], ref["gripper"], rtol=1e-5, atol=1e-6)
    with torch.no_grad():
        # the first query is seen by every later one (causal); a random direction, since a constant
        # shift of every channel is what the first LayerNorm removes (moved == ref up to rounding)
        model.action_queries[:, 0] += torch.randn(
            model.action_queries.shape[-1], generator=torch.Generator().manual_seed(0)
        )
    moved = model(rgb, texts, None, None, True)["arm"]
    assert (moved[:, 1:] - ref["arm"][:, 1:]).abs().max() > 1e-3  # well beyond rounding


@pytest.mark.parametrize("source", ["labels", "predicted"])
def test_plan_codes_come_from_the_labels_or_the_gpts_own_predictions(text_dir, source):
    model = tiny_model(text_dir, action_skip=True, action_context="codes", plan_source=source)
    rgb, texts, codes = inputs()
    last = codes.clone()
    last[:, -1] = (last[:, -1] + 3) % 16  # z_N: in the labels' plan, but no slot's prediction depends on it
    free = torch.zeros(3, dtype=torch.bool)
    a, b = (model(rgb, texts, "u", c, True, free)["arm"] for c in (codes, last))
    assert torch.equal(a, b) == (source == "predicted")
    if source == "predicted":  # acting teacher-forced on its own greedy codes = acting after decoding them
        dec = model.generate(rgb, texts)
        tf = model(rgb, texts, "u", dec["codes"], True, free)
        torch.testing.assert_close(tf["arm"], dec["arm"], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("head", HEADS)
def test_text_padding_is_never_attended(text_dir, head):
    """Two instructions of 1 and 3 tokens in one batch: the short one's padding columns are kept (the
    long one uses them), so only the key mask keeps them out. The padded sample acts as it does
    alone, and junk in its padding rows changes nothing, teacher-forced and decoding."""
    model = tiny_model(text_dir, **head)
    rgb, _, codes = inputs(b=2)
    texts = ["push", "open the drawer"]
    _, mask = model.text(texts)
    assert mask[0].sum() == 1 and mask[1].sum() == 3  # sample 0 is padded where sample 1 is not
    both = model(rgb, texts, "u", codes, True)["arm"]
    decoded = model.generate(rgb, texts)["arm"]
    torch.testing.assert_close(both[:1], model(rgb[:1], texts[:1], "u", codes[:1], True)["arm"], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(decoded[:1], model.generate(rgb[:1], texts[:1])["arm"], rtol=1e-5, atol=1e-6)
    orig = model.text.forward

    def junk_pads(texts):
        f, m = orig(texts)
        return torch.where(m[..., None], f, torch.randn_like(f) * 10), m

    model.text.forward = junk_pads
    torch.testing.assert_close(model(rgb, texts, "u", codes, True)["arm"], both)
    torch.testing.assert_close(model.generate(rgb, texts)["arm"], decoded)


@pytest.mark.parametrize(
    "mode, wanted, expect",
    [
        ("unilarn", ["u", "r", "d"], ["u", "r", "d"]),
        ("unified", ["u", "r", "d"], ["u"]),
        ("rgb", ["u"], ["r"]),
        ("rgb+depth", ["u", "r", "d"], ["r", "d"]),
        ("depth", ["u", "d"], ["d"]),
    ],
)
def test_lam_modes_map_onto_targets(mode, wanted, expect):
    assert LatentSpec(mode, 4, {}).resolve(wanted, "policy.targets") == expect


def test_unsupported_targets_are_an_error():
    with pytest.raises(ConfigError, match="only provides"):
        LatentSpec("unified", 4, {}).resolve(["r", "d"], "policy.targets")
    with pytest.raises(ConfigError, match="not among"):
        PolicyConfig(targets=["x"])


def test_tiny_model_overfits_one_batch(text_dir):
    """Latent cross-entropy from ln(16) = 2.77 to < 0.05 and arm L1 < 0.05 on one batch."""
    from unilact.train.stage2 import latent_loss
    from unilact.train.stage3 import action_loss

    model = tiny_model(text_dir).train()
    rgb, texts, codes = inputs(b=3)
    actions = torch.rand(3, 5, 4) * 2 - 1
    batch = {
        "rgb": rgb,
        "instruction": texts,
        "targets": {"s/z_unified": codes},
        "actions": actions,
        "action_mask": torch.ones(3, 5, dtype=torch.bool),
    }
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    for _ in range(250):
        lat, logs, out = latent_loss(model, batch, "s", "u", with_actions=True, block_latents=torch.zeros(3).bool())
        act, act_logs = action_loss(model, out, batch)
        (lat + act).backward()
        opt.step()
        opt.zero_grad()
    assert logs["ce_u"] < 0.05 and logs["acc_u"] == 1.0, logs
    assert act_logs["l1_arm"] < 0.05 and act_logs["bce_gripper"] < 0.5, act_logs


def test_finetune_step_loss_weighs_the_latent_loss_and_turns_targets_by_step(text_dir):
    """Stage 3's step loss (the one `finetune` and benchmarks/bench_cpu_modes.py train on) is
    latent_weight x the latent loss of targets[step % len] + the action loss; no targets: actions only."""
    from unilact.train.stage2 import latent_loss
    from unilact.train.stage3 import action_loss, finetune_step_loss

    model = tiny_model(text_dir)
    rgb, texts, codes = inputs()
    batch = {
        "rgb": rgb,
        "instruction": texts,
        "actions": torch.rand(3, 5, 4) * 2 - 1,
        "action_mask": torch.ones(3, 5, dtype=torch.bool),
        "latent_valid": torch.ones(3, dtype=torch.bool),
        "targets": {f"s/z_{c}": codes for c in ("unified", "rgb", "depth")},
    }
    blocked = torch.ones(3, dtype=torch.bool)  # latent_mask_prob 1.0: every sample blocked, no draw
    policy = dataclasses.replace(model.cfg, latent_mask_prob=1.0, latent_weight=0.3)
    for step, target in ((0, "u"), (1, "r"), (5, "d")):
        loss, logs = finetune_step_loss(model, batch, step, "s", ["u", "r", "d"], policy)
        lat, _, out = latent_loss(model, batch, "s", target, with_actions=True, block_latents=blocked)
        torch.testing.assert_close(loss, 0.3 * lat + action_loss(model, out, batch)[0])
        assert f"ce_{target}" in logs and logs["loss"] == pytest.approx(loss.item())
    alone, logs = finetune_step_loss(model, batch, 0, None, [], policy)
    plain = action_loss(model, model(rgb, texts, None, None, True), batch)[0]
    torch.testing.assert_close(alone, plain)
    assert not any(k.startswith("ce_") for k in logs)


# ---------------------------------------------------------------- the stages end to end, tiny


def stage_cfg(text_dir, steps=6, holdout=0.0, **policy) -> Config:
    tc = TrainConfig(
        steps=steps, batch_size=8, warmup_steps=2, eval_every=steps, ckpt_every=steps, log_every=1, lr=1e-3
    )
    return Config(
        data=DataConfig(resolution=32, frame_offset=2, augment_shift=0, action_chunk=5, holdout=holdout),
        policy=tiny_policy_cfg(text_dir, **policy),
        pretrain=tc,
        finetune=tc,
    )


def test_pretrain_then_finetune_then_act(data_and_lam, text_dir, tmp_path):
    dataset, lam = data_and_lam
    cfg = stage_cfg(text_dir)
    run2 = pretrain(lam, dataset, tmp_path / "pre", cfg, progress=False)
    lines = [json.loads(x) for x in (run2 / "metrics.jsonl").read_text().splitlines()]
    assert {"train/ce_u", "train/ce_r", "train/ce_d"} <= set().union(*lines)  # single-task: u, r, d in turn
    assert {"eval/acc_u", "eval/acc_r", "eval/acc_d"} <= set(lines[-1])
    run3 = finetune(dataset, tmp_path / "ft", cfg, init=run2, progress=False)
    meta = json.loads((run3 / "config.json").read_text())
    assert meta["stage"] == "finetune" and meta["init"] == str(run2.resolve())
    assert "Policy head: the paper's" in (run3 / "report.md").read_text()  # stage_cfg: the paper's head
    evals = [json.loads(x) for x in (run3 / "metrics.jsonl").read_text().splitlines() if "eval/" in x]
    assert {"eval/l1_arm_decode", "eval/l1_arm_skip", "eval/gripper_acc_skip", "eval/acc_u"} <= set(evals[-1])
    policy = Policy.from_pretrained(run3)
    frame = np.zeros((64, 48, 3), np.uint8)  # any camera size: resized like the cache
    assert policy.act(frame, "do thing 0").shape == (5, 4)
    assert policy.act(np.stack([frame] * 3), ["do thing 0"] * 3, decode=False).shape == (3, 5, 4)
    chunk = policy.act(frame, "do thing 0")
    assert set(np.unique(chunk[:, 3])) <= {-1.0, 1.0}  # the gripper comes back as -1 / +1


def test_an_evaluation_records_what_it_evaluated(data_and_lam, text_dir, tmp_path):
    """eval.json names the policy (its weights' hash, variant, preset, seed, init), the code, torch,
    the CPU and whether latents were decoded; the Markdown says so, and states the policy's head."""
    import hashlib

    from unilact.eval.rollout import evaluate, write_eval_markdown

    dataset, lam = data_and_lam
    cfg = dataclasses.replace(stage_cfg(text_dir, steps=1, action_skip=True, action_context="latents"), preset="tiny")
    cfg.finetune = dataclasses.replace(cfg.finetune, seed=3)
    ft = finetune(dataset, tmp_path / "ft", cfg, lam_run=lam, progress=False)
    policy = Policy.from_pretrained(ft, decode=False)
    evaluate(
        policy,
        ["reach-v3"],
        tmp_path / "eval",
        episodes=1,
        max_steps=3,
        resolution=32,
        videos_per_task=0,
        progress=False,
    )
    saved = json.loads((tmp_path / "eval" / "eval.json").read_text())
    p = saved["policy"]
    assert (
        p["path"] == str(ft.resolve())
        and p["sha256"] == hashlib.sha256((ft / "model.safetensors").read_bytes()).hexdigest()
    )
    assert (p["variant"], p["preset"], p["seed"], p["init"], p["stage"]) == ("unilarn", "tiny", 3, None, "finetune")
    assert p["head"]["action_skip"] is True and p["head"]["action_context"] == "latents"
    assert set(saved["code"]) == {"commit", "dirty"} and saved["torch"] == torch.__version__ and saved["cpu"]
    assert saved["settings"]["decode"] is False and saved["settings"]["execute_setting"] is None
    text = write_eval_markdown(saved)
    assert "latents skipped" in text and "variant unilarn, preset tiny, training seed 3" in text
    assert "Policy head: the cpu presets' skip route" in text and "policy.action_context=latents" in text


def test_finetune_uses_only_demo_episodes(data_and_lam, text_dir, tmp_path):
    dataset, lam = data_and_lam
    run = finetune(dataset, tmp_path / "ft", stage_cfg(text_dir, steps=2), lam_run=lam, progress=False)
    meta = json.loads((run / "config.json").read_text())
    cache = FrameCache(default_cache_dir(dataset))
    assert meta["train_episodes"] and all(cache.episodes[i]["role"] == "demo" for i in meta["train_episodes"])


def demo_episode(t=14):
    """A demo like a scripted one: a block moves across the image, the actions follow smoothly in
    time and the gripper closes halfway."""
    from unilact.data.episode import Episode

    rgb = np.full((t, 32, 32, 3), 60, np.uint8)
    phase = np.linspace(0, np.pi, t)
    for k in range(t):
        y, x = 4 + (k * 2) % 22, 2 + k * 2
        rgb[k, y : y + 8, x : x + 8] = (250, 200, 40)
    actions = np.stack([np.cos(phase), np.sin(phase), np.cos(2 * phase), np.where(phase > 1.5, 1.0, -1.0)], 1)
    return Episode(
        rgb=rgb,
        depth=np.full((t, 32, 32), 1.0, np.float32),
        actions=actions.astype(np.float32),
        states=np.zeros((t, 39), np.float32),
        success=np.arange(t) >= t - 2,
        instruction="do thing 0",
        task="task-0",
        fps=80,
        role="demo",
        index=0,
    )


def test_policy_predicts_a_single_demo_back(tmp_path, text_dir):
    """One demo episode, fine-tuned from scratch (no latents): its own frames give back its actions."""
    ep = demo_episode()
    dataset = write_dataset(tmp_path / "one", [ep])
    # lr 1e-3: arm L1 0.024-0.031 over 3 text-fixture seeds and 1 or 2 threads; at 3e-3 the fit was
    # chaotic (0.02-0.19 depending on the thread count's rounding)
    cfg = stage_cfg(text_dir, steps=400)
    cfg.finetune = dataclasses.replace(cfg.finetune, lr=1e-3, warmup_steps=10, eval_every=400)
    cfg.policy = dataclasses.replace(cfg.policy, gripper_weight=1.0)
    run = finetune(dataset, tmp_path / "ft", cfg, progress=False)
    policy = Policy.from_pretrained(run)
    cache = FrameCache(default_cache_dir(dataset))
    pred = policy.act(np.asarray(cache.rgb[:10]), [ep.instruction] * 10)  # (10, 5, 4)
    truth = np.stack([cache.actions[t : t + 5] for t in range(10)])
    arm_l1 = np.abs(pred[..., :3] - truth[..., :3]).mean()
    grip_acc = ((pred[..., 3] > 0) == (truth[..., 3] > 0)).mean()
    assert arm_l1 < 0.1, arm_l1  # actions are uniform in [-1, 1]: guessing the mean gives ~0.5
    assert grip_acc > 0.9, grip_acc


def test_from_pretrained_gives_bit_identical_actions_in_a_new_process(data_and_lam, text_dir, tmp_path):
    dataset, lam = data_and_lam
    run = finetune(dataset, tmp_path / "ft", stage_cfg(text_dir, steps=3), lam_run=lam, progress=False)
    frames = np.random.default_rng(0).integers(0, 256, (2, 32, 32, 3), dtype=np.uint8)
    np.save(tmp_path / "frames.npy", frames)
    here = Policy.from_pretrained(run).act(frames, ["do thing 0", "do thing 1"])
    code = (
        f"import numpy as np; from unilact.policy import Policy; "
        f"p = Policy.from_pretrained({str(run)!r}); "
        f"np.save({str(tmp_path / 'out.npy')!r}, p.act(np.load({str(tmp_path / 'frames.npy')!r}), "
        f"['do thing 0', 'do thing 1']))"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
    there = np.load(tmp_path / "out.npy")
    assert there.dtype == here.dtype and np.array_equal(there, here)


def test_saved_policy_leaves_out_frozen_encoders(data_and_lam, text_dir, tmp_path):
    from safetensors.torch import load_file

    dataset, lam = data_and_lam
    run = finetune(dataset, tmp_path / "ft", stage_cfg(text_dir, steps=2), lam_run=lam, progress=False)
    keys = load_file(str(run / "model.safetensors")).keys()
    assert not any(k.startswith("text.") for k in keys)
    assert {"arm_mean", "arm_std"} <= set(keys)
    model, _ = load_policy(run)
    assert model.arm_std.min() > 0


def test_text_encoders_load_from_local_directories(tmp_path):
    bert = TextEncoder.load(save_tiny_text_model(tmp_path / "b"), max_tokens=6)
    t5 = TextEncoder.load(save_tiny_text_model(tmp_path / "t", kind="t5"), max_tokens=6)
    for enc in (bert, t5):
        feats, mask = enc(["open the drawer", "push the button door window close reach pick"])
        assert feats.shape == (2, 6, 32) and mask.dtype == torch.bool
        assert mask[0].sum() < mask[1].sum() == 6  # truncated at max_tokens, padding masked
        assert (feats[~mask] == 0).all()
    with pytest.raises(ConfigError, match="no config.json"):
        TextEncoder.load(tmp_path / "nothing", 4)


def test_pretrain_runs_as_two_ddp_processes(data_and_lam, text_dir, tmp_path):
    """Single-task batches leave the other heads unused: DDP must still run and keep ranks equal."""
    import torch.multiprocessing as mp

    from test_stage1 import _free_port

    dataset, lam = data_and_lam
    pretrain(lam, dataset, tmp_path / "warm", stage_cfg(text_dir, steps=1), progress=False)  # labels made once
    out = tmp_path / "ddp"
    mp.spawn(
        _ddp_pretrain, args=(2, _free_port(), str(dataset), str(lam), str(text_dir), str(out)), nprocs=2, join=True
    )
    a, b = (torch.load(out / f"state.rank{r}.pt") for r in (0, 1))
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=f"{k} differs across ranks")
    assert (out / "model.safetensors").is_file()


def _ddp_pretrain(rank, world, port, dataset, lam, text_dir, out):
    import os
    from pathlib import Path

    from unilact.train import stage2

    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world), RANK=str(rank), LOCAL_RANK=str(rank)
    )
    torch.set_num_threads(1)
    captured = {}
    original = stage2.train

    def capture(model, *args, **kwargs):
        captured["model"] = original(model, *args, **kwargs)
        return captured["model"]

    stage2.train = capture
    try:
        stage2.pretrain(lam, dataset, Path(out), stage_cfg(text_dir, steps=4), progress=False)
    finally:
        stage2.train = original
    torch.save(captured["model"].trainable_state_dict(), Path(out) / f"state.rank{rank}.pt")
    torch.distributed.barrier()
    torch.distributed.destroy_process_group()


def test_multi_task_pretraining_scores_every_target_each_step(data_and_lam, text_dir, tmp_path):
    dataset, lam = data_and_lam
    run = pretrain(lam, dataset, tmp_path / "multi", stage_cfg(text_dir, steps=2, task="multi"), progress=False)
    first = json.loads((run / "metrics.jsonl").read_text().splitlines()[0])
    assert {"train/ce_u", "train/ce_r", "train/ce_d"} <= set(first)  # one step, three heads


def test_rgb_only_lam_pretrains_on_its_own_codes(data_and_lam, text_dir, tmp_path):
    dataset, _ = data_and_lam
    lam = train_lam(dataset, tmp_path / "lam-rgb", tiny_cfg(mode="rgb", steps=2, holdout=0.0), progress=False)
    run = pretrain(lam, dataset, tmp_path / "pre", stage_cfg(text_dir, steps=2), progress=False)
    meta = json.loads((run / "config.json").read_text())
    assert meta["targets"] == ["r"] and meta["latent"]["mode"] == "rgb"
    model, _ = load_policy(run)
    assert list(model.code_embed) == ["rgb"]  # inputs are the RGB codes themselves (Moto)


def test_multi_task_model_uses_its_trained_multi_start_token_everywhere(text_dir):
    """Multi-task pretraining trains only the MULTI BOS; asking for one target (held-out accuracy,
    fine-tuning) and decoding must start from it, never from the untrained per-target tokens."""
    model = tiny_model(text_dir, task="multi")
    rgb, texts, codes = inputs()

    def ask():
        return (
            model(rgb, texts, "u", codes, True)["logits"]["u"],
            model.generate(rgb, texts)["codes"],
            model(rgb, texts, "multi", codes, True)["logits"]["u"],
        )

    before = ask()
    torch.testing.assert_close(before[0], before[2])  # one target = that head of the multi-task pass
    with torch.no_grad():
        for t in ("u", "r", "d"):
            model.bos[t].normal_(std=5.0)  # untrained per-target tokens: must not matter
    for a, b in zip(before, ask(), strict=True):
        torch.testing.assert_close(a, b)
    with torch.no_grad():
        model.bos["multi"].normal_(std=5.0)
    assert not torch.allclose(before[0], ask()[0])


def test_multi_task_finetuning_trains_the_multi_start_token(data_and_lam, text_dir, tmp_path):
    from safetensors.torch import load_file

    dataset, lam = data_and_lam
    cfg = stage_cfg(text_dir, steps=2, task="multi", latent_mask_prob=0.0)
    pre = pretrain(lam, dataset, tmp_path / "pre", cfg, progress=False)
    ft = finetune(dataset, tmp_path / "ft", cfg, init=pre, progress=False)
    a, b = load_file(str(pre / "model.safetensors")), load_file(str(ft / "model.safetensors"))
    assert not torch.equal(a["bos.multi"], b["bos.multi"])  # fine-tuning's latent loss starts from it
    assert torch.equal(a["bos.u"], b["bos.u"])  # the per-target token stays out of it


# ---------------------------------------------------------------- overrides a stage cannot honour


def test_finetune_init_refuses_architecture_overrides(data_and_lam, text_dir, tmp_path):
    dataset, lam = data_and_lam
    cfg = stage_cfg(text_dir, steps=1)
    pre = pretrain(lam, dataset, tmp_path / "pre", cfg, progress=False)
    wider = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, width=64, heads=4))
    with pytest.raises(
        ConfigError,
        match=r"policy.width=64 \(used: 32\), policy.heads=4 \(used: 2\): the "
        r"architecture comes from the --init run",
    ):
        finetune(dataset, tmp_path / "ft-wide", wider, init=pre, progress=False)
    assert not (tmp_path / "ft-wide").exists()
    ft_only = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, latent_mask_prob=0.0, arm_weight=2.0))
    run = finetune(dataset, tmp_path / "ft", ft_only, init=pre, progress=False)  # fine-tuning keys may change
    assert json.loads((run / "config.json").read_text())["policy"]["latent_mask_prob"] == 0.0


@pytest.mark.parametrize("pretrain_dim, pretrain_chunk", [(7, 5), (4, 3)])
def test_finetune_on_another_embodiment_loads_everything_but_the_action_head(
    data_and_lam, text_dir, tmp_path, monkeypatch, pretrain_dim, pretrain_chunk
):
    """Pretrained with 7-dim actions (another robot's dataset) or another chunk, fine-tuned with 4-dim
    actions and chunk 5: the GPT and latent weights are the init's, the action head is fresh, and it trains."""
    from test_lerobot import make_episode
    from unilact.models.policy import ACTION_HEAD
    from unilact.train import stage3

    dataset, lam = data_and_lam
    rng = np.random.default_rng(2)
    other = write_dataset(
        tmp_path / "robot7", [make_episode(rng, t=18, index=i, action_dim=pretrain_dim) for i in range(4)]
    )
    cfg = stage_cfg(text_dir, steps=2)
    cfg.finetune = dataclasses.replace(cfg.finetune, seed=1)  # a fresh head is not the pretraining run's init
    pre_cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, action_chunk=pretrain_chunk))
    pre = pretrain(lam, other, tmp_path / "pre", pre_cfg, progress=False)
    init = json.loads((pre / "config.json").read_text())
    assert (init["action_dim"], init["chunk"]) == (pretrain_dim, pretrain_chunk)
    at_start = {}

    def train(model, *args, **kwargs):  # the state fine-tuning starts from
        at_start.update({k: v.clone() for k, v in model.trainable_state_dict().items()})
        return real_train(model, *args, **kwargs)

    real_train = stage3.train
    monkeypatch.setattr(stage3, "train", train)
    ft = finetune(dataset, tmp_path / "ft", cfg, init=pre, progress=False)
    from safetensors.torch import load_file

    pretrained, tuned = load_file(str(pre / "model.safetensors")), load_file(str(ft / "model.safetensors"))
    head = [k for k in at_start if k.startswith(ACTION_HEAD)]
    assert {k.split(".")[0] for k in head} == {
        "action_queries",
        "action_mlp",
        "arm_head",
        "gripper_head",
        "arm_mean",
        "arm_std",
    }
    for k, v in at_start.items():
        if k in head:  # fresh: another shape, or at the fine-tuning run's own init
            assert v.shape != pretrained[k].shape or not torch.equal(v, pretrained[k]), k
        else:
            assert torch.equal(v, pretrained[k]), k
    assert at_start["arm_head.weight"].shape[0] == 3 and tuned["action_queries"].shape[1] == 5
    assert not torch.equal(tuned["arm_head.weight"], at_start["arm_head.weight"])  # it trained
    assert not torch.equal(tuned["gpt.blocks.0.attn.qkv.weight"], at_start["gpt.blocks.0.attn.qkv.weight"])
    rows = [json.loads(x) for x in (ft / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["train/l1_arm"]) for r in rows if "train/l1_arm" in r)
    assert Policy.from_pretrained(ft).act(np.zeros((32, 32, 3), np.uint8), "do thing 0").shape == (5, 4)


@pytest.mark.parametrize("key, value", [("resolution", 16), ("frame_offset", 3), ("depth_far", 2.0)])
def test_stages_2_3_refuse_data_settings_their_lams_labels_fix(data_and_lam, text_dir, tmp_path, key, value):
    dataset, lam = data_and_lam
    cfg = stage_cfg(text_dir, steps=1)
    cfg.data = dataclasses.replace(cfg.data, **{key: value})
    with pytest.raises(
        ConfigError,
        match=rf"data.{key}={value!r} \(used: .*\): stages 2-3 read the cache and "
        "labels of the LAM run",
    ):
        pretrain(lam, dataset, tmp_path / "pre", cfg, progress=False)
    with pytest.raises(ConfigError, match=rf"data.{key}={value!r}"):
        finetune(dataset, tmp_path / "ft", cfg, lam_run=lam, progress=False)
    honoured = stage_cfg(text_dir, steps=1)  # settings stages 2-3 do honour may differ from the LAM's
    honoured.data = dataclasses.replace(honoured.data, augment_shift=1, action_chunk=3)
    pretrain(lam, dataset, tmp_path / "pre-ok", honoured, progress=False)


def test_no_latent_run_with_other_data_settings_cannot_wipe_the_lams_labels(data_and_lam, text_dir, tmp_path):
    from unilact.errors import DatasetError
    from unilact.train.stage1 import default_label_set, ensure_labels

    dataset, lam = data_and_lam
    ensure_labels(lam, dataset, progress=False)
    cfg = stage_cfg(text_dir, steps=1)
    cfg.data = dataclasses.replace(cfg.data, resolution=16)
    with pytest.raises(
        DatasetError,
        match=r"holds the latent labels of .*data.resolution=16 \(the cache's: 32\) "
        "would delete them",
    ):
        finetune(dataset, tmp_path / "ft-none", cfg, progress=False)
    cache = FrameCache(default_cache_dir(dataset))
    assert cache.resolution == 32 and cache.label_set(default_label_set(lam)) is not None


# ---------------------------------------------------------------- fairness: the same frames, split and supervision


def test_stage3_held_out_demos_are_never_seen_by_stages_1_and_2(text_dir, tmp_path):
    from test_lerobot import make_episode

    rng = np.random.default_rng(1)
    eps = [make_episode(rng, t=12, index=i, role="demo" if i < 6 else "video") for i in range(12)]
    dataset = write_dataset(tmp_path / "ds", eps)
    lam = train_lam(dataset, tmp_path / "lam", tiny_cfg(steps=1, holdout=0.34), progress=False)
    cfg = stage_cfg(text_dir, steps=1, holdout=0.34)
    pre = pretrain(lam, dataset, tmp_path / "pre", cfg, progress=False)
    ft = finetune(dataset, tmp_path / "ft", cfg, init=pre, progress=False)
    meta = {r: json.loads((r / "config.json").read_text()) for r in (lam, pre, ft)}
    held = set(meta[ft]["val_episodes"])
    assert len(held) == 2  # one of the 3 demos of each of the 2 tasks
    assert held <= set(meta[lam]["val_episodes"]) and held <= set(meta[pre]["val_episodes"])
    assert held.isdisjoint(meta[lam]["train_episodes"]) and held.isdisjoint(meta[pre]["train_episodes"])


def test_a_run_made_with_another_split_is_refused(tmp_path):
    from unilact.errors import UnilactError
    from unilact.train.stage3 import check_held_out_unseen

    (tmp_path / "config.json").write_text(json.dumps({"train_episodes": [0, 1, 4]}))
    check_held_out_unseen([2, 3], tmp_path, None)
    with pytest.raises(UnilactError, match=r"trained on episodes \[4\] that stage 3 holds out"):
        check_held_out_unseen([2, 4], None, tmp_path)


def test_episode_numbers_of_another_dataset_are_not_held_out_episodes(tmp_path):
    """A LAM / --init run trained on another dataset (OXE before CALVIN) shares episode numbers, not episodes."""
    from unilact.errors import UnilactError
    from unilact.train.stage3 import check_held_out_unseen

    for name in ("oxe", "calvin"):  # datasets are told apart by content
        (tmp_path / name / "meta").mkdir(parents=True)
        (tmp_path / name / "meta" / "info.json").write_text(f'{{"name": "{name}"}}')
    (tmp_path / "config.json").write_text(json.dumps({"dataset": str(tmp_path / "oxe"), "train_episodes": [0, 1, 4]}))
    check_held_out_unseen([2, 4], tmp_path, tmp_path, tmp_path / "calvin")
    with pytest.raises(UnilactError, match=r"the LAM run trained on episodes \[4\]"):
        check_held_out_unseen([2, 4], tmp_path, None, tmp_path / "oxe")


def test_every_variant_fine_tunes_on_the_same_frames(data_and_lam, text_dir, tmp_path):
    """With latents the last H frames of a demo have no label; they still supervise the actions."""
    dataset, lam = data_and_lam
    cfg = stage_cfg(text_dir, steps=1)
    runs = {
        "lam": finetune(dataset, tmp_path / "lam", cfg, lam_run=lam, progress=False),
        "none": finetune(dataset, tmp_path / "none", cfg, progress=False),
    }
    meta = {k: json.loads((r / "config.json").read_text()) for k, r in runs.items()}
    cache = FrameCache(default_cache_dir(dataset))
    frames = sum(cache.episodes[i]["length"] for i in meta["none"]["train_episodes"])
    assert meta["lam"]["train_episodes"] == meta["none"]["train_episodes"]
    assert meta["lam"]["train_samples"] == meta["none"]["train_samples"] == frames


def test_unlabelled_frames_add_no_latent_loss_and_act_without_latents(text_dir):
    from unilact.train.stage2 import latent_loss
    from unilact.train.stage3 import latent_block

    model = tiny_model(text_dir)
    rgb, texts, codes = inputs()
    labelled = {"rgb": rgb, "instruction": texts, "targets": {"s/z_unified": codes}}
    loss, _, _ = latent_loss(model, labelled, "s", "u")
    partly = {**labelled, "targets": {"s/z_unified": torch.cat([codes[:2], torch.full_like(codes[2:], -1)])}}
    loss_partly, logs, _ = latent_loss(model, partly, "s", "u")
    first_two, _, _ = latent_loss(
        model, {**labelled, "rgb": rgb[:2], "instruction": texts[:2], "targets": {"s/z_unified": codes[:2]}}, "s", "u"
    )
    torch.testing.assert_close(loss_partly, first_two * 2 / 3)  # the fixed denominator: all B x N slots
    assert loss_partly < loss and 0 <= logs["acc_u"] <= 1
    batch = {"rgb": rgb, "latent_valid": torch.tensor([True, False, True])}
    assert latent_block(batch, 0.0).tolist() == [False, True, False]
    assert latent_block(batch, 1.0).all()


def test_eval_samples_sets_how_many_windows_stages_2_and_3_evaluate(data_and_lam, text_dir, tmp_path, monkeypatch):
    import unilact.train.stage2 as stage2
    import unilact.train.stage3 as stage3

    dataset, lam = data_and_lam
    sizes = []

    def recording(fn):
        def wrapped(model, windows, idx, *a, **k):
            sizes.append(len(idx))
            return fn(model, windows, idx, *a, **k)

        return wrapped

    monkeypatch.setattr(stage2, "latent_accuracy", recording(stage2.latent_accuracy))
    monkeypatch.setattr(stage3, "action_metrics", recording(stage3.action_metrics))
    cfg = stage_cfg(text_dir, steps=2)
    cfg = dataclasses.replace(
        cfg,
        pretrain=dataclasses.replace(cfg.pretrain, eval_samples=3),
        finetune=dataclasses.replace(cfg.finetune, eval_samples=2),
    )
    finetune(
        dataset,
        tmp_path / "ft",
        cfg,
        init=pretrain(lam, dataset, tmp_path / "pre", cfg, progress=False),
        progress=False,
    )
    assert sizes == [3, 2]


def test_held_out_episodes_without_labelled_frames_leave_the_evaluation_on_training_frames(
    text_dir, tmp_path, monkeypatch
):
    """A held-out set whose episodes are all shorter than H (no latent labels) must not crash the
    end of pretraining; the held-out metrics then come from the training frames."""
    import unilact.train.stage2 as stage2
    from test_lerobot import make_episode

    rng = np.random.default_rng(0)
    eps = [
        make_episode(rng, t=t, index=i, role=r) for i, (t, r) in enumerate(((18, "demo"), (18, "video"), (2, "video")))
    ]
    dataset = write_dataset(tmp_path / "ds", eps)
    lam = train_lam(dataset, tmp_path / "lam", tiny_cfg(steps=2, holdout=0.0), progress=False)
    monkeypatch.setattr(stage2, "split_episodes", lambda cache, *a, **k: ([0, 1], [2]))
    run = pretrain(lam, dataset, tmp_path / "pre", stage_cfg(text_dir, steps=2), progress=False)
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert any("eval/acc_u" in r for r in rows) and (run / "report.md").is_file()
