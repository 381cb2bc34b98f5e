"""The frozen-encoder feature cache (stages 1-2 read a frozen MAE's outputs instead of running it)."""

import dataclasses
import json
import os

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from test_policy import stage_cfg
from test_stage1 import TINY, tiny_cfg
from unilact.config import LAMConfig
from unilact.data.cache import FrameCache, build_cache, default_cache_dir
from unilact.data.features import ensure_features, feature_set_name, frames_for_encoder, load_features
from unilact.data.windows import PairWindows, PolicyWindows
from unilact.errors import DatasetError
from unilact.models.encoders import MAEEncoder
from unilact.models.unilarn import UniLARN
from unilact.train.stage1 import train_lam
from unilact.train.stage2 import pretrain


def mae_lam_cfg(tiny_mae, feature_cache: bool, steps: int = 3):
    cfg = tiny_cfg(steps=steps)
    return dataclasses.replace(
        cfg,
        data=dataclasses.replace(cfg.data, augment_shift=0, feature_cache=feature_cache),
        lam=LAMConfig(mode="unilarn", encoder="mae", mae_dir=str(tiny_mae), **TINY),
    )


@pytest.fixture()
def cache(data_and_lam):
    dataset, _ = data_and_lam
    return build_cache(dataset, None, tiny_cfg().data, progress=False)


def test_features_are_the_encoders_output_stored_once(cache, tiny_mae, monkeypatch):
    encoder = MAEEncoder.load(tiny_mae)
    feats = ensure_features(cache, encoder, tiny_mae, ["rgb", "depth"], batch_size=7, progress=False)
    for m in ("rgb", "depth"):
        want = encoder(frames_for_encoder(cache, m, slice(0, len(cache)), 1.0)).numpy()
        assert feats[m].shape == (len(cache), 1 + 16, 32) and feats[m].dtype == np.float16
        np.testing.assert_allclose(feats[m], want, rtol=2e-3, atol=2e-3)  # float16 rounding only
    assert not np.allclose(feats["rgb"], feats["depth"], atol=1e-2)

    def boom(*a, **k):
        raise AssertionError("the encoder ran although its features are cached")

    monkeypatch.setattr(MAEEncoder, "forward", boom)
    again = ensure_features(cache, encoder, tiny_mae, ["rgb"], progress=False)
    np.testing.assert_array_equal(again["rgb"], feats["rgb"])


def test_changed_or_incomplete_features_are_recomputed(cache, tiny_mae, tmp_path):
    import shutil

    mae = tmp_path / "mae"
    shutil.copytree(tiny_mae, mae)
    encoder = MAEEncoder.load(mae)
    ensure_features(cache, encoder, mae, ["rgb"], progress=False)
    assert load_features(cache, mae, ["rgb"]) is not None
    assert load_features(cache, mae, ["rgb", "depth"]) is None  # depth never computed
    weights = next(mae.glob("*.safetensors"))
    st = weights.stat()
    os.utime(weights, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # a new checkpoint in the same place
    assert load_features(cache, mae, ["rgb"]) is None
    root = cache.path / "features" / feature_set_name(mae)
    ensure_features(cache, encoder, mae, ["rgb"], progress=False)
    (root / "set.json").unlink()  # interrupted: never looks complete
    assert load_features(cache, mae, ["rgb"]) is None


def test_windows_carry_feature_rows_and_refuse_shifted_frames(cache, tiny_mae):
    encoder = MAEEncoder.load(tiny_mae)
    feats = ensure_features(cache, encoder, tiny_mae, ["rgb", "depth"], progress=False)
    pairs = PairWindows(cache, 2, features=feats)
    item = pairs[3]
    g = int(pairs.index[3])
    np.testing.assert_array_equal(item["feat_depth"].numpy(), feats["depth"][[g, g + 2]])
    policy = PolicyWindows(cache, 5, features={"rgb": feats["rgb"]})
    np.testing.assert_array_equal(policy[4]["feat_rgb"].numpy(), feats["rgb"][int(policy.index[4])])
    with pytest.raises(DatasetError, match="unshifted"):
        PairWindows(cache, 2, shift=2, features=feats)


def test_lam_outputs_from_cached_features_equal_running_the_encoder(cache, tiny_mae):
    from unilact.models.unilarn import pair_inputs
    from unilact.train.loop import collate
    from unilact.train.stage1 import pair_features

    torch.manual_seed(0)
    model = UniLARN(LAMConfig(mode="unilarn", encoder="mae", mae_dir=str(tiny_mae), **TINY)).eval()
    for fdm in model.fdm.values():  # a decoder that uses its latents (a fresh one copies o_t)
        torch.nn.init.normal_(fdm.head.weight, std=0.05)
    feats = ensure_features(cache, model.idm["rgb"].encoder, tiny_mae, ["rgb", "depth"], progress=False)
    batch = collate([PairWindows(cache, 2, features=feats)[i] for i in range(8)])
    o_t, o_h = pair_inputs(batch, model.modalities)
    with torch.no_grad():
        cached, encoder = model(o_t, o_h, pair_features(batch)), model(o_t, o_h)
        for m in model.modalities:
            torch.testing.assert_close(cached["recon"][m], encoder["recon"][m], rtol=1e-3, atol=1e-4)
        assert {k: v.tolist() for k, v in cached["codes"].items()} == {
            k: v.tolist() for k, v in encoder["codes"].items()
        }
        # the IDM's continuous latents agree too, and other frames' rows would give other latents
        feats_rgb = pair_features(batch)["rgb"]
        z = model.idm["rgb"](o_t["rgb"], o_h["rgb"])
        torch.testing.assert_close(model.idm["rgb"](o_t["rgb"], o_h["rgb"], feats_rgb), z, rtol=1e-3, atol=1e-4)
        z_other = model.idm["rgb"](o_t["rgb"], o_h["rgb"], feats_rgb.roll(1, dims=0))
        assert (z_other - z).abs().max() > 100 * (model.idm["rgb"](o_t["rgb"], o_h["rgb"], feats_rgb) - z).abs().max()


def test_stage1_training_steps_never_run_the_frozen_encoder(data_and_lam, tiny_mae, tmp_path, monkeypatch):
    import unilact.train.stage1 as stage1

    dataset, _ = data_and_lam
    in_step, real_step, real_forward = [False], stage1.lam_step_loss, MAEEncoder.forward

    def step(*a, **k):
        in_step[0] = True
        try:
            return real_step(*a, **k)
        finally:
            in_step[0] = False

    def forward(self, x):
        assert not in_step[0], "a training step ran the frozen encoder"
        return real_forward(self, x)

    monkeypatch.setattr(stage1, "lam_step_loss", step)
    monkeypatch.setattr(MAEEncoder, "forward", forward)
    train_lam(dataset, tmp_path / "cached", mae_lam_cfg(tiny_mae, True, steps=2), progress=False)
    monkeypatch.setattr(MAEEncoder, "forward", lambda self, x: pytest.fail("encoder ran"))  # and without the cache
    with pytest.raises(pytest.fail.Exception):
        train_lam(dataset, tmp_path / "encoder", mae_lam_cfg(tiny_mae, False, steps=1), progress=False)


def weight_gap(a: dict, b: dict) -> tuple[float, float]:
    """(largest, median) over tensors of the max abs difference; codebook EMA statistics are left
    out (one code assignment flipped by rounding moves them by whole counts)."""
    assert a.keys() == b.keys()
    gaps = [(a[k].float() - b[k].float()).abs().max().item() for k in a if "_codebook." not in k]
    return max(gaps), float(np.median(gaps))


def test_stage1_with_the_feature_cache_trains_like_the_encoder(data_and_lam, tiny_mae, tmp_path):
    """Same seed, no augmentation: after 3 AdamW steps the weights agree up to float16 feature
    rounding (median gap ~3e-6, where one step moves a weight by up to lr = 3e-4), and the cache
    holds the feature set afterwards."""
    dataset, _ = data_and_lam
    a = train_lam(dataset, tmp_path / "cached", mae_lam_cfg(tiny_mae, True), progress=False)
    assert load_features(FrameCache(default_cache_dir(dataset)), tiny_mae, ["rgb", "depth"]) is not None
    b = train_lam(dataset, tmp_path / "encoder", mae_lam_cfg(tiny_mae, False), progress=False)
    worst, median = weight_gap(load_file(str(a / "model.safetensors")), load_file(str(b / "model.safetensors")))
    assert worst < 1e-3 and median < 2e-5, (worst, median)


def test_stage2_with_the_feature_cache_trains_like_the_encoder(data_and_lam, text_dir, tiny_mae, tmp_path):
    dataset, lam = data_and_lam
    runs = {}
    for cached in (True, False):
        cfg = stage_cfg(text_dir, steps=3, encoder="mae", mae_dir=str(tiny_mae), visual_pool=0)
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, feature_cache=cached))
        runs[cached] = load_file(
            str(pretrain(lam, dataset, tmp_path / f"pre-{cached}", cfg, progress=False) / "model.safetensors")
        )
    assert not any(".image." in k or k.startswith("image.") for k in runs[True])  # frozen encoder not saved
    worst, median = weight_gap(runs[True], runs[False])
    assert worst < 1e-3 and median < 2e-5, (worst, median)


def test_pair_features_under_bf16_autocast():
    # float16 rows under bf16 autocast (what train-lam does with precision=bf16 and the cache on):
    # torch.cat there raised "Unexpected floating ScalarType in at::autocast::prioritize".
    from unilact.train.stage1 import pair_features

    f = torch.randn(3, 2, 5, 4).half()  # (B, 2, L, F) as the windows collate them
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = pair_features({"feat_rgb": f, "rgb": torch.zeros(3)})["rgb"]
    assert got.dtype == torch.float16 and torch.equal(got, torch.cat([f[:, 0], f[:, 1]]))  # [o_t; o_{t+H}]


def test_stage1_latent_report_reads_cached_features(data_and_lam, tiny_mae, tmp_path, monkeypatch):
    """With the feature cache on, neither the evaluations during training nor the end-of-run
    report (held-out metrics, probe, reconstruction grid) run the frozen encoder again."""
    import unilact.eval.lam_quality as lam_quality
    import unilact.train.stage1 as stage1

    dataset, _ = data_and_lam
    in_report, calls, real_forward = [False], [], MAEEncoder.forward

    def reporting(fn):
        def wrapped(*a, **k):
            in_report[0] = True
            try:
                return fn(*a, **k)
            finally:
                in_report[0] = False

        return wrapped

    def forward(self, x):
        calls.append(in_report[0])
        return real_forward(self, x)

    for module in (lam_quality, stage1):  # wherever stage 1 looks them up
        for name in ("latent_metrics", "write_lam_report"):
            if hasattr(module, name):
                monkeypatch.setattr(module, name, reporting(getattr(module, name)))
    monkeypatch.setattr(MAEEncoder, "forward", forward)
    run = train_lam(dataset, tmp_path / "lam", mae_lam_cfg(tiny_mae, True, steps=3), progress=False)
    assert (run / "lam_report.md").is_file()
    assert not any(calls), f"{sum(calls)} encoder calls inside the report ({len(calls)} in all)"


def test_labelling_reads_cached_features_and_gives_the_encoders_labels(data_and_lam, tiny_mae, tmp_path, monkeypatch):
    """`label_dataset` with the cache holding the LAM's encoder features never runs the encoder,
    and its labels are the ones running the encoder gives (up to float16 rounding of the rows)."""
    from unilact.config import DataConfig
    from unilact.train.stage1 import label_dataset

    dataset, _ = data_and_lam
    lam = train_lam(dataset, tmp_path / "lam", mae_lam_cfg(tiny_mae, True, steps=2), progress=False)
    data = DataConfig(**json.loads((lam / "config.json").read_text())["data"])
    encoded = label_dataset(
        lam, dataset, progress=False, label_set="encoder", data=dataclasses.replace(data, feature_cache=False)
    )
    monkeypatch.setattr(MAEEncoder, "forward", lambda self, x: pytest.fail("labelling ran the frozen encoder"))
    cached = label_dataset(lam, dataset, progress=False, label_set="cached")
    for code in ("rgb", "depth", "unified"):
        a, b = encoded.labels(f"encoder/z_{code}"), cached.labels(f"cached/z_{code}")
        assert (a >= 0).any() and ((a == b) | (a < 0)).mean() > 0.95, code


def test_stage2_evaluations_read_cached_features(data_and_lam, text_dir, tiny_mae, tmp_path, monkeypatch):
    """Stage 2's held-out latent accuracy reads the cached rows as its training steps do."""
    import unilact.train.stage2 as stage2

    dataset, lam = data_and_lam
    in_eval, calls, real_eval, real_forward = [False], [], stage2.latent_accuracy, MAEEncoder.forward

    def evaluate(*a, **k):
        in_eval[0] = True
        try:
            return real_eval(*a, **k)
        finally:
            in_eval[0] = False

    def forward(self, x):
        calls.append(in_eval[0])
        return real_forward(self, x)

    monkeypatch.setattr(stage2, "latent_accuracy", evaluate)
    monkeypatch.setattr(MAEEncoder, "forward", forward)
    cfg = stage_cfg(text_dir, steps=2, encoder="mae", mae_dir=str(tiny_mae), visual_pool=0)
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, feature_cache=True))
    run = pretrain(lam, dataset, tmp_path / "pre", cfg, progress=False)
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert any(k.startswith("eval/acc_") for r in rows for k in r)
    assert not any(calls), f"{sum(calls)} encoder calls inside the held-out evaluation ({len(calls)} in all)"
