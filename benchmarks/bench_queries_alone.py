"""The no-latent policy's training step with its action queries alone in the transformer vs the
full masked pass over [text | o_t | queries] (docs/policy.md, "The no-latent policy's transformer").

With `policy.action_context` latents or codes the action queries cannot see the prefix, so without
a latent segment they attend to each other only: `UniLACT.queries_only` runs just them. This times
one stage-3 step of the cpu preset's no-latent policy (forward + backward + AdamW, synthetic batch
held in memory) both ways, interleaved in the same run, and checks that both give the same actions
in eval mode.

    .venv/bin/python benchmarks/bench_queries_alone.py [--threads 2] [--batch-size 32] [--steps 20]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from unilact.config import DEFAULT_SEEN_TASKS, load_config
from unilact.models.policy import UniLACT
from unilact.sim.instructions import training_instructions
from unilact.train.loop import configure_optimizer
from unilact.train.stage3 import action_loss


class FullPrefix(UniLACT):
    """The same model, always running the prefix through the transformer (the masked pass)."""

    queries_alone = False


def build(cls, cfg) -> UniLACT:
    torch.manual_seed(0)
    return cls(cfg.policy, None, 4, cfg.data.action_chunk, []).train()


def batch(cfg, b: int) -> dict:
    s, k = cfg.policy.image_size, cfg.data.action_chunk
    sentences = [t for task in DEFAULT_SEEN_TASKS for t in training_instructions(task)]
    return {
        "rgb": torch.randint(0, 256, (b, 3, s, s), dtype=torch.uint8),
        "instruction": [sentences[i % len(sentences)] for i in range(b)],
        "actions": torch.rand(b, k, 4) * 2 - 1,
        "action_mask": torch.ones(b, k, dtype=torch.bool),
    }


def step(model: UniLACT, opt, x: dict) -> None:
    out = model(x["rgb"], x["instruction"], None, None, True)
    action_loss(model, out, x)[0].backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    opt.step()
    opt.zero_grad(set_to_none=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--steps", type=int, default=20)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = load_config(args.preset)
    models = {"full masked pass": build(FullPrefix, cfg), "queries alone": build(UniLACT, cfg)}
    x = batch(cfg, args.batch_size)
    with torch.no_grad():
        acts = [m.eval()(x["rgb"], x["instruction"], None, None, True)["arm"] for m in models.values()]
    same = torch.allclose(acts[0], acts[1], rtol=1e-4, atol=1e-5)
    opts = {name: configure_optimizer(m.train(), cfg.finetune, torch.device("cpu")) for name, m in models.items()}
    times = {name: [] for name in models}
    for i in range(args.steps + 3):  # interleaved, the first 3 of each are warm-up
        for name, m in models.items():
            t = time.perf_counter()
            step(m, opts[name], x)
            if i >= 3:
                times[name].append(time.perf_counter() - t)
    print(
        f"no-latent stage-3 step, preset {args.preset}, batch {args.batch_size}, {args.threads} thread(s), "
        f"median of {args.steps}; same actions at init: {same}"
    )
    base = statistics.median(times["full masked pass"])
    for name, ts in times.items():
        med = statistics.median(ts)
        print(f"  {name:<18} {1000 * med:7.1f} ms/step  {args.batch_size / med:6.0f} samples/s  x{base / med:.2f}")
    if not same:
        raise SystemExit("the two passes give different actions")


if __name__ == "__main__":
    main()
