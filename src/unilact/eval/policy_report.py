"""`report.md` + `curves.png` of a stage-2 or stage-3 run, from its metrics.jsonl.

Stage 2 reports held-out teacher-forced latent top-1 accuracy per target modality (against the
accuracy of always predicting the most frequent code, so a number can be read as learned or not);
stage 3 adds held-out action L1 (dataset units) and gripper accuracy, acting with decoded latents
and without them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from unilact.config import policy_head_line

NAMES = {"u": "unified", "r": "RGB", "d": "depth"}


def majority_accuracy(dataset, label: str) -> float:
    """Top-1 accuracy of always predicting each slot's most frequent code (over `dataset`'s labelled frames)."""
    codes = np.asarray(dataset.labels[label])[dataset.index]  # (n, N)
    codes = codes[(codes >= 0).all(axis=1)]
    return float(np.mean([np.bincount(codes[:, j]).max() / len(codes) for j in range(codes.shape[1])]))


def write_policy_report(run: Path, title: str, meta: dict, baselines: dict[str, float] | None = None) -> Path:
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x]
    evals = [r for r in rows if any(k.startswith("eval/") for k in r)]
    trains = [r for r in rows if "train/loss" in r]
    last = evals[-1] if evals else {}
    dataset = Path(meta["dataset"]).name if meta.get("dataset") else None  # names, not this machine's paths
    lines = [
        f"# {title}",
        "",
        f"Run `{Path(run).name}`, step {meta.get('step', '?')}; dataset `{dataset}`; "
        f"{len(meta.get('train_episodes', []))} training / {len(meta.get('val_episodes', []))} held-out episodes.",
        "",
    ]
    saved = run / "config.json"  # the policy's own settings, as save_policy wrote them
    if saved.is_file() and "policy" in (policy := json.loads(saved.read_text())):
        lines += [policy_head_line(policy["policy"]), ""]
    if meta.get("demos_per_task"):
        cap = meta.get("demos_per_task_cap")
        lines += [
            f"Demos per task ({'all training demos' if cap is None else f'at most {cap}, finetune.demos_per_task'}): "
            + ", ".join(f"{t} {n}" for t, n in meta["demos_per_task"].items())
            + ".",
            "",
        ]
    if not meta.get("val_episodes"):
        lines += [
            "No episodes could be held out (one per task): the 'held-out' numbers below are on the training episodes.",
            "",
        ]
    accs = sorted(k for k in last if k.startswith("eval/acc_"))
    if accs:
        lines += [
            "| latent target | held-out top-1 | most-frequent-code baseline | cross-entropy |",
            "|---|---|---|---|",
        ]
        for k in accs:
            t = k.removeprefix("eval/acc_")
            base = (baselines or {}).get(t)
            ce = last.get(f"eval/ce_{t}")
            lines.append(
                f"| {NAMES.get(t, t)} | {last[k]:.3f} | {'' if base is None else f'{base:.3f}'} | "
                f"{'' if ce is None else f'{ce:.3f}'} |"
            )
        lines.append("")
    acts = [m for m in ("decode", "skip") if f"eval/l1_arm_{m}" in last]
    if acts:
        lines += ["| acting | held-out arm L1 | gripper accuracy |", "|---|---|---|"]
        for m in acts:
            g = last.get(f"eval/gripper_acc_{m}")
            label = "decode latents (KV cache)" if m == "decode" else "skip latents"
            lines.append(f"| {label} | {last[f'eval/l1_arm_{m}']:.4f} | {'' if g is None else f'{g:.3f}'} |")
        if "mean_action_l1" in meta:
            lines.append(f"| baseline: always the training-mean arm action | {meta['mean_action_l1']:.4f} | |")
        lines.append("")
    _plot(trains, evals, run / "curves.png")
    lines += ["![curves](curves.png)", ""]
    path = run / "report.md"
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text("\n".join(lines))
    tmp.replace(path)
    return path


def _plot(trains: list[dict], evals: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    has_actions = any(k.startswith("eval/l1_arm_") for r in evals for k in r)
    fig, axes = plt.subplots(1, 3 if has_actions else 2, figsize=(12 if has_actions else 8, 3))
    for key in sorted({k for r in trains for k in r if k.startswith(("train/ce_", "train/l1_", "train/bce_"))}):
        pts = [(r["step"], r[key]) for r in trains if key in r]
        axes[0].plot(*zip(*pts, strict=True), label=key.removeprefix("train/"), lw=0.8)
    axes[0].set_title("training losses", fontsize=9)
    axes[0].legend(fontsize=7)
    for key in sorted({k for r in evals for k in r if k.startswith("eval/acc_")}):
        pts = [(r["step"], r[key]) for r in evals if key in r]
        axes[1].plot(*zip(*pts, strict=True), marker="o", label=NAMES.get(key[9:], key[9:]))
    axes[1].set_title("held-out latent top-1", fontsize=9)
    if any(k.startswith("eval/acc_") for r in evals for k in r):
        axes[1].legend(fontsize=7)
    if has_actions:
        for key in sorted({k for r in evals for k in r if k.startswith("eval/l1_arm_")}):
            pts = [(r["step"], r[key]) for r in evals if key in r]
            axes[2].plot(*zip(*pts, strict=True), marker="o", label=key.removeprefix("eval/l1_arm_"))
        axes[2].set_title("held-out arm L1 (dataset units)", fontsize=9)
        axes[2].legend(fontsize=7)
    for ax in axes:
        ax.set_xlabel("step")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
