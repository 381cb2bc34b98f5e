"""The shared optimiser: weight decay on Linear / Conv weight matrices only (tested on the real models)."""

import pytest
import torch
from torch import nn

from test_policy import SPEC, tiny_policy_cfg
from test_stage1 import TINY
from unilact.config import LAMConfig, TrainConfig
from unilact.models.policy import UniLACT
from unilact.models.unilarn import UniLARN
from unilact.train.loop import configure_optimizer

# parameters that are not weight matrices: learned positions, queries, start tokens, code embeddings
SPARED = ("pos", "queries", "frame", "bos.", "code_embed.", "embed.weight")


def decay_split(model: nn.Module) -> tuple[set[str], set[str]]:
    """(decayed, spared) parameter names, read off the optimiser's groups."""
    opt = configure_optimizer(model, TrainConfig(weight_decay=0.1), torch.device("cpu"))
    names = {id(p): n for n, p in model.named_parameters()}
    decayed = {names[id(p)] for g in opt.param_groups if g["weight_decay"] > 0 for p in g["params"]}
    spared = {names[id(p)] for g in opt.param_groups if g["weight_decay"] == 0 for p in g["params"]}
    assert decayed.isdisjoint(spared) and len(decayed | spared) == sum(p.requires_grad for p in model.parameters())
    return decayed, spared


def check(model: nn.Module, must_spare: set[str]) -> None:
    decayed, spared = decay_split(model)
    assert must_spare <= spared, sorted(must_spare - spared)
    layers = {f"{n}.weight" for n, m in model.named_modules() if isinstance(m, (nn.Linear, nn.Conv2d))}
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert decayed == layers & trainable  # exactly the Linear / Conv weight matrices
    for name in spared:
        leaf = name.rsplit(".", 1)[-1]
        assert (
            name in must_spare or leaf == "bias" or ".ln" in name or "norm" in name or any(s in name for s in SPARED)
        ), name


def test_policy_decays_only_weight_matrices(text_dir):
    model = UniLACT(tiny_policy_cfg(text_dir), SPEC, 4, 5, ["u", "r", "d"])
    must = {
        "text_pos",
        "visual_pos",
        "latent_pos",
        "action_queries",
        "bos.u",
        "bos.r",
        "bos.d",
        "bos.multi",
        "code_embed.unified.weight",
        "gpt.blocks.0.ln1.weight",
        "gpt.ln.weight",
        "gpt.blocks.0.attn.qkv.bias",
    }
    check(model, must)


@pytest.mark.parametrize("vq_ema", [True, False])
def test_unilarn_decays_only_weight_matrices(vq_ema):
    model = UniLARN(LAMConfig(mode="unilarn", vq_ema=vq_ema, **TINY))
    must = {
        "idm.rgb.queries",
        "idm.rgb.frame",
        "idm.depth.queries",
        "fdm.rgb.latent_pos",
        "idm.rgb.encoder.embed.pos",
        "fdm.depth.embed.pos",
        "fuse.bias",
    }
    if not vq_ema:  # codebooks learned by the optimiser are code embeddings too
        must |= {n for n, p in model.named_parameters() if "codebook" in n and p.requires_grad}
        assert any("codebook" in n for n in must)
    check(model, must)
