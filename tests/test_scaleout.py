"""Scale-out of the shared training loop: 2 gloo processes = 1 process, bf16 autocast on CPU,
non-finite losses stop the run, and the paper presets (CALVIN, OXE)."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from test_policy import stage_cfg
from test_stage1 import _free_port
from test_task_balance import TaskSet
from unilact.config import TrainConfig, load_config
from unilact.train import loop
from unilact.train.loop import NonFiniteLoss
from unilact.train.stage3 import finetune

STEPS, LR = 4, 1e-3  # stage_cfg's lr
DDP_ATOL = 1e-5  # max |w_1proc - w_2proc| of every weight that receives a gradient, after STEPS steps
KEY_BIAS_ATOL = STEPS * LR  # attention key biases: see the docstring below


@pytest.fixture(scope="module")
def bundle(data_and_lam, text_dir):
    """(dataset, LAM run, tiny text model): test_policy's 4 episodes of 18 frames (2 demos) and 3-step LAM."""
    return (*data_and_lam, text_dir)


def deterministic_cfg(text_dir, steps: int = STEPS, chunk: int = 5, **policy):
    """Stage-3 config with no per-rank randomness: dropout 0, no augmentation (stage_cfg), and
    latent blocking off (p = 0: `torch.rand(b) < 0` is never true, whatever the batch split)."""
    cfg = stage_cfg(text_dir, steps=steps, latent_mask_prob=0.0, **policy)
    cfg.data.action_chunk = chunk
    return cfg


def weight_diffs(a: dict, b: dict) -> tuple[float, float]:
    """(max |a - b| over every tensor except attention key biases and the arm head's bias,
    max |a - b| over those)."""
    rest, keys = 0.0, 0.0
    for name, x in a.items():
        d = (x - b[name]).abs()
        if name == "arm_head.bias":
            keys = max(keys, d.max().item())
            continue
        if name.endswith("attn.qkv.bias"):  # laid out [q | k | v]
            w = len(d) // 3
            keys = max(keys, d[w : 2 * w].max().item())
            d = torch.cat([d[:w], d[2 * w :]])
        rest = max(rest, d.max().item())
    return rest, keys


@pytest.mark.parametrize("chunk", [1, 5])
def test_two_gloo_processes_match_one_process(bundle, tmp_path, chunk):
    """Stage 3 fine-tuned for STEPS steps at global batch 8: once in this process (WORLD_SIZE
    unset), once as 2 gloo processes of 4 samples each; the saved weights agree within DDP_ATOL.

    Both runs see the same samples per step (the loop draws the global batch from the seed and
    gives rank r the entries r::2), start from the same weights, and DDP averages per-rank mean
    losses of equally many samples, which is the 1-process mean. They differ only in float
    rounding: one process sums the 8 per-sample gradient terms in one order, DDP sums 4 per rank
    and then adds the two ranks' buckets in the all-reduce; fp32 addition is not associative, so
    gradients differ by ~1e-7 relative and the weights by ~1.5e-8 after 4 AdamW steps (measured).

    Attention key biases are the exception: softmax is shift-invariant, so their gradient is 0 in
    exact arithmetic and pure rounding noise (~1e-10) in fp32, which AdamW's g / (sqrt(v) + eps)
    turns into steps of up to ~lr whose sign depends on the summation order (measured ~1e-6). They
    are checked only against that bound. So is the arm head's bias: the L1 loss gives it a sum of
    +-1 / (B k n_arm) terms, exactly 0 in one process when the signs of a dimension balance, and
    rounding noise when DDP sums them in another order (measured at chunk 1 once the last H frames
    of every demo joined the batches: a 0.0 gradient in one process, the bias then 6e-5 apart). The
    steps after it see that bias, so the other weights then drift apart too (2.7e-6 measured; 8e-7
    at chunk 5 without such a zero): DDP_ATOL is 1e-5, still far below the 3e-4 of a real
    mismatch such as the per-rank denominator below.

    chunk 5: windows near an episode's end have padded actions. stage3.action_loss averages over
    every action slot (padding counts as zero), a fixed denominator, so unequal numbers of padded
    actions per rank still average to the 1-process loss (normalising by each rank's own count of
    valid actions drifted by ~3e-4, measured before the fix).
    """
    import torch.multiprocessing as mp

    dataset, lam, text_dir = bundle
    cfg = deterministic_cfg(text_dir, chunk=chunk)
    one = finetune(dataset, tmp_path / "one", cfg, lam_run=lam, progress=False)
    two = tmp_path / "two"
    mp.spawn(
        _ddp_finetune,
        args=(2, _free_port(), str(dataset), str(lam), str(text_dir), str(two), chunk),
        nprocs=2,
        join=True,
    )
    a, b = load_file(str(one / "model.safetensors")), load_file(str(two / "model.safetensors"))
    assert a.keys() == b.keys()
    rest, keys = weight_diffs(a, b)
    print(f"chunk {chunk}: max |w_1proc - w_2proc| = {rest:.3g} (key biases {keys:.3g})")
    assert rest < DDP_ATOL, f"2-process weights differ from 1-process by {rest:.3g} (tolerance {DDP_ATOL})"
    assert keys < KEY_BIAS_ATOL, f"key biases differ by {keys:.3g} (bound {KEY_BIAS_ATOL})"


def _ddp_finetune(rank, world, port, dataset, lam, text_dir, out, chunk):
    import os

    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world), RANK=str(rank), LOCAL_RANK=str(rank)
    )
    torch.set_num_threads(1)
    finetune(dataset, Path(out), deterministic_cfg(text_dir, chunk=chunk), lam_run=lam, progress=False)
    torch.distributed.barrier()
    torch.distributed.destroy_process_group()


def test_bf16_autocast_on_cpu_trains_with_finite_losses(bundle, tmp_path, monkeypatch):
    """finetune.precision=bf16 on CPU: the matmuls really run in bf16 (the action head's output
    is bf16 inside the loss) and 3 steps give finite losses."""
    from unilact.train import stage3

    dataset, lam, text_dir = bundle
    original, dtypes = stage3.action_loss, []

    def spy(model, out, batch):
        dtypes.append(out["arm"].dtype)
        return original(model, out, batch)

    monkeypatch.setattr(stage3, "action_loss", spy)
    cfg = deterministic_cfg(text_dir, steps=3)
    cfg.finetune.precision = "bf16"
    run = finetune(dataset, tmp_path / "bf16", cfg, lam_run=lam, progress=False)
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    losses = [x["train/loss"] for x in lines if "train/loss" in x]
    assert len(losses) == 3 and all(np.isfinite(losses)), losses
    assert dtypes[:3] == [torch.bfloat16] * 3


@pytest.mark.parametrize(
    ("precision", "kernels", "warns"), [("bf16", False, True), ("bf16", True, False), ("fp32", False, False)]
)
def test_bf16_on_a_cpu_that_emulates_it_warns_naming_the_key(tmp_path, monkeypatch, caplog, precision, kernels, warns):
    """On an AVX2-only CPU bf16 autocast ran 10x slower than fp32 (docs/policy.md): the loop says so, once."""
    monkeypatch.setattr(loop, "cpu_has_bf16_kernels", lambda: kernels)

    def step_loss(model, batch, step):
        loss = model(batch["x"]).float().pow(2).mean()
        return loss, {"loss": loss.item()}

    cfg = TrainConfig(steps=3, batch_size=4, warmup_steps=1, eval_every=100, ckpt_every=100, precision=precision)
    with caplog.at_level("WARNING", logger="unilact.train.loop"):
        loop.train(torch.nn.Linear(2, 1), TaskSet(), cfg, tmp_path, step_loss, progress=False)
    warned = [r.getMessage() for r in caplog.records if "without bf16 kernels" in r.getMessage()]
    assert len(warned) == int(warns), warned
    if warns:
        assert "precision=fp32" in warned[0] and torch.backends.cpu.get_cpu_capability() in warned[0]


def test_nan_loss_stops_the_run_naming_the_step(bundle, tmp_path, monkeypatch):
    from unilact.train import stage3

    dataset, lam, text_dir = bundle
    original, calls = stage3.action_loss, []

    def nan_at_third_step(model, out, batch):
        loss, logs = original(model, out, batch)
        calls.append(1)
        return (loss * float("nan") if len(calls) == 3 else loss), logs

    monkeypatch.setattr(stage3, "action_loss", nan_at_third_step)
    with pytest.raises(NonFiniteLoss, match=r"loss is nan at step 2, micro-batch 0"):
        finetune(dataset, tmp_path / "nan", deterministic_cfg(text_dir), lam_run=lam, progress=False)


# ---------------------------------------------------------------- the paper presets


def test_paper_presets_load_and_set_the_official_hyper_parameters(bundle):
    from test_policy import tiny_policy_cfg
    from unilact.models.policy import UniLACT
    from unilact.train.stage3 import split_actions

    paper, calvin, oxe = (load_config(p) for p in ("paper", "paper_calvin", "paper_oxe"))
    for cfg in (calvin, oxe):  # inherited from paper: the sizes
        assert (cfg.lam.encoder, cfg.policy.text_encoder, cfg.policy.depth, cfg.lam.fdm_depth) == ("mae", "t5", 12, 12)
        assert cfg.lam.mae_dir is cfg.policy.mae_dir is cfg.policy.text_dir is None  # what a user fills in
        # peers.md: pretrain batch 512 / lr 1e-4 / wd 1e-4, action MLP 384 wide, min-max depth
        assert (cfg.pretrain.batch_size, cfg.pretrain.lr, cfg.pretrain.weight_decay) == (512, 1e-4, 1e-4)
        assert cfg.policy.mlp_hidden == 384 != paper.policy.mlp_hidden
        assert cfg.data.depth_norm == "minmax" and cfg.data.action_chunk == 5
    assert paper.pretrain.batch_size == 256
    assert (calvin.data.rgb_key, calvin.data.depth_key) == ("rgb_static", "depth_static")
    assert calvin.data.offset_frames(30.0) == 5 and calvin.policy.latent_mask_prob == 0.5
    assert oxe.data.frame_offset_s is not None and paper.data.frame_offset_s is None
    assert [oxe.data.offset_frames(f) for f in (30.0, 10.0, 3.0)] == [5, 2, 1]  # H in seconds across OXE rates

    # CALVIN actions (dpos 3, drot 3, gripper +-1 last): gripper_dim = -1 is all the config needs
    _, _, text_dir = bundle
    model = UniLACT(tiny_policy_cfg(text_dir, gripper_dim=calvin.policy.gripper_dim), None, 7, 5, [])
    assert model.gripper_dim == 6 and model.arm_head.out_features == 6
    actions = torch.cat([torch.rand(2, 5, 6), torch.tensor([1.0, -1.0]).repeat(5, 1).T[..., None]], -1)
    arm, grip = split_actions(model, actions)
    assert arm.shape == (2, 5, 6) and torch.equal(grip, torch.tensor([[1.0] * 5, [0.0] * 5]))
