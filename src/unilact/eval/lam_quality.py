"""Latent-quality metrics of a LAM and its report (`lam_report.md` + PNGs).

- code usage per codebook: perplexity exp(H(p)) and active codes (used at least once on the
  held-out pairs); the shared codebook is counted for RGB and for depth separately;
- reconstruction MSE per modality against copying o_t, and against the same decoder given another
  pair's latents (the batch rolled by one): when that is no worse, the decoder ignores its latent
  and any gain over copying comes from o_t alone;
- the same two MSEs over the *changed* pixels only (|o_{t+H} - o_t| > CHANGED in any channel):
  the arm is a small part of a frame, so a full-frame MSE hides a decoder that ignores the motion;
- the used codes' spread (mean pairwise distance / mean norm of the codebook vectors in use: near
  0 when many indices point at one vector) and the decoder's sensitivity to its codes (mean
  |FDM(o, z1) - FDM(o, z2)| over random code sets / mean |FDM(o, z) - o|);
- a ridge probe from the latent codes' embeddings to the true mean action over a_t..a_{t+H-1}, fit
  on training episodes and scored (R²) on held-out ones, against the same probe on shuffled latents;
  and fit on the seen tasks' training windows only (tasks with a `demo` episode), scored on the
  held-out windows of the seen and of the video-only tasks (does the code -> action map transfer).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from unilact.data.windows import seen_tasks
from unilact.models.unilarn import CHANGED, changed_mask, pair_inputs, resize
from unilact.train.loop import collate, to_device

_BATCH = 64


def pair_features(batch: dict) -> dict | None:
    """Precomputed frozen-encoder rows of a window batch: {m: (B, 2, L, F)} -> {m: (2B, L, F)},
    ordered [o_t; o_{t+H}] as the IDM encodes them."""
    feats = {k.removeprefix("feat_"): v for k, v in batch.items() if k.startswith("feat_")}
    # A reshape, not torch.cat: under bf16 autocast `cat` promotes its inputs, and float16 rows
    # make it raise "Unexpected floating ScalarType" (found by benchmarks/bench_gpu.py --tiny).
    return {m: f.transpose(0, 1).flatten(0, 1) for m, f in feats.items()} or None


def _batch(model, windows, indices) -> dict:
    """windows[indices] collated on the model's device (a GPU after training there)."""
    return to_device(collate([windows[int(i)] for i in indices]), next(model.parameters()).device)


@torch.no_grad()
def _run(model, windows, indices, recon: bool = True, seed: int = 0) -> dict:
    """Codes, continuous code embeddings, MSEs and copy baselines over windows[indices]; without
    `recon` the decoders are not run (the probe needs codes only) and the MSEs are left out."""
    model.eval()
    gen = torch.Generator().manual_seed(seed)
    codes: dict[str, list] = {}
    feats: dict[str, list] = {}
    sums = {k: {m: 0.0 for m in model.modalities} for k in ("own", "copy", "other")}
    changed = {k: {m: 0.0 for m in model.modalities} for k in ("own", "copy", "other", "pixels")}
    sens = {k: {m: 0.0 for m in model.modalities} for k in ("between_codes", "from_o_t")}
    actions, n = [], 0
    for start in range(0, len(indices), _BATCH):
        batch = _batch(model, windows, indices[start : start + _BATCH])
        o_t, o_h = pair_inputs(batch, model.modalities)
        cond, c, _ = model.quantise(o_t, o_h, pair_features(batch))  # cached encoder rows when windows carry them
        for name, idx in c.items():
            codes.setdefault(name, []).append(idx.cpu().numpy())
            feats.setdefault(name, []).append(_embeddings(model, name, idx).flatten(1).float().cpu().numpy())
        for m in model.modalities if recon else ():
            size = model.cfg.image_size
            target, copy = resize(o_h[m], size), resize(o_t[m], size)
            mask = changed_mask(copy, target)  # (B, 1, S, S)
            own = model.fdm[m](o_t[m], cond[m])
            other = model.fdm[m](o_t[m], cond[m].roll(1, dims=0))  # each pair decoded with its neighbour's latent
            for key, pred in (("own", own), ("copy", copy), ("other", other)):
                err = ((pred - target) ** 2).mean(dim=1, keepdim=True)  # (B, 1, S, S)
                sums[key][m] += float(err.mean(dim=(1, 2, 3)).sum())
                changed[key][m] += float((err * mask).sum())
            changed["pixels"][m] += float(mask.sum())
            z1, z2 = (_random_codes(model, m, c, gen) for _ in range(2))
            sens["between_codes"][m] += float(
                (model.fdm[m](o_t[m], z1) - model.fdm[m](o_t[m], z2)).abs().mean(dim=(1, 2, 3)).sum()
            )
            sens["from_o_t"][m] += float((own - copy).abs().mean(dim=(1, 2, 3)).sum())
        actions.append(batch["actions"].mean(dim=1).cpu().numpy())  # (B, A): mean action over the H steps
        n += len(batch["actions"])
    out = {
        "codes": {k: np.concatenate(v) for k, v in codes.items()},
        "feats": {k: np.concatenate(v) for k, v in feats.items()},
        "actions": np.concatenate(actions),
    }
    if recon:
        out["mse"] = {m: v / n for m, v in sums["own"].items()}
        out["mse_copy"] = {m: v / n for m, v in sums["copy"].items()}
        out["mse_other_latent"] = {m: v / n for m, v in sums["other"].items()}
        px = changed["pixels"]
        for key, name in (("own", "mse_changed"), ("copy", "mse_changed_copy"), ("other", "mse_changed_other_latent")):
            out[name] = {m: v / px[m] if px[m] else float("nan") for m, v in changed[key].items()}
        out["changed_fraction"] = {m: px[m] / (n * model.cfg.image_size**2) for m in px}
        out["fdm_sensitivity"] = {
            m: {
                "between_codes": sens["between_codes"][m] / n,
                "from_o_t": sens["from_o_t"][m] / n,
                "ratio": sens["between_codes"][m] / sens["from_o_t"][m] if sens["from_o_t"][m] else float("nan"),
            }
            for m in model.modalities
        }
    return out


def _conditioning(model, modality: str) -> str:
    """The code name whose vectors condition `modality`'s decoder."""
    return "unified" if model.cfg.mode in ("unilarn", "unified") else modality


def _random_codes(model, modality: str, codes: dict, gen: torch.Generator) -> torch.Tensor:
    """A random code set for `modality`'s decoder (B, N, D): each token drawn uniformly from the
    codes this batch uses in the conditioning codebook (the codes in use, not dead ones)."""
    name = _conditioning(model, modality)
    used = codes[name].unique()
    pick = used[torch.randint(len(used), codes[name].shape, generator=gen).to(used.device)]
    return _embeddings(model, name, pick)


def _book(model, name: str):
    """The codebook that code name `name` (rgb, depth, unified, shared) indexes."""
    if name == "unified":
        return model.unified_codebook
    return model.codebooks[name] if model.cfg.mode == "rgb+depth" else model.shared_codebook


def _embeddings(model, name: str, idx: torch.Tensor) -> torch.Tensor:
    """Codebook vectors of code indices (B, N) -> (B, N, D)."""
    return _book(model, name).get_codes_from_indices(idx)


def usage(codes: np.ndarray, size: int) -> dict:
    counts = np.bincount(codes.ravel(), minlength=size)
    p = counts / max(1, counts.sum())
    entropy = -(p[p > 0] * np.log(p[p > 0])).sum()
    return {"perplexity": float(math.exp(entropy)), "active": int((counts > 0).sum()), "size": size, "counts": counts}


def codebook_usage(model, codes: dict) -> dict:
    """{name: usage} for the codes a mode produces, plus the shared codebook as a whole."""
    cfg = model.cfg
    out = {}
    for name, c in codes.items():
        out[name] = usage(c, cfg.unified_codebook_size if name == "unified" else cfg.codebook_size)
    if cfg.mode == "unilarn":
        out["shared"] = usage(np.concatenate([codes["rgb"], codes["depth"]]), cfg.codebook_size)
    return out


@torch.no_grad()
def code_spread(model, codes: dict) -> dict:
    """{codebook: mean pairwise distance and mean norm of the vectors of its codes in use, and their
    ratio `spread`}: many indices pointing at one vector have a spread near 0 whatever their perplexity."""
    if model.cfg.mode == "unilarn":
        codes = {**codes, "shared": np.concatenate([codes["rgb"], codes["depth"]])}
    out = {}
    for name, c in codes.items():
        used = torch.from_numpy(np.unique(c).astype(np.int64)).to(next(model.parameters()).device)
        vecs = _embeddings(model, name, used[None])[0].float()  # (K, D)
        norm = float(vecs.norm(dim=-1).mean())
        pairwise = float(torch.pdist(vecs).mean()) if len(vecs) > 1 else 0.0
        out[name] = {
            "spread": pairwise / norm if norm else 0.0,
            "mean_pairwise": pairwise,
            "mean_norm": norm,
            "codes": len(vecs),
        }
    return out


def latent_metrics(model, windows, indices) -> dict:
    """Flat dict of scalars for metrics.jsonl / TensorBoard."""
    r = _run(model, windows, indices)
    out = {}
    for m in r["mse"]:
        out[f"mse_{m}"] = r["mse"][m]
        out[f"mse_copy_{m}"] = r["mse_copy"][m]
        out[f"mse_other_latent_{m}"] = r["mse_other_latent"][m]
        out[f"mse_changed_{m}"] = r["mse_changed"][m]
        out[f"mse_changed_other_latent_{m}"] = r["mse_changed_other_latent"][m]
        out[f"fdm_sensitivity_{m}"] = r["fdm_sensitivity"][m]["ratio"]
    for name, u in codebook_usage(model, r["codes"]).items():
        out[f"perplexity_{name}"] = u["perplexity"]
        out[f"active_{name}"] = u["active"]
    for name, sp in code_spread(model, r["codes"]).items():
        out[f"code_spread_{name}"] = sp["spread"]
    return out


def ridge_r2(x_train, y_train, x_test, y_test, lam: float = 1.0, per_dim: bool = False):
    """R² (mean over target dims, or one per dim with `per_dim`) of a ridge regression on
    standardised features; solved in the dual (the same weights) when there are more features
    than samples."""
    mu, sd = x_train.mean(0), x_train.std(0) + 1e-6
    xt, xs = (x_train - mu) / sd, (x_test - mu) / sd
    ym = y_train.mean(0)
    n, d = xt.shape
    if d <= n:
        w = np.linalg.solve(xt.T @ xt + lam * n * np.eye(d) / 100, xt.T @ (y_train - ym))
    else:
        w = xt.T @ np.linalg.solve(xt @ xt.T + lam * n * np.eye(n) / 100, y_train - ym)
    pred = xs @ w + ym
    ss_res = ((y_test - pred) ** 2).sum(0)
    ss_tot = ((y_test - y_test.mean(0)) ** 2).sum(0) + 1e-12
    r2 = 1 - ss_res / ss_tot
    return [float(v) for v in r2] if per_dim else float(np.mean(r2))


def _spaced(pool: np.ndarray, k: int) -> np.ndarray:
    """At most k entries of `pool` evenly spaced (so every held-out episode is represented)."""
    return pool if len(pool) <= k else pool[np.linspace(0, len(pool) - 1, k).astype(int)]


def _window_flags(windows, seen: set[str]) -> tuple[np.ndarray, np.ndarray]:
    """Per window of `windows`: (its episode has actions, its task is seen)."""
    eps = windows.frame_episode[windows.index]
    has = np.array([e["has_actions"] for e in windows.cache.episodes], bool)[eps]
    is_seen = np.array([e["task_name"] in seen for e in windows.cache.episodes], bool)[eps]
    return has, is_seen


def probe(model, train_windows, val_windows, max_train: int = 4000, seed: int = 0) -> dict:
    """R² of latent -> mean action, per code name: `r2` fit on at most `max_train` training windows
    whose episode has actions and scored on held-out ones that have them (at most max_train / 2,
    evenly spaced over the seen and over the video-only tasks), against the same probe on shuffled
    latents (`r2_dims`: `r2` per action dimension); `r2_seen` / `r2_video_only` fit on the sampled training windows of the seen tasks only
    and scored on the held-out windows of each group (absent where a group has fewer than two).
    {} when either side has fewer than two windows with actions (a video-only set has nothing to probe)."""
    rng = np.random.default_rng(seed)
    seen = seen_tasks(train_windows.cache.episodes)
    tr_has, tr_seen = _window_flags(train_windows, seen)
    va_has, va_seen = _window_flags(val_windows, seen)
    if min(tr_has.sum(), va_has.sum()) < 2:
        return {}
    pool = np.flatnonzero(tr_has)
    tr_idx = rng.choice(pool, size=min(max_train, len(pool)), replace=False)
    groups = [g for g in (np.flatnonzero(va_has & va_seen), np.flatnonzero(va_has & ~va_seen)) if len(g)]
    va_idx = np.concatenate([_spaced(g, max_train // (2 * len(groups))) for g in groups])
    tr, va = _run(model, train_windows, tr_idx, recon=False), _run(model, val_windows, va_idx, recon=False)
    fit_seen, scored = tr_seen[tr_idx], {"r2_seen": va_seen[va_idx], "r2_video_only": ~va_seen[va_idx]}
    out = {}
    for name in tr["feats"]:
        x, y, xv, yv = tr["feats"][name], tr["actions"], va["feats"][name], va["actions"]
        out[name] = {
            "r2": ridge_r2(x, y, xv, yv),
            "r2_dims": ridge_r2(x, y, xv, yv, per_dim=True),
            "r2_shuffled": ridge_r2(rng.permutation(x), y, rng.permutation(xv), yv),
        }
        if seen and fit_seen.sum() >= 2:
            for key, mask in scored.items():
                if mask.sum() >= 2:
                    out[name][key] = ridge_r2(x[fit_seen], y[fit_seen], xv[mask], yv[mask])
    return out


# ---------------------------------------------------------------- report


def write_lam_report(model, run: Path, train_windows, val_windows, eval_idx, meta: dict, probe_max: int = 4000) -> Path:
    """lam_report.md with reconstruction vs copy and vs another pair's latents (full frame and
    changed pixels), the decoder's sensitivity to its codes, code usage and spread, probe R² (fit on
    at most `probe_max` training windows), grids and curves; the figures in lam_quality.json."""
    import matplotlib

    matplotlib.use("Agg")
    r = _run(model, val_windows, eval_idx)
    use = codebook_usage(model, r["codes"])
    spread = code_spread(model, r["codes"])
    pr = probe(model, train_windows, val_windows, max_train=probe_max)
    keys = (
        "mse",
        "mse_copy",
        "mse_other_latent",
        "mse_changed",
        "mse_changed_copy",
        "mse_changed_other_latent",
        "changed_fraction",
        "fdm_sensitivity",
    )
    result = {
        "mode": model.cfg.mode,
        **{k: r[k] for k in keys},
        "usage": {k: {kk: vv for kk, vv in u.items() if kk != "counts"} for k, u in use.items()},
        "code_spread": spread,
        "probe": pr,
        "eval_pairs": len(eval_idx),
    }
    (run / "lam_quality.json").write_text(json.dumps(result, indent=2) + "\n")
    _plot_usage(use, run / "lam_codes.png")
    _plot_grid(model, val_windows, eval_idx, run / "lam_recon.png")
    _plot_curves(run / "metrics.jsonl", run / "lam_curves.png")
    report = run / "lam_report.md"
    report.write_text("\n".join(report_lines(result, meta)))
    return report


def _ratio(a: float, b: float) -> str:
    return f"{a / b:.3f}" if b > 0 else "–"


def report_lines(q: dict, meta: dict) -> list[str]:
    """The lines of lam_report.md from a lam_quality.json dict `q` and the LAM's meta."""
    lines = [
        f"# Stage-1 report: `{q['mode']}`",
        "",
        f"Dataset `{Path(meta['dataset']).name}`, H = {meta['frame_offset']} frames at {meta['fps']:g} fps, "
        f"{len(meta['train_episodes'])} training / {len(meta['val_episodes'])} held-out episodes; metrics on "
        f"{q['eval_pairs']} held-out pairs.",
        "",
        "## Reconstruction of o_{t+H} (MSE, images in [0, 1])",
        "",
        "Control: the same decoder given another pair's latents. When it reconstructs as well (control / LAM "
        "near 1), the decoder ignores its latent and any gain over copying o_t comes from o_t alone. *Changed "
        f"pixels*: those where o_t and o_{{t+H}} differ by more than {CHANGED} in a channel, where the motion is.",
        "",
        "| modality | pixels | LAM | another pair's latents | copy o_t | LAM / copy | control / LAM |",
        "|---|---|---|---|---|---|---|",
    ]
    for m in q["mse"]:
        for label, own, other, copy in (
            ("full frame", q["mse"][m], q["mse_other_latent"][m], q["mse_copy"][m]),
            (
                f"changed ({q['changed_fraction'][m]:.1%})",
                q["mse_changed"][m],
                q["mse_changed_other_latent"][m],
                q["mse_changed_copy"][m],
            ),
        ):
            lines.append(
                f"| {m} | {label} | {own:.5f} | {other:.5f} | {copy:.5f} | {_ratio(own, copy)} | {_ratio(other, own)} |"
            )
    lines += [
        "",
        "## Does the decoder read its codes?",
        "",
        "Sensitivity: mean |FDM(o_t, z1) − FDM(o_t, z2)| over two random code sets (drawn from the codes in "
        "use) against mean |FDM(o_t, z) − o_t|, the change the decoder predicts. Near 0: the codes do not "
        "move its output.",
        "",
        "| modality | between code sets | predicted change | sensitivity |",
        "|---|---|---|---|",
    ]
    for m, v in q["fdm_sensitivity"].items():
        lines.append(f"| {m} | {v['between_codes']:.5f} | {v['from_o_t']:.5f} | {v['ratio']:.3f} |")
    lines += [
        "",
        "## Code usage",
        "",
        "Spread: mean pairwise distance / mean norm of the code vectors in use; near 0 when many indices "
        "point at one vector, whatever the perplexity.",
        "",
        "| codebook | active codes | perplexity | spread | mean pairwise distance | mean norm |",
        "|---|---|---|---|---|---|",
    ]
    for name, u in q["usage"].items():
        sp = q["code_spread"][name]
        lines.append(
            f"| {name} | {u['active']} / {u['size']} ({u['active'] / u['size']:.0%}) | {u['perplexity']:.1f} "
            f"| {sp['spread']:.3f} | {sp['mean_pairwise']:.3f} | {sp['mean_norm']:.3f} |"
        )
    lines += [
        "",
        "## Probe: latent -> mean action over the H steps (ridge, held-out R²)",
        "",
        "*All*: fit on training windows of every task with actions. *Seen* / *video-only*: fit on the seen "
        "tasks' training windows only, scored on the held-out windows of the seen and of the video-only "
        "tasks (does the code -> action map transfer to tasks without demos). Per action dimension: in the "
        "order of the dataset's actions (Meta-World: x, y, z, gripper).",
        "",
        "| codes | R² all | R² all per action dimension | R² shuffled latents | R² seen | R² video-only |",
        "|---|---|---|---|---|---|",
    ]
    for name, p in q["probe"].items():
        cells = [f"{p[k]:.3f}" if k in p else "–" for k in ("r2", "r2_shuffled", "r2_seen", "r2_video_only")]
        cells.insert(1, " / ".join(f"{v:.2f}" for v in p["r2_dims"]) if "r2_dims" in p else "–")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if not q["probe"]:
        lines += ["", "No probe: the training or the held-out pairs have fewer than two windows with actions."]
    lines += [
        "",
        "![code usage](lam_codes.png)",
        "",
        "![reconstructions](lam_recon.png)",
        "",
        "![training curves](lam_curves.png)",
        "",
    ]
    return lines


def _plot_usage(use: dict, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(use), figsize=(4 * len(use), 2.6), squeeze=False)
    for ax, (name, u) in zip(axes[0], use.items(), strict=True):
        ax.bar(np.arange(u["size"]), u["counts"], width=1.0)
        ax.set_title(f"{name}: {u['active']}/{u['size']} active, ppl {u['perplexity']:.0f}", fontsize=9)
        ax.set_xlabel("code")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


@torch.no_grad()
def _plot_grid(model, windows, eval_idx, path: Path, n: int = 6) -> None:
    import matplotlib.pyplot as plt

    idx = eval_idx[np.linspace(0, len(eval_idx) - 1, n).astype(int)]
    batch = _batch(model, windows, idx)
    o_t, o_h = pair_inputs(batch, model.modalities)
    cond, _, _ = model.quantise(o_t, o_h, pair_features(batch))
    rows = []
    for m in model.modalities:
        pred = model.fdm[m](o_t[m], cond[m]).clamp(0, 1)
        size = model.cfg.image_size
        rows += [(f"{m} o_t", resize(o_t[m], size)), (f"{m} o_t+H", resize(o_h[m], size)), (f"{m} predicted", pred)]
    fig, axes = plt.subplots(len(rows), n, figsize=(1.6 * n, 1.6 * len(rows)), squeeze=False)
    for r, (label, imgs) in enumerate(rows):
        for c in range(n):
            im = imgs[c].permute(1, 2, 0).float().cpu().numpy()
            if im.shape[-1] == 3:
                axes[r, c].imshow(im)
            else:  # depth: one fixed scale, so prediction and target compare
                axes[r, c].imshow(im[..., 0], cmap="turbo_r", vmin=0, vmax=1)
            axes[r, c].set_xticks([])
            axes[r, c].set_yticks([])
        axes[r, 0].set_ylabel(label, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _plot_curves(metrics: Path, path: Path) -> None:
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in metrics.read_text().splitlines() if line]
    evals = [r for r in rows if any(k.startswith("eval/") for k in r)]
    trains = [r for r in rows if "train/loss" in r]
    steps = [r["step"] for r in evals]
    modalities = [m for m in ("rgb", "depth") if any(f"eval/mse_{m}" in r for r in evals)]
    fig, axes = plt.subplots(1, 4, figsize=(16, 3))
    axes[0].plot([r["step"] for r in trains], [r["train/loss"] for r in trains])
    axes[0].set_yscale("log")
    axes[0].set_title("train loss", fontsize=9)
    for m in modalities:
        line = axes[1].plot(steps, [r[f"eval/mse_{m}"] for r in evals], label=f"{m} LAM")
        axes[1].plot(
            steps, [r[f"eval/mse_copy_{m}"] for r in evals], "--", color=line[0].get_color(), label=f"{m} copy o_t"
        )
        if all(f"eval/mse_changed_{m}" in r for r in evals):  # runs written before the changed-pixel metrics lack it
            axes[2].plot(
                steps, [r[f"eval/mse_changed_other_latent_{m}"] / r[f"eval/mse_changed_{m}"] for r in evals], label=m
            )
    axes[1].set_yscale("log")
    axes[1].set_title("held-out reconstruction MSE", fontsize=9)
    axes[1].legend(fontsize=7)
    axes[2].axhline(1.0, color="grey", lw=0.8, ls=":")
    axes[2].set_title("changed pixels: another pair's latents / own", fontsize=9)
    axes[2].legend(fontsize=7)
    for key in sorted({k for r in evals for k in r if k.startswith("eval/active_")}):
        axes[3].plot(steps, [r[key] for r in evals], label=key.removeprefix("eval/active_"))
    axes[3].set_title("active codes (held-out)", fontsize=9)
    axes[3].legend(fontsize=7)
    for ax in axes:
        ax.set_xlabel("step")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
