"""Do the GPT's latent actions carry over to tasks it saw only in video?

The precondition for any transfer to an unseen task is that the stage-2 GPT, given the task's first
frame and instruction, generates the latent actions the LAM assigns to that task's video. On the
held-out episodes of a pretraining run (never trained on), split into the tasks that have
demonstrations (seen) and those that have video only (unseen), this measures per window o_t:

- `generated`: greedy decoding of the N latent tokens from o_t and the instruction (as the policy
  does at inference), the fraction of tokens equal to the LAM's label of (o_t, o_{t+H});
- `teacher_forced`: the same tokens predicted with the true previous tokens fed in (stage 2's own
  held-out metric);
- `majority`: always predicting each slot's most frequent code of that group (the chance level).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from unilact.data.windows import PolicyWindows, seen_tasks
from unilact.errors import UnilactError
from unilact.models.policy import TARGET_CODE


def task_split(episodes: list[dict], ids: list[int]) -> dict[str, list[int]]:
    """{"seen": ids of tasks with a `demo` episode anywhere in the dataset, "unseen": the others}."""
    seen = seen_tasks(episodes)
    return {
        "seen": [i for i in ids if episodes[i]["task_name"] in seen],
        "unseen": [i for i in ids if episodes[i]["task_name"] not in seen],
    }


def _majority(codes: np.ndarray) -> float:
    """Top-1 accuracy of each slot's most frequent code over codes (n, N)."""
    return float(np.mean([np.bincount(codes[:, j]).max() / len(codes) for j in range(codes.shape[1])]))


@torch.no_grad()
def group_accuracy(model, windows: PolicyWindows, label: str, max_windows: int, batch_size: int) -> dict:
    """Generated / teacher-forced / majority token accuracy over up to `max_windows` evenly spaced
    windows of `windows`, overall and per task."""
    from unilact.train.loop import collate

    idx = np.linspace(0, len(windows) - 1, min(max_windows, len(windows))).astype(int)
    m, target = model, model.latent.primary
    code_in = m.input_code(target)
    gen_hits, tf_hits, tasks, labels = [], [], [], []
    for start in range(0, len(idx), batch_size):
        batch = collate([windows[int(i)] for i in idx[start : start + batch_size]])
        y = batch["targets"][label]  # (B, N)
        codes = m.generate(batch["rgb"], batch["instruction"], decode=True)["codes"]  # (B, N)
        codes_in = batch["targets"][label.rsplit("/z_", 1)[0] + f"/z_{code_in}"].clamp(min=0)
        logits = m(batch["rgb"], batch["instruction"], target, codes_in, False)["logits"][target]  # (B, N, V)
        gen_hits.append((codes == y).float().numpy())
        tf_hits.append((logits.argmax(-1) == y).float().numpy())
        tasks += [windows.cache.episodes[int(e)]["task_name"] for e in batch["episode"]]
        labels.append(y.numpy())
    gen, tf, y = np.concatenate(gen_hits), np.concatenate(tf_hits), np.concatenate(labels)
    tasks = np.array(tasks)

    def summary(rows: np.ndarray) -> dict:
        return {
            "windows": int(rows.sum()),
            "generated": float(gen[rows].mean()),
            "teacher_forced": float(tf[rows].mean()),
            "majority": _majority(y[rows]),
            "generated_exact": float(gen[rows].all(axis=1).mean()),
        }

    everything = np.ones(len(tasks), bool)
    return {**summary(everything), "per_task": {t: summary(tasks == t) for t in sorted(set(tasks))}}


def latent_transfer(
    pretrain_run: str | Path, max_windows: int = 512, batch_size: int = 64, progress: bool = False
) -> dict:
    """The diagnostic on a stage-2 run's held-out episodes -> {"seen": {...}, "unseen": {...}, ...}
    (a group without held-out episodes is None)."""
    from unilact.train.stage1 import ensure_labels
    from unilact.train.stage2 import load_policy

    model, meta = load_policy(pretrain_run)
    if meta.get("stage") != "pretrain" or model.latent is None:
        raise UnilactError(f"{pretrain_run}: not a latent-pretraining run (`unilact pretrain` output)")
    cache, label_set = ensure_labels(meta["lam"], meta["dataset"], progress=progress)
    label = f"{label_set}/z_{TARGET_CODE[model.latent.primary]}"
    names = [f"{label_set}/z_{c}" for c in model.latent.sizes]
    out = {
        "run": str(Path(pretrain_run)),
        "target": model.latent.primary,
        "label": label,
        "tokens_per_window": model.latent.queries,
    }
    groups = task_split(cache.episodes, list(meta["val_episodes"]))
    return {
        **out,
        **per_group(
            cache, meta["chunk"], groups, names, lambda w: group_accuracy(model, w, label, max_windows, batch_size)
        ),
    }


def per_group(cache, chunk: int, groups: dict[str, list[int]], labels: list[str], measure) -> dict:
    """{group: measure(the group's windows) + its episode count, or None for a group without
    windows}, over `groups` {name: episode ids} of `cache`."""
    out = {}
    for group, ids in groups.items():
        windows = PolicyWindows(cache, chunk, episodes=ids, labels=labels) if ids else None
        out[group] = {**measure(windows), "episodes": len(ids)} if windows is not None and len(windows) else None
    return out


def transfer_text(result: dict) -> list[str]:
    """Markdown rows: one per group, generated / teacher-forced / chance token accuracy."""
    rows = [
        "| held-out video | episodes | windows | generated | teacher-forced | majority code | all N tokens right |",
        "|---|---|---|---|---|---|---|",
    ]
    for group in ("seen", "unseen"):
        g = result.get(group)
        if g:
            rows.append(
                f"| {group} tasks | {g['episodes']} | {g['windows']} | {g['generated']:.3f} | "
                f"{g['teacher_forced']:.3f} | {g['majority']:.3f} | {g['generated_exact']:.3f} |"
            )
        else:
            rows.append(f"| {group} tasks | 0 | – | – | – | – | – |")
    return rows


# ---------------------------------------------------------------- in the study's results folder


def save_diagnostic(results: Path, kind: str, name: str, result: dict) -> Path:
    """A diagnostic of one run, written to results/<kind>/<name>.json (kept with the study's cells,
    so a report from committed results shows it)."""
    from unilact.atomic import write_json_atomic

    path = Path(results) / kind / f"{name}.json"
    write_json_atomic(path, result)
    return path


def load_diagnostics(results: Path, kind: str) -> dict[str, dict]:
    """{name: diagnostic} of every results/<kind>/<name>.json."""
    import json

    folder = Path(results) / kind
    return {p.stem: json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))} if folder.is_dir() else {}


def export_transfer(pretrain_run: str | Path, results: Path, name: str) -> Path:
    """The diagnostic of one stage-2 run, written to results/transfer/<name>.json."""
    return save_diagnostic(results, "transfer", name, latent_transfer(pretrain_run))


def load_transfers(results: Path) -> dict[str, dict]:
    """{name: diagnostic} of every results/transfer/<name>.json."""
    return load_diagnostics(results, "transfer")


def transfer_markdown(transfers: dict[str, dict], labels: dict[str, str]) -> list[str]:
    """The study report's section: per stage-2 run (variant, seed), generated / teacher-forced /
    chance token accuracy on held-out seen-task and video-only-task windows."""
    lines = [
        "## Do the latents carry over to the video-only tasks?",
        "",
        "The stage-2 GPT's latent tokens on held-out windows (episodes no stage trained on), generated "
        "greedily from o_t and the instruction as at inference, against the LAM's labels of (o_t, o_{t+H}); "
        "teacher-forced: with the true previous tokens fed in; majority: each slot's most frequent code "
        "(chance). Transfer to an unseen task needs its generated accuracy well above chance, near the "
        "seen tasks'.",
        "",
    ]
    if not transfers:
        return [*lines, "No stage-2 run has been measured yet.", ""]
    lines += [
        "| stage-2 run | held-out video | windows | generated | teacher-forced | majority | all N right |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, t in transfers.items():
        variant, _, seed = name.rpartition("-s")
        for group in ("seen", "unseen"):
            g = t.get(group)
            cells = (
                (
                    f"{g['windows']} | {g['generated']:.3f} | {g['teacher_forced']:.3f} | {g['majority']:.3f} | "
                    f"{g['generated_exact']:.3f}"
                )
                if g
                else "0 | – | – | – | –"
            )
            lines.append(f"| {labels.get(variant, variant)}, seed {seed} | {group} tasks | {cells} |")
    return [*lines, ""]
