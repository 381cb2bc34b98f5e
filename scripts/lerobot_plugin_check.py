"""The assertions of scripts/check_lerobot_plugin.sh, run inside the LeRobot venv.

    python scripts/lerobot_plugin_check.py loss TRAIN_LOG                 # lerobot-train's loss fell
    python scripts/lerobot_plugin_check.py same POLICY_DIR DATASET [N]    # LeRobot and Policy act alike
    python scripts/lerobot_plugin_check.py labels RUN DATASET             # LeRobot batches get the cache's labels
    python scripts/lerobot_plugin_check.py eval EVAL_DIR                  # lerobot-eval wrote its success rates
    python scripts/lerobot_plugin_check.py names-key LOG KEY              # the error names the key

Each prints one line of figures and exits non-zero when its check fails.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path


def check_loss(log: str) -> int:
    """First and last `loss:` lerobot-train logged (each an average since the previous log line)."""
    losses = [float(m) for m in re.findall(r"\bstep:\S+ .*?\bloss:([0-9.eE+-]+)", Path(log).read_text())]
    if len(losses) < 2:
        print(f"loss: {len(losses)} logged loss values in {log}; need two")
        return 1
    print(f"loss: first logged {losses[0]:.4f}, last {losses[-1]:.4f} ({len(losses)} log lines)")
    return 0 if losses[-1] < losses[0] else 1


def check_same(policy_dir: str, dataset: str, n: int = 8) -> int:
    """The same frames and instructions through LeRobot's loading path (PreTrainedConfig, make_policy,
    the saved processors) and through `unilact.policy.Policy.from_pretrained(POLICY_DIR / "unilact")`."""
    import numpy as np
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    from unilact.policy import Policy

    register_third_party_plugins()  # what lerobot-train / lerobot-eval do first: registers unilact

    cfg = PreTrainedConfig.from_pretrained(policy_dir)
    cfg.pretrained_path = policy_dir
    ds = LeRobotDataset("local/unilact-check", root=dataset, video_backend="pyav")
    lr_policy = make_policy(cfg, ds_meta=ds.meta)
    pre, post = make_pre_post_processors(cfg, pretrained_path=policy_dir)
    ours = Policy.from_pretrained(Path(policy_dir) / "unilact", decode=cfg.decode)
    worst = 0.0
    for i in np.linspace(0, len(ds) - 1, n).astype(int):
        item = ds[int(i)]
        image = item[cfg.image_key]  # (3, H, W) float in [0, 1]
        obs = pre({cfg.image_key: image, "task": item["task"]})
        chunk = post(lr_policy.predict_action_chunk(obs))[0].numpy()  # (k, A)
        frame = (image.permute(1, 2, 0) * 255).round().to(torch.uint8).numpy()
        mine = ours.act(frame, cfg.task_map.get(item["task"], item["task"]))
        worst = max(worst, float(np.abs(chunk - mine).max()))
    print(f"same: {n} frames, chunk {chunk.shape}, max abs difference LeRobot vs Policy.from_pretrained {worst:.3g}")
    return 0 if worst < 1e-5 else 1


def check_labels(run: str, dataset: str, n: int = 64) -> int:
    """The latent loss's labels inside LeRobot: `n` frames through LeRobot's dataset with the delta
    indices the config asks for ([0, H]), labelled by the plugin's LAM, against the labels `unilact
    label` stored in the cache for the same frames (`index` = the cache's frame); and the policy's
    forward reports a latent loss on them."""
    import numpy as np
    import torch
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy
    from lerobot.utils.import_utils import register_third_party_plugins

    from unilact.train.stage1 import ensure_labels

    register_third_party_plugins()
    from lerobot_policy_unilact import UniLACTConfig

    meta = LeRobotDatasetMetadata("local/unilact-check", root=dataset)
    cfg = UniLACTConfig(run=run, device="cpu")
    delta = resolve_delta_timestamps(cfg, meta)
    ds = LeRobotDataset("local/unilact-check", root=dataset, delta_timestamps=delta, video_backend="pyav")
    policy = make_policy(cfg, ds_meta=meta)
    cache, name = ensure_labels(cfg.lam, dataset, progress=False)
    frames = np.linspace(0, len(ds) - 1, n).astype(int)
    batch = torch.utils.data.default_collate([ds[int(i)] for i in frames])
    codes, valid = policy.labeller(batch, cfg.image_key, cfg.depth_key, policy.depth_metric)
    same = total = 0
    for code, z in codes.items():
        stored = torch.from_numpy(np.asarray(cache.labels(f"{name}/z_{code}"))[batch["index"].numpy()].astype(np.int64))
        same += int((z == stored).all(1).sum())
        total += len(z)
    policy.train()
    _, logs = policy.forward(batch)
    latent = {k: round(float(v), 4) for k, v in logs.items() if k.startswith(("ce_", "acc_"))}
    print(
        f"labels: H={cfg.lam_offset}, {int(valid.sum())}/{n} frames labelled; {same}/{total} (frame, code) labels "
        f"equal the cache's; forward's latent terms {latent}"
    )
    return 0 if latent and same == total else 1


def check_eval(eval_dir: str) -> int:
    """lerobot-eval's eval_info.json: successes per task and overall."""
    info = json.loads((Path(eval_dir) / "eval_info.json").read_text())
    parts = []
    for t in info["per_task"]:
        ok = t["metrics"]["successes"]
        parts.append(f"{t['task_group']} {sum(ok)}/{len(ok)}")
    overall = info["overall"]
    print(
        f"eval: pc_success {overall['pc_success']:.1f} over {overall['n_episodes']} episodes ({', '.join(parts)}); "
        f"{overall['eval_s']:.0f} s"
    )
    return 0


def check_names_key(log: str, key: str) -> int:
    text = Path(log).read_text()
    lines = [ln for ln in text.splitlines() if "ConfigError" in ln and key in ln]
    print(f"names-key: {lines[-1].strip() if lines else 'no ConfigError naming ' + key}")
    return 0 if lines else 1


if __name__ == "__main__":
    cmd, *args = sys.argv[1:]
    fn = {
        "loss": check_loss,
        "same": check_same,
        "labels": check_labels,
        "eval": check_eval,
        "names-key": check_names_key,
    }[cmd]
    sys.exit(fn(*[int(a) if a.isdigit() else a for a in args]))
