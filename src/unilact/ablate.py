"""`unilact ablate --out DIR`: the paper's comparison tables on one dataset, same seeds throughout.

    (a) latent modality   none / rgb (Moto-style) / depth / rgb+depth / unified / unilarn
    (b) output modalities pretrain U->{U,R,D} or U->U  x  finetune U->{U,R,D} or U->U
    (c) latent targets    single-task vs multi-task pretraining

One LAM per stage-1 mode is trained and shared by every variant that uses it; each variant is then
pretrained, fine-tuned and evaluated once per policy seed (`--seeds`), so the tables report
mean ± std over seeds. It runs on the Pipeline runner: every stage is skipped once done, so an
interrupted ablation resumes. `report.md` holds the tables in the paper's layout (success rates
instead of Avg. Len) and the per-task bars of RGB vs unified latents (the paper's task-wise figure).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from unilact.config import LAM_MODES, Config, policy_head_line
from unilact.pipeline import Pipeline, write_text_atomic
from unilact.train.stage3 import FINETUNE_ONLY

TABLES = ("modality", "outputs", "task")


@dataclass(frozen=True)
class Variant:
    name: str
    table: str
    lam_mode: str | None  # None: no latents at all
    policy: dict = field(default_factory=dict)  # PolicyConfig fields changed for this variant
    label: str = ""


def variants(tables=TABLES) -> list[Variant]:
    urd, u = ["u", "r", "d"], ["u"]
    out = []
    if "modality" in tables:
        out += [
            Variant("none", "modality", None, label="none (no latent pretraining)"),
            Variant("rgb", "modality", "rgb", label="RGB (Moto-style)"),
            Variant("depth", "modality", "depth", label="depth"),
            Variant("rgb+depth", "modality", "rgb+depth", label="RGB + depth (alternating)"),
            Variant("unified", "modality", "unified", label="unified only"),
            Variant("unilarn", "modality", "unilarn", label="unified + modality-specific (UniLARN)"),
        ]
    if "outputs" in tables:
        for pre in (urd, u):
            for ft in (urd, u):
                name = f"pre-{''.join(pre)}-ft-{''.join(ft)}"
                label = f"pretrain U→{{{','.join(x.upper() for x in pre)}}}, finetune U→{{{','.join(x.upper() for x in ft)}}}"
                out.append(Variant(name, "outputs", "unilarn", {"targets": pre, "finetune_targets": ft}, label))
    if "task" in tables:
        out += [
            Variant("single-task", "task", "unilarn", {"task": "single"}, "single-task"),
            Variant("multi-task", "task", "unilarn", {"task": "multi"}, "multi-task"),
        ]
    return out


def build_ablation(
    out: str | Path,
    cfg: Config,
    seeds: int = 1,
    tables=TABLES,
    dataset: str | Path | None = None,
    lams: dict[str, str | Path] | None = None,
    progress: bool = True,
) -> Pipeline:
    """The ablation as pipeline stages. `lams` {mode: run dir}: stage-1 LAMs trained already (e.g.
    by `unilact pipeline` on the same dataset), used instead of training that mode again."""
    from unilact.errors import ConfigError
    from unilact.pipeline import add_lam_stages, evaluate_stage, no_latent_cfg
    from unilact.sim.collect import collect
    from unilact.train.stage2 import pretrain
    from unilact.train.stage3 import finetune

    bad = [t for t in tables if t not in TABLES]
    if bad:
        raise ConfigError(f"ablate --tables: {bad} not among {', '.join(TABLES)}")
    lams = {m: Path(r) for m, r in (lams or {}).items()}
    for mode, run in lams.items():
        if mode not in LAM_MODES:
            raise ConfigError(f"ablate --lam {mode}={run}: {mode!r} is not a LAM mode ({', '.join(LAM_MODES)})")
        if not (run / "config.json").is_file():
            raise ConfigError(f"ablate --lam {mode}={run}: not a trained LAM run (no config.json)")
        trained = json.loads((run / "config.json").read_text())["lam"]["mode"]
        if trained != mode:
            raise ConfigError(f"ablate --lam {mode}={run}: that LAM was trained in mode {trained!r}")
    out = Path(out)
    data = Path(dataset) if dataset else out / "data"
    p = Pipeline(out, cfg, progress)
    if dataset is None:
        p.add("collect", lambda: collect(cfg.collect, data, resume=True, progress=progress))
    runs = variants(tables)
    lam_dir = add_lam_stages(p, data, cfg, [v.lam_mode for v in runs if v.lam_mode], given=lams)
    done: dict[tuple, Path] = {}  # identical (LAM, policy settings, seed) runs are trained once
    pretrained: dict[tuple, Path] = {}  # and so are identical stage-2 runs (fine-tuning-only keys differ)
    for v in runs:
        for seed in range(seeds):
            c = _variant_cfg(cfg, v, seed)
            key = (v.lam_mode, _policy_key(c, set()), seed)
            run = out / "runs" / f"{v.name}-s{seed}"
            if key in done:
                _alias(p, run, done[key], v, seed)
                continue
            done[key] = run
            lam = lam_dir.get(v.lam_mode)
            init = None
            if lam is not None:
                init = pretrained.setdefault((v.lam_mode, _policy_key(c, FINETUNE_ONLY), seed), run / "pretrain")
                if init == run / "pretrain":
                    p.add(
                        f"pretrain-{v.name}-s{seed}",
                        lambda c=c, r=run, lam=lam: pretrain(lam, data, r / "pretrain", c, progress=progress),
                    )
            ft_cfg = c if lam is not None else no_latent_cfg(c)  # no stage 2: the same total steps in stage 3
            p.add(
                f"finetune-{v.name}-s{seed}",
                lambda c=ft_cfg, r=run, i=init: finetune(data, r / "finetune", c, init=i, progress=progress),
            )
            p.add(
                f"eval-{v.name}-s{seed}",
                lambda c=c, r=run: evaluate_stage(
                    r / "finetune", r / "eval", c, progress, episodes=c.eval.comparison_episodes
                ),
            )
    p.add("report", lambda: write_ablation_report(out, cfg, runs, seeds, lam_dir))
    return p


def _policy_key(cfg: Config, ignore: set[str]) -> str:
    return json.dumps({k: v for k, v in dataclasses.asdict(cfg.policy).items() if k not in ignore}, sort_keys=True)


def _variant_cfg(cfg: Config, v: Variant, seed: int) -> Config:
    from unilact.pipeline import with_policy_seed

    return with_policy_seed(cfg, seed, **v.policy)


def _alias(p: Pipeline, run: Path, same: Path, v: Variant, seed: int) -> None:
    """A variant identical to one already scheduled (e.g. unilarn = single-task) reuses its results."""

    def link():
        run.parent.mkdir(parents=True, exist_ok=True)
        if not run.exists():
            run.symlink_to(same.resolve(), target_is_directory=True)

    p.add(f"same-{v.name}-s{seed}", link)


def _rates(out: Path, v: Variant, seeds: int) -> dict | None:
    results = []
    for s in range(seeds):
        path = out / "runs" / f"{v.name}-s{s}" / "eval" / "eval.json"
        if path.is_file():
            results.append(json.loads(path.read_text()))
    if not results:
        return None
    return {k: [r[k] for r in results if r.get(k) is not None] for k in ("seen", "unseen", "overall")} | {
        "n": len(results),
        "results": results,
    }


def _lam_steps(cfg: Config, lam_dir: dict[str, Path]) -> str:
    """`1000 steps`, or per mode when the LAMs were trained for different numbers of steps."""
    steps = {}
    for mode, run in lam_dir.items():
        meta = run / "config.json"
        steps[mode] = json.loads(meta.read_text()).get("step", "?") if meta.is_file() else cfg.lam_train.steps
    if len(set(steps.values())) <= 1:
        return f"{next(iter(steps.values()), cfg.lam_train.steps)} steps"
    return "steps " + ", ".join(f"{m} {n}" for m, n in steps.items())


def _fmt(values: list[float]) -> str:
    if not values:
        return "–"
    if len(values) == 1:
        return f"{100 * values[0]:.1f}"
    return f"{100 * np.mean(values):.1f} ± {100 * np.std(values):.1f}"


def write_ablation_report(
    out: Path, cfg: Config, runs: list[Variant], seeds: int, lam_dir: dict[str, Path] | None = None
) -> Path:
    titles = {
        "modality": "(a) Latent modality of pretraining",
        "outputs": "(b) Output modalities",
        "task": "(c) Single- vs multi-task latent targets",
    }
    lines = [
        "# Ablations",
        "",
        f"Success rate in % on Meta-World ({', '.join(cfg.eval.tasks)}), {cfg.eval.comparison_episodes} evaluation episodes per "
        f"task on unseen layouts, mean ± std over {seeds} policy seed(s) (one LAM per mode). Seen tasks have demos; "
        "unseen tasks only action-free video.",
        "",
        f"Scale: stage 1 {_lam_steps(cfg, lam_dir or {})} at batch {cfg.lam_train.batch_size}; stage 2 "
        f"{cfg.pretrain.steps} steps at batch {cfg.pretrain.batch_size}; stage 3 {cfg.finetune.steps} steps at "
        f"batch {cfg.finetune.batch_size}, and {cfg.pretrain.steps + cfg.finetune.steps} for the variant without "
        "latents (no stage 2: the same total optimiser steps). All settings: `config.yaml`.",
        "",
        f"{policy_head_line(dataclasses.asdict(cfg.policy))}",
        "",
    ]
    for table in dict.fromkeys(v.table for v in runs):
        lines += [f"## {titles[table]}", "", "| variant | seen | unseen | overall | seeds |", "|---|---|---|---|---|"]
        for v in (v for v in runs if v.table == table):
            r = _rates(out, v, seeds)
            row = [_fmt(r["seen"]), _fmt(r["unseen"]), _fmt(r["overall"]), str(r["n"])] if r else ["–"] * 3 + ["0"]
            lines.append(f"| {v.label} | " + " | ".join(row) + " |")
        lines.append("")
    by_name = {v.name: v for v in runs}
    if "rgb" in by_name and "unilarn" in by_name:
        rgb, uni = _rates(out, by_name["rgb"], seeds), _rates(out, by_name["unilarn"], seeds)
        if rgb and uni:
            _plot_taskwise(rgb["results"], uni["results"], out / "taskwise.png")
            lines += ["## Per task: RGB vs unified latents", "", "![task-wise](taskwise.png)", ""]
    path = out / "report.md"
    write_text_atomic(path, "\n".join(lines) + "\n")
    return path


def _plot_taskwise(rgb: list[dict], uni: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(rgb[0]["tasks"])
    mean = {
        name: [np.mean([r["tasks"][t]["rate"] for r in rs]) for t in tasks]
        for name, rs in (("RGB latents (Moto-style)", rgb), ("unified latents (UniLACT)", uni))
    }
    x = np.arange(len(tasks))
    fig, ax = plt.subplots(figsize=(max(6, len(tasks) * 0.9), 3.2))
    for i, (name, vals) in enumerate(mean.items()):
        ax.bar(x + (i - 0.5) * 0.4, np.asarray(vals) * 100, 0.4, label=name)
    ax.set_xticks(x, [t.removesuffix("-v3") for t in tasks], rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("success %")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
