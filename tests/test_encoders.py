"""The policy's conv front end: spatial softmax coordinates, keypoint tokens, and the GPT over them."""

import pytest
import torch

from test_policy import SPEC, inputs, tiny_model
from unilact.config import PolicyConfig
from unilact.errors import ConfigError
from unilact.models.encoders import ConvKeypoints, SpatialSoftmax


def test_spatial_softmax_returns_the_peak_position():
    maps = torch.full((1, 2, 9, 9), -1e4)
    maps[0, 0, 2, 6] = 0.0  # row 2 (y), column 6 (x)
    maps[0, 1, 8, 0] = 0.0
    xy = SpatialSoftmax()(maps)
    grid = torch.linspace(-1, 1, 9)
    torch.testing.assert_close(xy[0, 0], torch.stack([grid[6], grid[2]]))
    torch.testing.assert_close(xy[0, 1], torch.stack([grid[0], grid[8]]))


def test_keypoint_tokens_follow_a_small_object():
    torch.manual_seed(0)
    enc = ConvKeypoints(32, [8, 8], keypoints=4, width=16).eval()
    frames = torch.zeros(2, 3, 32, 32)
    frames[0, :, 4:6, 4:6] = 1.0  # a 2x2 px dot, top left
    frames[1, :, 24:26, 20:22] = 1.0  # the same dot elsewhere
    with torch.no_grad():
        tokens, xy = enc(frames, with_xy=True)
    assert tokens.shape == (2, 5, 16)  # 4 keypoints + 1 pooled token
    assert (xy[0] - xy[1]).abs().max() > 0.05  # a 2-pixel object moves the keypoints
    assert not torch.allclose(tokens[0, :4], tokens[1, :4])


def test_policy_with_conv_front_end_decodes_and_trains(text_dir):
    model = tiny_model(text_dir, encoder="conv", conv_channels=[8, 8], keypoints=4)
    rgb, texts, codes = inputs()
    assert model.n_visual == 5
    cached, full = model.generate(rgb, texts, use_cache=True), model.generate(rgb, texts, use_cache=False)
    assert torch.equal(cached["codes"], full["codes"])
    out = model.train()(rgb, texts, "u", codes, True)
    loss = out["arm"].abs().mean() + out["logits"]["u"].logsumexp(-1).mean()
    loss.backward()
    assert model.image.kp_proj.grad.abs().sum() > 0 and model.image.stem[0].weight.grad.abs().sum() > 0
    assert SPEC.queries == out["logits"]["u"].shape[1]


def test_fan_in_init_starts_the_keypoints_spread_and_the_first_kernel_is_a_key(text_dir):
    rgb, texts, _ = inputs()
    spread, first = {}, {}
    for init in ("gpt2", "fan_in"):
        model = tiny_model(
            text_dir, encoder="conv", conv_channels=[8, 8], keypoints=4, conv_init=init, conv_first_kernel=3
        )
        first[init] = model.image.stem[0].weight
        with torch.no_grad():
            spread[init] = model.image(rgb.float() / 255, with_xy=True)[1].std(0).mean()
    assert first["fan_in"].shape == (8, 3, 3, 3)
    assert abs(first["gpt2"].std() - 0.02) < 0.005  # GPT-2's N(0, 0.02)
    assert abs(first["fan_in"].std() - 27**-0.5 / 3**0.5) < 0.02  # kaiming-uniform: U(+-1 / sqrt(fan-in 27))
    assert spread["fan_in"] > 2 * spread["gpt2"]  # under N(0, 0.02) the keypoint maps start flat
    with pytest.raises(ConfigError, match="conv_init"):
        PolicyConfig(encoder="conv", conv_init="xavier")


def test_conv_front_end_refuses_pooling():
    with pytest.raises(ConfigError, match="visual_pool"):
        PolicyConfig(encoder="conv", visual_pool=4)


def test_pooled_text_is_one_token_that_ignores_padding_and_depends_on_the_words(text_dir):
    model = tiny_model(text_dir, text_pool=True)
    rgb, _, codes = inputs(b=2)
    x, valid, _ = model.prefix(rgb, ["push", "open the drawer please now"])
    assert x.shape[1] == 1 + model.n_visual and valid.all()
    orig = model.text.forward

    def junk_pads(texts):
        f, m = orig(texts)
        return torch.where(m[..., None], f, torch.randn_like(f) * 10), m

    before = model(rgb, ["push", "open the drawer"], "u", codes, True)["arm"]
    model.text.forward = junk_pads
    torch.testing.assert_close(model(rgb, ["push", "open the drawer"], "u", codes, True)["arm"], before)
    other = model(rgb, ["open the drawer", "push"], "u", codes, True)["arm"]
    assert (other - before).abs().max() > 1e-4
