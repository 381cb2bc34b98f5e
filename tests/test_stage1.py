"""Stage 1 (UniLARN): modes, learning, checkpoints, resume, DDP over gloo, labelling."""

import json
import os
import socket

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from test_lerobot import make_episode, write_dataset
from unilact.config import Config, DataConfig, LAMConfig, TrainConfig
from unilact.errors import ConfigError
from unilact.models.unilarn import UniLARN
from unilact.train.stage1 import label_dataset, load_lam, train_lam

TINY = dict(
    image_size=32,
    patch=8,
    fdm_patch=8,
    width=32,
    enc_width=32,
    fdm_width=32,
    heads=2,
    enc_heads=2,
    fdm_heads=2,
    idm_depth=1,
    enc_depth=1,
    fdm_depth=1,
    queries=4,
    codebook_size=16,
    unified_codebook_size=16,
)


def tiny_cfg(mode="unilarn", steps=6, holdout=0.34, **train) -> Config:
    return Config(
        data=DataConfig(resolution=32, frame_offset=2, augment_shift=2, holdout=holdout),
        lam=LAMConfig(mode=mode, **TINY),
        lam_train=TrainConfig(
            steps=steps, batch_size=8, warmup_steps=2, eval_every=3, ckpt_every=3, log_every=1, **train
        ),
    )


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    rng = np.random.default_rng(0)
    eps = [make_episode(rng, t=18, index=i, role=("demo", "video")[i % 2]) for i in range(4)]
    return write_dataset(tmp_path_factory.mktemp("s1") / "ds", eps)


@pytest.mark.parametrize(
    "mode, codes",
    [
        ("unilarn", {"rgb", "depth", "unified"}),
        ("unified", {"unified"}),
        ("rgb", {"rgb"}),
        ("depth", {"depth"}),
        ("rgb+depth", {"rgb", "depth"}),
    ],
)
def test_modes_produce_their_codes(mode, codes):
    torch.manual_seed(0)
    model = UniLARN(LAMConfig(mode=mode, **TINY))
    o_t = {"rgb": torch.rand(3, 3, 32, 32), "depth": torch.rand(3, 1, 32, 32)}
    out = model(o_t, {k: v.flip(0) for k, v in o_t.items()})
    assert set(out["codes"]) == codes == set(model.code_names)
    assert all(c.shape == (3, 4) and c.max() < 16 for c in out["codes"].values())
    assert set(out["recon"]) == set(model.modalities)


@pytest.mark.parametrize("mode", ["unilarn", "unified", "rgb", "depth", "rgb+depth"])
def test_reconstruction_reaches_every_idm_through_the_latents(mode):
    """The reconstruction loss alone (no VQ / commitment term) gives every IDM a gradient, which can
    only come through the latents the FDMs are conditioned on. At init the FDMs' zero heads pass no
    gradient back at all, so the heads are first given weights, as the first optimiser step would."""
    torch.manual_seed(0)
    model = UniLARN(LAMConfig(mode=mode, **TINY)).train()
    for fdm in model.fdm.values():
        torch.nn.init.normal_(fdm.head.weight, std=0.02)
    o_t = {"rgb": torch.rand(4, 3, 32, 32), "depth": torch.rand(4, 1, 32, 32)}
    out = model(o_t, {k: v.roll(3, dims=-1) for k, v in o_t.items()})
    sum(out["mse"].values()).backward()
    for m in model.modalities:
        grad = sum(p.grad.abs().sum().item() for p in model.idm[m].parameters() if p.grad is not None)
        assert grad > 0, f"no reconstruction gradient reaches the {m} IDM"


def test_shared_codebook_is_one_module_for_both_modalities():
    model = UniLARN(LAMConfig(mode="unilarn", **TINY))
    books = [m for m in model.modules() if type(m).__name__ == "VectorQuantize"]
    assert len(books) == 2  # shared C^s + unified C^u; no per-modality codebooks
    assert UniLARN(LAMConfig(mode="rgb+depth", **TINY)).codebooks["rgb"] is not None


def test_untrained_decoder_copies_o_t_and_training_beats_copy():
    torch.manual_seed(0)
    model = UniLARN(LAMConfig(mode="rgb", **TINY))
    x = torch.rand(8, 3, 32, 32)
    y = x.roll(shifts=3, dims=-1)  # a consistent "motion"
    out = model({"rgb": x}, {"rgb": y})
    torch.testing.assert_close(out["recon"]["rgb"], x)
    copy = torch.nn.functional.mse_loss(x, y).item()
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    for _ in range(60):
        loss = model({"rgb": x}, {"rgb": y})["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert model({"rgb": x}, {"rgb": y})["mse"]["rgb"].item() < 0.6 * copy


def test_train_save_load_and_report(dataset, tmp_path):
    run = train_lam(dataset, tmp_path / "run", tiny_cfg(steps=6), progress=False)
    meta = json.loads((run / "config.json").read_text())
    assert meta["type"] == "unilarn" and meta["frame_offset"] == 2 and meta["step"] == 6
    model, _ = load_lam(run)
    reloaded = load_file(str(run / "model.safetensors"))
    assert all(torch.equal(model.state_dict()[k], v) for k, v in reloaded.items())
    report = (run / "lam_report.md").read_text()
    assert "copy o_t" in report and "another pair's latents" in report and "R² shuffled" in report
    quality = json.loads((run / "lam_quality.json").read_text())
    assert set(quality["mse_other_latent"]) == {"rgb", "depth"}
    assert set(quality["usage"]) == {"rgb", "depth", "unified", "shared"}
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if "train/loss" in r] == list(range(1, 7))
    assert any("eval/active_unified" in r for r in rows)
    assert (run / "tb").is_dir() and (run / "lam_recon.png").is_file()


def test_resume_reproduces_an_uninterrupted_run(dataset, tmp_path):
    full = train_lam(dataset, tmp_path / "full", tiny_cfg(steps=6), progress=False)
    part = tmp_path / "part"
    train_lam(dataset, part, tiny_cfg(steps=6), progress=False, stop_after=3)  # "killed" after step 3
    assert json.loads((part / "config.json").read_text())["step"] == 3
    train_lam(dataset, part, tiny_cfg(steps=6), progress=False)
    a, b = load_file(str(full / "model.safetensors")), load_file(str(part / "model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:  # weights and VQ state (codebooks, EMA usage counts) are the same
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    la = [json.loads(x)["train/loss"] for x in (full / "metrics.jsonl").read_text().splitlines() if "train/loss" in x]
    lb = [json.loads(x)["train/loss"] for x in (part / "metrics.jsonl").read_text().splitlines() if "train/loss" in x]
    assert la == lb


KILL_MID_CHECKPOINT = """
import os, signal, sys
import torch
real, calls = torch.save, []
def save(obj, f, *args, **kwargs):  # the second checkpoint: half a file on disk, then SIGKILL
    calls.append(f)
    if len(calls) == 2:
        with open(f, "wb") as out:
            out.write(b"partial")
        os.kill(os.getpid(), signal.SIGKILL)
    return real(obj, f, *args, **kwargs)
torch.save = save
from unilact.cli import main
main(["train-lam", "--dataset", sys.argv[1], "--out", sys.argv[2], "--preset", sys.argv[3], "--quiet"])
"""


def test_a_kill_mid_checkpoint_leaves_no_partial_file_once_resumed(dataset, tmp_path):
    """SIGKILL while the step-6 checkpoint is being written leaves `last.pt.tmp-<pid>` beside the
    step-3 one (the step-6 LAM files are written before it); the resumed run deletes it before
    writing, and finishes from step 3."""
    import subprocess
    import sys

    from unilact.config import dump_yaml

    run, preset = tmp_path / "run", tmp_path / "tiny.yaml"
    preset.write_text(dump_yaml(tiny_cfg(steps=6)))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    killed = subprocess.run(
        [sys.executable, "-c", KILL_MID_CHECKPOINT, str(dataset), str(run), str(preset)],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert killed.returncode == -9, killed.stderr[-2000:]
    left = list((run / "checkpoints").glob("last.pt.tmp-*"))
    assert len(left) == 1 and left[0].read_bytes() == b"partial"
    assert json.loads((run / "config.json").read_text())["step"] == 6  # ahead of the checkpoint, never behind
    train_lam(dataset, run, tiny_cfg(steps=6), progress=False)
    assert json.loads((run / "config.json").read_text())["step"] == 6
    assert not list(run.rglob("*.tmp-*"))


def test_run_dir_guard(dataset, tmp_path):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "x.txt").write_text("keep")
    with pytest.raises(ConfigError, match="not a unilact run directory"):
        train_lam(dataset, foreign, tiny_cfg(), progress=False)
    run = train_lam(dataset, tmp_path / "r", tiny_cfg(steps=3), progress=False)
    with pytest.raises(ConfigError, match="different lam settings"):
        train_lam(dataset, run, tiny_cfg(mode="rgb", steps=3), progress=False)


def test_label_writes_codes_for_every_pair(dataset, tmp_path):
    run = train_lam(dataset, tmp_path / "run", tiny_cfg(steps=3), progress=False)
    cache = label_dataset(run, dataset, batch_size=16, progress=False, label_set="lam")
    assert cache.label_names() == ["lam/z_depth", "lam/z_rgb", "lam/z_unified"]
    assert cache.label_set("lam")["codes"] == ["z_rgb", "z_depth", "z_unified"]
    z = np.asarray(cache.labels("lam/z_unified"))
    for e in cache.episodes:
        seg = z[e["start"] : e["start"] + e["length"]]
        assert (seg[:-2] >= 0).all() and (seg[:-2] < 16).all()  # every t with t + H inside
        assert (seg[-2:] == -1).all()  # the last H frames have no pair
    model, _ = load_lam(run)
    from unilact.data.windows import PairWindows
    from unilact.models.unilarn import pair_inputs
    from unilact.train.loop import collate

    pairs = PairWindows(cache, 2)
    codes = model.encode(*pair_inputs(collate([pairs[5]]), model.modalities))
    assert codes["unified"][0].tolist() == z[pairs.index[5]].tolist()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_two_cpu_processes(dataset, tmp_path):
    """Stage 1 as 2 gloo processes: it runs, and every rank holds the same codebook state."""
    import torch.multiprocessing as mp

    out = tmp_path / "ddp"
    mp.spawn(_ddp_check, args=(2, _free_port(), str(dataset), str(out)), nprocs=2, join=True)
    assert (out / "model.safetensors").is_file()
    for name in ("shared_codebook", "unified_codebook"):
        a = torch.load(out / f"{name}.rank0.pt")
        b = torch.load(out / f"{name}.rank1.pt")
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=f"{name}.{k} differs across ranks")


def _ddp_check(rank, world, port, dataset, out):
    from pathlib import Path

    from unilact.train import stage1

    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world), RANK=str(rank), LOCAL_RANK=str(rank)
    )
    torch.set_num_threads(1)
    captured = {}
    original = stage1.train

    def capture(model, *args, **kwargs):
        captured["model"] = original(model, *args, **kwargs)
        return captured["model"]

    stage1.train = capture
    try:
        stage1.train_lam(Path(dataset), Path(out), tiny_cfg(steps=4), progress=False)
    finally:
        stage1.train = original
    model = captured["model"]
    for name in ("shared_codebook", "unified_codebook"):
        state = {k: v.clone() for k, v in getattr(model, name).state_dict().items()}
        torch.save(state, Path(out) / f"{name}.rank{rank}.pt")
    torch.distributed.barrier()
    torch.distributed.destroy_process_group()


def test_mae_encoder_is_frozen_shared_and_not_saved(tiny_mae, tmp_path):
    from unilact.train.stage1 import save_lam

    cfg = LAMConfig(mode="unilarn", encoder="mae", mae_dir=str(tiny_mae), **TINY)
    model = UniLARN(cfg)
    assert model.idm["rgb"].encoder is model.idm["depth"].encoder  # one frozen MAE for RGB and depth
    assert not any(p.requires_grad for p in model.idm["rgb"].encoder.parameters())
    o = {"rgb": torch.rand(2, 3, 32, 32), "depth": torch.rand(2, 1, 32, 32)}
    feats = model.idm["rgb"].encoder(o["rgb"])
    assert feats.shape == (2, 1 + 16, 32)  # CLS + 4x4 patches, in raster order (no shuffling)
    again = model.idm["rgb"].encoder(o["rgb"])
    torch.testing.assert_close(feats, again)
    model(o, o)["loss"].backward()
    saved = model.trainable_state_dict()
    assert not any(".encoder." in k for k in saved) and saved
    save_lam(model, tmp_path, {"frame_offset": 1})
    loaded, _ = load_lam(tmp_path)
    torch.testing.assert_close(loaded.idm["depth"].encoder(o["depth"]), model.idm["depth"].encoder(o["depth"]))


def test_mae_missing_dir_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="no config.json"):
        UniLARN(LAMConfig(encoder="mae", mae_dir=str(tmp_path), **TINY))
    with pytest.raises(ConfigError, match="needs lam.mae_dir"):
        UniLARN(LAMConfig(encoder="mae", **TINY))


def test_info_paper_preset(capsys):
    from unilact.cli import main

    assert main(["info", "--preset", "paper"]) == 0
    out = capsys.readouterr().out
    assert "stage 1 UniLARN (unilarn, encoder mae): 230.40 M trainable, 303.30 M frozen" in out


@pytest.mark.parametrize(
    "mode, weight", [("rgb", 0.003), ("rgb+depth", 0.003), ("depth", 0.0), ("unified", 0.0), ("unilarn", 0.0)]
)
def test_codebook_diversity_is_on_where_rgb_alone_feeds_a_codebook(mode, weight):
    from unilact.models.unilarn import diversity_weight

    assert diversity_weight(LAMConfig(mode=mode)) == weight
    assert diversity_weight(LAMConfig(mode=mode, vq_diversity=0.01)) == 0.01  # an explicit value wins
    books = [m for m in UniLARN(LAMConfig(mode=mode, **TINY)).modules() if type(m).__name__ == "VectorQuantize"]
    assert all(b.codebook_diversity_loss_weight == weight for b in books)


@pytest.mark.parametrize("estimator", ["ste", "rotation"])
def test_vq_estimator_is_the_configured_one(estimator):
    """`ste` passes the gradient of the quantised output to the IDM's output unchanged (the paper);
    `rotation` (the library's default) does not."""
    from unilact.models.unilarn import _vq

    torch.manual_seed(0)
    vq = _vq(LAMConfig(vq_estimator=estimator, commitment=0.0, vq_kmeans_init=False, **TINY), 16, False).train()
    z = torch.randn(4, 3, 32, requires_grad=True)
    g = torch.randn(4, 3, 32)
    q, _, _ = vq(z)
    (q * g).sum().backward()
    identity = torch.allclose(z.grad, g, atol=1e-6)
    assert identity == (estimator == "ste")
    assert vq.rotation_trick == (estimator == "rotation")


def test_vq_estimator_defaults_to_the_papers_straight_through():
    assert LAMConfig().vq_estimator == "ste"
    assert not any(
        m.rotation_trick for m in UniLARN(LAMConfig(**TINY)).modules() if type(m).__name__ == "VectorQuantize"
    )
    with pytest.raises(ConfigError, match="vq_estimator='gumbel'"):
        LAMConfig(vq_estimator="gumbel")


def test_ridge_probe_solves_wide_features_in_the_dual_with_the_same_weights():
    import numpy as np

    from unilact.eval.lam_quality import ridge_r2

    rng = np.random.default_rng(0)
    x, w = rng.normal(size=(60, 200)), rng.normal(size=(200, 3))
    y = x @ w + 0.1 * rng.normal(size=(60, 3))
    xt = rng.normal(size=(40, 200))
    yt = xt @ w
    r2 = ridge_r2(x, y, xt, yt)  # 200 features > 60 samples: the dual path
    mu, sd = x.mean(0), x.std(0) + 1e-6
    xs, ts = (x - mu) / sd, (xt - mu) / sd
    primal = np.linalg.solve(xs.T @ xs + 60 * np.eye(200) / 100, xs.T @ (y - y.mean(0)))
    pred = ts @ primal + y.mean(0)
    expect = np.mean(1 - ((yt - pred) ** 2).sum(0) / (((yt - yt.mean(0)) ** 2).sum(0) + 1e-12))
    assert abs(r2 - expect) < 1e-9 and r2 > 0.05


@pytest.mark.parametrize("with_actions", [[0], []])
def test_probe_samples_only_windows_with_actions_however_few(dataset, tmp_path, with_actions):
    """Fewer windows with actions than the probe would sample: it fits on those it has; none: no probe."""
    from unilact.data.cache import build_cache
    from unilact.data.windows import PairWindows
    from unilact.eval.lam_quality import probe

    cache = build_cache(dataset, tmp_path / "cache", DataConfig(resolution=32), progress=False)
    for i, e in enumerate(cache.episodes):  # as a dataset of mostly action-free video
        e["has_actions"] = i in with_actions
    torch.manual_seed(0)
    model = UniLARN(LAMConfig(mode="unilarn", **TINY)).eval()
    train, val = PairWindows(cache, 2, episodes=[0, 1, 2]), PairWindows(cache, 2, episodes=[0, 3])
    result = probe(model, train, val, max_train=40)
    if with_actions:
        assert set(result) == {"rgb", "depth", "unified"}
        assert all(np.isfinite(r["r2"]) for r in result.values())
    else:
        assert result == {}


def test_eval_samples_sets_how_many_pairs_the_evaluations_and_report_read(dataset, tmp_path, monkeypatch):
    """lam_train.eval_samples: the held-out pairs of every evaluation and of the report; the probe
    fits on at most 8x as many training windows (and scores half of those held out)."""
    import unilact.eval.lam_quality as lam_quality

    sizes, real_run = [], lam_quality._run

    def run(model, windows, indices, **kwargs):
        sizes.append(len(indices))
        return real_run(model, windows, indices, **kwargs)

    monkeypatch.setattr(lam_quality, "_run", run)
    run_dir = train_lam(dataset, tmp_path / "run", tiny_cfg(steps=3, eval_samples=2), progress=False)
    assert json.loads((run_dir / "lam_quality.json").read_text())["eval_pairs"] == 2
    assert sizes[:2] == [2, 2] and sizes[2] <= 16 and sizes[3] <= 8, sizes  # step 3, the report, the probe
    with pytest.raises(ConfigError, match="eval_samples=0"):
        TrainConfig(eval_samples=0)


def test_the_probe_runs_no_decoder(dataset, tmp_path, monkeypatch):
    """The latent probe needs the codes only: the 12-layer decoders (paper sizes) stay idle."""
    from unilact.data.cache import build_cache
    from unilact.data.windows import PairWindows
    from unilact.eval.lam_quality import probe
    from unilact.models.unilarn import FDM

    cache = build_cache(dataset, tmp_path / "cache", DataConfig(resolution=32), progress=False)
    torch.manual_seed(0)
    model = UniLARN(LAMConfig(mode="unilarn", **TINY)).eval()
    monkeypatch.setattr(FDM, "forward", lambda *a: pytest.fail("the probe ran a decoder"))
    result = probe(model, PairWindows(cache, 2, episodes=[0, 1, 2]), PairWindows(cache, 2, episodes=[0, 3]))
    assert set(result) == {"rgb", "depth", "unified"}


def test_held_out_episodes_shorter_than_h_leave_the_evaluation_on_training_pairs(tmp_path, monkeypatch):
    """A held-out set without one (o_t, o_t+H) pair (e.g. CALVIN's short play remnants) must not
    crash the evaluation at the end of training."""
    import unilact.train.stage1 as stage1

    rng = np.random.default_rng(0)
    eps = [make_episode(rng, t=t, index=i, role="video") for i, t in enumerate((18, 18, 2))]
    dataset = write_dataset(tmp_path / "ds", eps)
    monkeypatch.setattr(stage1, "split_episodes", lambda cache, *a, **k: ([0, 1], [2]))
    run = train_lam(dataset, tmp_path / "run", tiny_cfg(steps=2), progress=False)
    assert json.loads((run / "lam_quality.json").read_text())["eval_pairs"] > 0
