"""The stage-1 report's motion diagnostics: changed-pixel MSE, the decoder's sensitivity to its
codes, the used codes' spread, and the probe fit on seen tasks scored on video-only ones."""

import json

import numpy as np
import pytest
import torch

from test_stage1 import TINY, dataset, tiny_cfg  # noqa: F401  (dataset is a fixture)
from unilact.config import DataConfig, LAMConfig
from unilact.eval.lam_quality import _run, code_spread
from unilact.models.unilarn import UniLARN, changed_mask, recon_loss


@pytest.fixture(scope="module")
def windows(dataset, tmp_path_factory):  # noqa: F811
    from unilact.data.cache import build_cache
    from unilact.data.windows import PairWindows

    cache = build_cache(dataset, tmp_path_factory.mktemp("lq") / "cache", DataConfig(resolution=32), progress=False)
    return PairWindows(cache, 2, episodes=[0, 1, 2, 3])


def test_the_report_writes_every_motion_diagnostic(dataset, tmp_path):  # noqa: F811
    from unilact.train.stage1 import train_lam

    run = train_lam(dataset, tmp_path / "run", tiny_cfg(steps=3), progress=False)
    q = json.loads((run / "lam_quality.json").read_text())
    for key in ("mse_changed", "mse_changed_other_latent", "mse_changed_copy", "fdm_sensitivity"):
        assert set(q[key]) == {"rgb", "depth"}, key
    assert set(q["code_spread"]) == {"rgb", "depth", "unified", "shared"}
    assert all(0 <= v["spread"] and v["codes"] >= 1 for v in q["code_spread"].values())
    # the fixture's task-0 has demos only, task-1 video only: the seen-only fit scores both groups
    assert all({"r2", "r2_dims", "r2_shuffled", "r2_seen", "r2_video_only"} <= set(p) for p in q["probe"].values())
    report = (run / "lam_report.md").read_text()
    assert "changed (" in report and "Does the decoder read its codes?" in report and "R² video-only" in report
    assert str(tmp_path) not in report  # the dataset is named, not this machine's path


def test_a_decoder_that_ignores_its_codes_has_no_sensitivity_and_a_control_ratio_of_one(windows):
    torch.manual_seed(0)
    model = UniLARN(LAMConfig(mode="rgb", **TINY)).eval()
    for fdm in model.fdm.values():  # a decoder that predicts some change, from o_t only
        torch.nn.init.normal_(fdm.head.weight, std=0.05)
    idx = np.arange(len(windows))
    reads = _run(model, windows, idx)["fdm_sensitivity"]["rgb"]
    model.fdm["rgb"].latent_in.weight.data.zero_()
    model.fdm["rgb"].latent_in.bias.data.zero_()
    r = _run(model, windows, idx)
    ignores = r["fdm_sensitivity"]["rgb"]
    assert reads["between_codes"] > 1e-4 and reads["ratio"] > 1e-3
    assert ignores["between_codes"] == pytest.approx(0, abs=1e-7) and ignores["from_o_t"] > 1e-3
    assert r["mse_changed_other_latent"]["rgb"] == pytest.approx(r["mse_changed"]["rgb"], rel=1e-5)


def test_changed_pixel_mse_reads_only_the_pixels_that_move(windows):
    """An untrained decoder copies o_t: its error is all on the changed pixels, so their MSE is the
    copy error there and larger than the full-frame MSE by 1 / (changed fraction)."""
    model = UniLARN(LAMConfig(mode="rgb", **TINY)).eval()  # zero heads: the copy-o_t decoder
    r = _run(model, windows, np.arange(len(windows)))
    frac = r["changed_fraction"]["rgb"]
    assert 0 < frac < 1
    assert r["mse_changed"]["rgb"] == pytest.approx(r["mse_changed_copy"]["rgb"])
    # the few sub-threshold differences outside the mask are the only full-frame error not counted
    assert r["mse_changed"]["rgb"] * frac == pytest.approx(r["mse"]["rgb"], rel=0.05)


def test_code_spread_is_near_zero_when_every_code_is_one_vector(windows):
    torch.manual_seed(0)
    model = UniLARN(LAMConfig(mode="rgb", **TINY)).eval()
    codes = {"rgb": np.arange(16).reshape(4, 4)}
    embed = model.shared_codebook._codebook.embed
    embed.data.copy_(torch.randn_like(embed))
    assert code_spread(model, codes)["rgb"]["spread"] > 0.8
    embed.data.copy_(torch.ones_like(embed) + 1e-4 * torch.randn_like(embed))
    spread = code_spread(model, codes)["rgb"]
    assert spread["spread"] < 1e-3 and spread["mean_norm"] == pytest.approx(np.sqrt(32), rel=1e-3)


def test_recon_loss_weights_the_changed_pixels():
    torch.manual_seed(0)
    o_t = torch.zeros(2, 3, 8, 8)
    target = o_t.clone()
    target[:, :, :2, :2] = 0.5  # 4 of 64 pixels change
    pred = o_t + 0.01 * torch.randn_like(o_t)  # misses the change
    assert changed_mask(o_t, target).sum() == 8
    plain = torch.nn.functional.mse_loss(pred, target)
    assert recon_loss(pred, target, o_t, 0.0) == pytest.approx(float(plain), rel=1e-6)
    err = ((pred - target) ** 2).mean(dim=1)
    changed_only = float(err[:, :2, :2].mean())
    assert recon_loss(pred, target, o_t, 1e6) == pytest.approx(changed_only, rel=1e-3)
    assert plain < recon_loss(pred, target, o_t, 15.0) < changed_only


def test_lam_report_rewrites_the_same_figures_from_the_weights(dataset, tmp_path):  # noqa: F811
    from unilact.cli import main
    from unilact.train.stage1 import train_lam

    run = train_lam(dataset, tmp_path / "run", tiny_cfg(steps=3), progress=False)
    written = json.loads((run / "lam_quality.json").read_text())
    (run / "lam_quality.json").unlink()
    (run / "lam_report.md").unlink()
    assert main(["lam-report", "--lam", str(run), "--quiet"]) == 0
    assert json.loads((run / "lam_quality.json").read_text()) == written
    assert (run / "lam_report.md").is_file()


def test_fsq_needs_as_many_grid_points_as_codes():
    from unilact.errors import ConfigError

    with pytest.raises(ConfigError, match="unified_codebook_size"):
        LAMConfig(mode="unilarn", quantiser="fsq", fsq_levels=[4, 4], codebook_size=16, unified_codebook_size=32)
    with pytest.raises(ConfigError, match="quantiser"):
        LAMConfig(quantiser="lfq")
    LAMConfig(mode="rgb", quantiser="fsq", fsq_levels=[4, 4], codebook_size=16, unified_codebook_size=32)


def test_an_fsq_lam_trains_labels_and_resumes_its_codes(dataset, tmp_path):  # noqa: F811
    """FSQ's codes are grid points: distinct vectors for distinct indices, labels in range, and a
    reloaded LAM gives the codes it was trained to."""
    import dataclasses

    from unilact.train.stage1 import label_dataset, load_lam, train_lam

    cfg = tiny_cfg(steps=3)
    cfg.lam = dataclasses.replace(cfg.lam, quantiser="fsq", fsq_levels=[4, 4])
    run = train_lam(dataset, tmp_path / "run", cfg, progress=False)
    q = json.loads((run / "lam_quality.json").read_text())
    assert all(v["spread"] > 0.3 for v in q["code_spread"].values() if v["codes"] > 1)
    model, _ = load_lam(run)
    book = model.shared_codebook
    vecs = book.get_codes_from_indices(torch.arange(16)[None])[0]
    assert torch.pdist(vecs).min() > 1e-3  # 16 indices, 16 different vectors
    cache = label_dataset(run, dataset, progress=False, label_set="fsq")
    labels = np.load(cache.path / "labels" / "fsq" / "z_unified.npy")
    used = labels[labels >= 0]
    assert used.size and used.max() < 16 and used.min() >= 0


def test_the_latent_motion_tables_match_their_committed_runs():
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "experiments" / "latent-motion" / "table.py"
    done = subprocess.run([sys.executable, str(script), "--check"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
