"""`unilact study --out DIR`: the powered, paired, multi-seed comparison of the variants (docs/study.md).

    collect (the study's own pool) -> train-lam-MODE, label-MODE (one LAM per mode, one seed)
      -> per variant and policy seed: pretrain-V-sS (once: stage 2 never sees the demo budget)
      -> per demo budget B: finetune-V-Bdemos-sS (finetune.demos_per_task = B) -> eval-V-Bdemos-sS
      -> report (report.md, study.json, success_vs_demos.png, per_task.png)

It runs on the `Pipeline` runner, so an interrupted study resumes stage by stage. Each finished
evaluation is copied at once (eval.json without videos, the run's config.yaml and config.json, no
weights) into the results folder `--results R` (default DIR) as `R/cells/<cell>/`; a later build
that finds a cell there with the same settings does not run it again, nor any stage only such
cells need, so a study continues from committed results in a fresh checkout (every stage is
reproducible from its seeds: a LAM retrained later is the same LAM).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import yaml

from unilact.atomic import write_json_atomic
from unilact.config import STUDY_VARIANTS, Config, dump_yaml, policy_head_line, settings_dict
from unilact.errors import ConfigError, UnilactError
from unilact.eval.latent_transfer import load_transfers, transfer_markdown
from unilact.eval.oracle_plan import load_oracle_plans, oracle_plan_markdown
from unilact.eval.provenance import cpu_name
from unilact.eval.study_stats import COVERS
from unilact.eval.study_stats import percent as _pct
from unilact.eval.study_stats import seed_mean_text as _interval
from unilact.lanes import Unit, exclusive, held_elsewhere, run_lane, unit_done
from unilact.pipeline import Pipeline, add_lam_stages, no_latent_cfg, with_lam_mode, with_policy_seed, write_text_atomic

# Comparisons reported, in this order, for each pair whose two variants the study runs.
PAIRS = (
    ("unilact", "rgb"),
    ("unilact", "none"),
    ("rgb", "none"),
    ("unilact", "none-ft"),
    ("rgb", "none-ft"),
    ("unilact", "unified"),
    ("unilact", "depth"),
    ("unilact", "rgb+depth"),
)
SPLITS = ("seen", "unseen")
# Keys that cannot change a cell's outcome, left out of the settings a finished cell is matched on.
IGNORED = {"collect": ("workers",), "eval": ("baselines", "episodes", "videos_per_task")}


@dataclass(frozen=True)
class Cell:
    """One (variant, demo budget, policy seed) of the study: one fine-tuned, evaluated policy."""

    variant: str
    budget: int | str  # demos per seen task, or "all"
    seed: int

    @property
    def name(self) -> str:
        return f"{self.variant}-{self.budget}demos-s{self.seed}"

    @property
    def lam_mode(self) -> str | None:
        return STUDY_VARIANTS[self.variant]


def study_cells(cfg: Config) -> list[Cell]:
    """Every cell, seed-major (all variants and budgets of seed 0 first), so a partial run holds
    complete paired comparisons at its first seeds."""
    st = cfg.study
    return [Cell(v, b, s) for s in range(st.seeds) for b in st.budgets for v in st.variants]


def study_config(cfg: Config) -> Config:
    """The config every stage of the study runs with: the preset's, with the study's pool
    (collect.episodes_per_task, collect.demo_fraction) and evaluation episodes (eval.pipeline_episodes)."""
    st = cfg.study
    collect = dataclasses.replace(
        cfg.collect, episodes_per_task=st.pool_episodes_per_task, demo_fraction=st.demo_fraction
    )
    return dataclasses.replace(
        cfg, collect=collect, eval=dataclasses.replace(cfg.eval, pipeline_episodes=st.episodes_per_task)
    )


def pretrain_config(cfg: Config, variant: str, seed: int) -> Config:
    return with_policy_seed(with_lam_mode(cfg, STUDY_VARIANTS[variant]), seed)


def cell_config(cfg: Config, cell: Cell) -> Config:
    """The config of a cell's fine-tuning and evaluation. `none` fine-tunes for pretrain.steps +
    finetune.steps (the same total optimiser steps, `no_latent_cfg`), `none-ft` for finetune.steps."""
    c = with_policy_seed(cfg if cell.lam_mode is None else with_lam_mode(cfg, cell.lam_mode), cell.seed)
    demos = None if cell.budget == "all" else cell.budget
    c = dataclasses.replace(c, finetune=dataclasses.replace(c.finetune, demos_per_task=demos))
    return no_latent_cfg(c) if cell.variant == "none" else c


def cell_settings(cfg: Config, cell: Cell) -> dict:
    """What a finished cell is matched on: the cell and its resolved config (less `study` and IGNORED)."""
    full = settings_dict(cell_config(cfg, cell))
    full.pop("study")
    for section, keys in IGNORED.items():
        for k in keys:
            full[section].pop(k)
    return json.loads(json.dumps({"cell": dataclasses.asdict(cell), "config": full}))


# ---------------------------------------------------------------- the results folder


def finished_cells(results: Path, cfg: Config, cells: list[Cell]) -> dict[Cell, dict]:
    """{cell: {"eval": eval.json, "record": cell.json}} of the cells finished in `results`; a
    finished cell with other settings is an error (one folder never mixes settings)."""
    found = {}
    for c in cells:
        folder = results / "cells" / c.name
        if not (folder / "cell.json").is_file() or not (folder / "eval.json").is_file():
            continue
        record = json.loads((folder / "cell.json").read_text())
        want = cell_settings(cfg, c)
        had = with_new_defaults(record.get("settings") or {}, want)
        if had != want:
            raise ConfigError(
                f"{folder / 'cell.json'}: a finished cell with other settings "
                f"({_differences(had, want)}); use another --results, "
                "or delete that cell to run it again"
            )
        found[c] = {"record": record, "eval": json.loads((folder / "eval.json").read_text())}
    return found


def with_new_defaults(recorded: dict, want: dict) -> dict:
    """A finished cell's recorded settings with every config key added since it was recorded (in
    `want`, not in the record) set to that key's default: at its default a new key is the setting
    the cell ran with; set to anything else, it differs."""
    defaults = json.loads(json.dumps(settings_dict(Config())))

    def fill(old: dict, new: dict, default: dict) -> dict:
        out = dict(old)
        for k, v in new.items():
            if k not in old and k in default:
                out[k] = default[k]
            elif isinstance(v, dict) and isinstance(old.get(k), dict) and isinstance(default.get(k), dict):
                out[k] = fill(old[k], v, default[k])
        return out

    if not isinstance(recorded.get("config"), dict) or not isinstance(want.get("config"), dict):
        return recorded
    return {**recorded, "config": fill(recorded["config"], want["config"], defaults)}


def _differences(old: dict, new: dict, prefix: str = "") -> str:
    """`finetune.steps: 3000 -> 2000, ...` (the first five differing dotted keys)."""
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            inner = _differences(a, b, f"{prefix}{k}.")
            out += [inner] if inner else []
        elif a != b:
            out.append(f"{prefix}{k}: {a!r} there, {b!r} now")
    return ", ".join(out[:5])


def check_results_folder(out: Path, results: Path) -> None:
    """A study folder exports into one results folder: its evaluations done earlier are skipped
    and would never reach another one."""
    bound = out / "results-folder.json"
    if bound.is_file():
        was = json.loads(bound.read_text())["results"]
        if was != str(results.resolve()):
            raise ConfigError(
                f"{out}: its finished cells were copied into {was}, not {results}; use --results {was}, "
                f"or copy {was}/cells into {results} and start another --out"
            )


def export_cell(p: Pipeline, run: Path, results: Path, cell: Cell, settings: dict) -> Path:
    """Copy a finished cell (eval.json, the fine-tuning run's config.yaml and config.json, and
    cell.json: its settings, demos per task and stage times) into results/cells/<cell>/ at once:
    written into a temporary folder that is then renamed."""
    cells = results / "cells"
    tmp, dest = cells / f".{cell.name}.tmp", cells / cell.name
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    shutil.copy2(run / "eval" / "eval.json", tmp / "eval.json")
    shutil.copy2(run / "finetune" / "config.yaml", tmp / "finetune-config.yaml")
    shutil.copy2(run / "finetune" / "config.json", tmp / "finetune-meta.json")
    meta = json.loads((run / "finetune" / "config.json").read_text())
    wall = json.loads((run / "eval" / "eval.json").read_text()).get("wall_s")
    done = _done_times(p.out)
    mine = {
        k: done.get(k, {}).get("seconds") for k in (f"pretrain-{cell.variant}-s{cell.seed}", f"finetune-{cell.name}")
    }
    finished = time.time()
    record = {
        "cell": dataclasses.asdict(cell),
        "demos_per_task": meta.get("demos_per_task"),
        "train_episodes": len(meta.get("train_episodes", [])),
        "val_episodes": len(meta.get("val_episodes", [])),
        "seconds": {**mine, f"eval-{cell.name}": wall},
        "resumed": sorted(k for k in mine if done.get(k, {}).get("resumed")),  # seconds: the last run's part
        "git": _git_revision(),
        "finished": finished,
        "torch_threads": torch.get_num_threads(),  # results are bit-identical only at the same count
        "settings": settings,
    }
    write_json_atomic(tmp / "cell.json", record)
    shutil.rmtree(dest, ignore_errors=True)
    tmp.replace(dest)
    if not (p.out / "results-folder.json").is_file():
        write_json_atomic(p.out / "results-folder.json", {"results": str(results.resolve())})
    # a background evaluation's own process time (the pipeline sets it before calling this); in-process: its rollouts
    mine_eval = p.status["stages"].get(f"eval-{cell.name}", {})
    took = (
        {k: mine_eval.get(k) for k in ("seconds", "finished")}
        if mine_eval.get("finished")
        else {"seconds": wall, "finished": finished}
    )
    eval_time = {f"eval-{cell.name}": {**took, "cpu": cpu_name()}}
    _merge_stage_times(results, {**done, **eval_time})
    return dest


def _done_times(out: Path) -> dict:
    """{stage: {"seconds", "finished", "cpu"}} of the stages finished in `out` (its .done markers)."""
    times = {}
    for marker in sorted((out / ".done").glob("*.json")):
        rec = json.loads(marker.read_text())
        if marker.stem != "report" and rec.get("seconds") is not None:
            times[marker.stem] = {
                "seconds": rec["seconds"],
                "finished": rec.get("finished"),
                "cpu": rec.get("cpu"),
                **({"resumed": True} if rec.get("resumed") else {}),
            }
    return times


def _merge_stage_times(results: Path, times: dict) -> dict:
    """results/stages.json: {stage: {"seconds", "finished"}} of its last run, kept across runs
    (a bare number, from before `finished` was recorded, reads as seconds only)."""
    path = results / "stages.json"
    with exclusive(results / ".stages.lock"):  # lanes finish cells at the same time
        merged = json.loads(path.read_text()) if path.is_file() else {}
        merged = {k: v if isinstance(v, dict) else {"seconds": v, "finished": None} for k, v in merged.items()}
        merged.update({k: v for k, v in times.items() if v.get("seconds") is not None})
        write_json_atomic(path, merged)
    return merged


def busy_wall_seconds(times: dict) -> float | None:
    """Seconds during which at least one stage ran: the union of the stages' [finished − seconds,
    finished] intervals (background evaluations overlap trainings; gaps between runs do not
    count). None when no stage recorded when it finished."""
    spans = sorted((v["finished"] - v["seconds"], v["finished"]) for v in times.values() if v.get("finished"))
    if not spans:
        return None
    total, (lo, hi) = 0.0, spans[0]
    for a, b in spans[1:]:
        if a > hi:
            total, lo = total + hi - lo, a
        hi = max(hi, b)
    return total + hi - lo


def _git_revision() -> str | None:
    """HEAD of the source checkout (+ `-dirty` with uncommitted changes to tracked files), if any."""
    from unilact.eval.provenance import code_record

    code = code_record()
    return None if code["commit"] is None else code["commit"] + ("-dirty" if code["dirty"] else "")


# ---------------------------------------------------------------- the stages


def build_study(
    out: str | Path, cfg: Config, results: str | Path | None = None, progress: bool = True, lane: int = 0
) -> Pipeline:
    """The study as pipeline stages, less every cell already finished in `results` (default `out`)
    and every stage that only finished cells need; `p.units` groups them for lanes. `lane`: which
    of study.lanes processes this is (its status file; lane 0 is the one started by hand)."""
    from unilact.data.cache import build_cache
    from unilact.eval.latent_transfer import export_transfer
    from unilact.eval.oracle_plan import export_oracle_plan
    from unilact.pipeline import evaluate_stage
    from unilact.sim.collect import collect
    from unilact.train.stage2 import pretrain
    from unilact.train.stage3 import finetune

    cfg, out = study_config(cfg), Path(out)
    results = Path(results) if results else out
    check_results_folder(out, results)
    status = "pipeline.json" if lane == 0 else f"pipeline-lane{lane}.json"
    data, p = out / "data", Pipeline(out, cfg, progress, status=status, unchecked=("study.lanes",))
    finished = finished_cells(results, cfg, study_cells(cfg))
    todo = [c for c in study_cells(cfg) if c not in finished]
    if todo:  # the cache once, before any lane's stage reads it
        p.add("collect", lambda: collect(cfg.collect, data, resume=True, progress=progress))
        p.add("cache", lambda: build_cache(data, None, cfg.data, progress=progress))
        p.units.append(Unit("data", ["collect", "cache"]))
    modes = list(dict.fromkeys(c.lam_mode for c in todo if c.lam_mode))
    lams = add_lam_stages(p, data, cfg, modes)
    p.units += [Unit(f"lam-{m}", [f"train-lam-{m}", f"label-{m}"], ["data"]) for m in modes]
    pretrained = set()
    for c in todo:
        run, cc = out / "runs" / c.name, cell_config(cfg, c)
        init = out / "runs" / f"{c.variant}-s{c.seed}" / "pretrain" if c.lam_mode else None
        stage2 = f"pretrain-{c.variant}-s{c.seed}"
        if c.lam_mode and (c.variant, c.seed) not in pretrained:
            pretrained.add((c.variant, c.seed))
            p.add(
                stage2,
                lambda c=c, i=init: pretrain(
                    lams[c.lam_mode], data, i, pretrain_config(cfg, c.variant, c.seed), progress=progress
                ),
            )
            p.add(
                f"transfer-{c.variant}-s{c.seed}",  # its latents on held-out seen and video-only tasks
                lambda c=c, i=init: export_transfer(i, results, f"{c.variant}-s{c.seed}"),
            )
            p.units.append(Unit(stage2, [stage2, f"transfer-{c.variant}-s{c.seed}"], [f"lam-{c.lam_mode}"]))
        p.add(
            f"finetune-{c.name}",
            lambda r=run, cc=cc, i=init: finetune(data, r / "finetune", cc, init=i, progress=progress),
        )
        cell_stages = [f"finetune-{c.name}"]
        if c.lam_mode:  # its actions on held-out windows from its own latents, the LAM's (oracle plan), none
            p.add(f"oracle-plan-{c.name}", lambda r=run, c=c: export_oracle_plan(r / "finetune", results, c.name))
            cell_stages.append(f"oracle-plan-{c.name}")

        def export(c=c, r=run):
            export_cell(p, r, results, c, cell_settings(cfg, c))

        if cfg.study.background_eval and cfg.study.lanes == 1:  # beside the next cell's training, in its own process
            p.add_background(f"eval-{c.name}", lambda r=run, cc=cc: eval_command(r, cc), then=export)
        else:

            def evaluate(r=run, cc=cc, export=export):
                evaluate_stage(r / "finetune", r / "eval", cc, progress, episodes=cc.eval.comparison_episodes)
                export()

            p.add(f"eval-{c.name}", evaluate)
        p.units.append(Unit(f"cell-{c.name}", [*cell_stages, f"eval-{c.name}"], [stage2 if c.lam_mode else "data"]))
    p.add("report", lambda: write_study_report(out, cfg, results), wait=True)
    return p


def run_study(p: Pipeline, results: Path | None, lane: int = 0) -> None:
    """Run the study's stages in study.lanes processes (one torch thread each when more than one).
    Lane 0 (this process, when started by hand) starts the others (`unilact study --lane K`, logs
    in DIR/logs/lane-K.log), shares the units with them, waits for them, then writes the report.
    A single lane claims its units too: `--list` tells a running unit from an interrupted one, and
    a second `unilact study` started on the same DIR by mistake never trains a unit the first is on."""
    if lane > 0:
        with p.running():
            run_lane(p, p.units, lane)
        return
    lanes = p.cfg.study.lanes
    report = [(name, fn) for name, fn in p.stages if name not in {s for u in p.units for s in u.stages}]
    left = [u for u in p.units if not unit_done(p, u)]
    procs = []
    try:
        with p.running():
            for k in range(1, lanes if len(left) > 1 else 1):  # none when one unit or none is left
                procs.append(_start_lane(p.out, results, k))
            if procs:
                threading.Thread(target=_say_when_a_lane_fails, args=(procs,), daemon=True).start()
            run_lane(p, p.units, 0, watch=lambda: _check_lanes(procs, wait=False))
            _check_lanes(procs, wait=True)
            for name, fn in report:
                p.run_stage(f"[{len(p.stages)}/{len(p.stages)}] {name}", name, fn)
    finally:
        for proc, _ in procs:
            if proc.poll() is None:  # interrupted: the other lanes stop too; their units rerun next time
                proc.terminate()
                proc.wait()


def running_notes(p: Pipeline, now: float | None = None) -> dict[str, str]:
    """{stage: what it is doing} for the stages a lane's status file marks running: for a live
    one (its unit's claim is held) the lane, the time so far and, for a training stage, its step
    and the time left at its rate so far; for one whose lane has gone, that it resumes."""
    now = time.time() if now is None else now
    unit_of = {s: u.name for u in p.units for s in u.stages}
    latest: dict[
        str, tuple[float, str]
    ] = {}  # stage -> (started, lane): a stage resumed by another lane is in both files
    for file_name, stages in p.statuses().items():
        m = re.fullmatch(r"pipeline(?:-lane(\d+))?\.json", file_name)
        if not m:
            continue
        for name, st in stages.items():
            if st.get("state") == "running" and name in unit_of and not p.done(name):
                if name not in latest or st["started"] > latest[name][0]:
                    latest[name] = (st["started"], m[1] or "0")
    notes = {}
    for name, (started, lane) in latest.items():
        if not held_elsewhere(p.out / ".locks" / f"{unit_of[name]}.lock"):
            notes[name] = "started earlier, not running now (resumes from its checkpoints)"
        else:
            notes[name] = f"running in lane {lane} for {_duration(now - started)}" + _training_note(p.out, name)
    return notes


def _training_note(out: Path, stage: str) -> str:
    """'; step S of N, about T left' from a training stage's metrics.jsonl and config.yaml."""
    m = re.fullmatch(r"(train-lam|pretrain|finetune)-(.+)", stage)
    if not m:
        return ""
    run, section = {
        "train-lam": (out / f"lam-{m[2]}", "lam_train"),
        "pretrain": (out / "runs" / m[2] / "pretrain", "pretrain"),
        "finetune": (out / "runs" / m[2] / "finetune", "finetune"),
    }[m[1]]
    metrics, config = run / "metrics.jsonl", run / "config.yaml"
    if not (metrics.is_file() and config.is_file()):
        return ""
    train = yaml.safe_load(config.read_text()).get(section, {})
    last = None
    for line in metrics.read_text().splitlines():
        row = json.loads(line) if line.strip().startswith("{") else {}
        if "train/samples_per_s" in row:
            last = row
    if last is None or "steps" not in train:
        return ""
    step, total = int(last["step"]), int(train["steps"])
    steps_per_s = last["train/samples_per_s"] / (train.get("batch_size", 1) * train.get("grad_accum", 1))
    left = (
        f", about {_duration((total - step) / steps_per_s)} left at {steps_per_s:.2f} steps/s"
        if steps_per_s > 0
        else ""
    )
    return f"; step {step:,} of {total:,}{left}"


def _start_lane(out: Path, results: Path | None, k: int) -> tuple[subprocess.Popen, Path]:
    log_path = out / "logs" / f"lane-{k}.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    cmd = [
        sys.executable,
        "-m",
        "unilact.cli",
        "study",
        "--preset",
        str(out / "config.yaml"),
        "--out",
        str(out),
        "--quiet",
        "--lane",
        str(k),
    ] + (["--results", str(results)] if results else [])
    with open(log_path, "a") as log_file:  # a resumed study keeps what the lane's earlier runs said
        proc = subprocess.Popen(
            cmd, stdout=log_file, stderr=subprocess.STDOUT, env={**os.environ, "OMP_NUM_THREADS": "1"}
        )
    print(f"lane {k}: started (log {log_path})", flush=True)
    return proc, log_path


def _say_when_a_lane_fails(procs: list[tuple[subprocess.Popen, Path]], poll_s: float = 10.0) -> None:
    """Print at once when a lane process fails; the study stops once this lane's unit is done."""
    said = set()
    while len(said) < len(procs):
        for k, (proc, log_path) in enumerate(procs, 1):
            rc = proc.poll()
            if rc is not None and k not in said:
                said.add(k)
                if rc:
                    print(
                        f"lane {k}: failed (exit {rc}, log {log_path}); the study stops once this lane's unit is done",
                        flush=True,
                    )
        time.sleep(poll_s)


def _check_lanes(procs: list[tuple[subprocess.Popen, Path]], wait: bool) -> None:
    """Raise if a lane process failed (with its log's last lines); `wait`: until all have ended."""
    for proc, log_path in procs:
        rc = proc.wait() if wait else proc.poll()
        if rc:
            tail = log_path.read_text(errors="replace").strip().splitlines()[-5:]
            raise UnilactError(
                f"study lane process failed (exit {rc}); its log {log_path} ends:\n  " + "\n  ".join(tail)
            )


def eval_command(run: Path, cfg: Config) -> list[str]:
    """`unilact eval` of a cell's policy with the cell's own config (written to run/eval-config.yaml):
    the same evaluation as in-process, as a subprocess."""
    preset = run / "eval-config.yaml"
    write_text_atomic(preset, dump_yaml(cfg))
    return [
        sys.executable,
        "-m",
        "unilact.cli",
        "eval",
        "--policy",
        str(run / "finetune"),
        "--out",
        str(run / "eval"),
        "--episodes",
        str(cfg.eval.comparison_episodes),
        "--preset",
        str(preset),
        "--quiet",
    ]


# ---------------------------------------------------------------- statistics -> study.json


def variant_label(cfg: Config, v: str) -> str:
    total, ft = cfg.pretrain.steps + cfg.finetune.steps, cfg.finetune.steps
    return {
        "unilact": "UniLACT (UniLARN latents)",
        "rgb": "RGB-only latents (Moto-style)",
        "depth": "depth-only latents",
        "unified": "unified-only latents (UniSkill-style)",
        "rgb+depth": "RGB + depth latents (alternating)",
        "none": f"no latent pretraining ({total:,} steps)",
        "none-ft": f"no latent pretraining ({ft:,} steps)",
    }[v]


def _seed_row(cell: Cell, found: dict) -> dict:
    ev = found["eval"]
    episodes = sorted({t["episodes"] for t in ev["tasks"].values()})
    return {
        "seed": cell.seed,
        "seen": ev["seen"],
        "unseen": ev["unseen"],
        "overall": ev["overall"],
        "episodes_per_task": episodes[0] if len(episodes) == 1 else episodes,
        "demos_per_task": found["record"].get("demos_per_task"),
    }


def summarize_study(cfg: Config, found: dict[Cell, dict]) -> dict:
    """study.json: per variant and budget the seeds' success and their mean with a t-interval;
    the paired comparisons; seed-to-seed σ and the detectable difference; what is missing."""
    from unilact.eval.study_stats import seed_interval

    st, cells = cfg.study, study_cells(cfg)
    variants = {}
    for v in st.variants:
        budgets = {}
        for b in st.budgets:
            rows = [_seed_row(c, found[c]) for c in cells if (c.variant, c.budget) == (v, b) and c in found]
            budgets[str(b)] = {
                "seeds": rows,
                "seeds_expected": st.seeds,
                "mean": {k: seed_interval([r[k] for r in rows]) for k in ("seen", "unseen", "overall")},
                "demos_per_task": rows[0]["demos_per_task"] if rows else None,
            }
        variants[v] = {"label": variant_label(cfg, v), "lam_mode": STUDY_VARIANTS[v], "budgets": budgets}
    missing = [dataclasses.asdict(c) for c in cells if c not in found]
    return {
        "complete": not missing,
        "cells_expected": len(cells),
        "cells_finished": len(cells) - len(missing),
        "missing": missing,
        "units": "success fractions in [0, 1]; ci95 = [lo, hi]",
        "variants": variants,
        "comparisons": comparisons(cfg, found),
        "per_task": per_task(cfg, found),
        "seed_sigma": seed_sigma(cfg, found),
        "unseen_successes": task_successes(cfg, found),
        "seen_successes": task_successes(cfg, found, seen=True),
        "lam_seed": cfg.lam_train.seed,
        "protocol": _protocol(cfg),
    }


def _seed_results(cfg: Config, found: dict, v: str, b) -> list[dict]:
    return [found[c]["eval"] for c in study_cells(cfg) if (c.variant, c.budget) == (v, b) and c in found]


def _pairs(cfg: Config) -> list[tuple[str, str]]:
    return [(a, b) for a, b in PAIRS if a in cfg.study.variants and b in cfg.study.variants]


def _family(cfg: Config, found: dict, budget) -> list[list[dict]]:
    """The comparison family of a budget: every variant's per-seed results at it (those with any), whose
    seed variance `study_stats.seed_difference` pools for a pair with a side that has no spread of its own."""
    return [rs for v in cfg.study.variants if (rs := _seed_results(cfg, found, v, budget))]


def comparisons(cfg: Config, found: dict) -> list[dict]:
    """Paired differences a - b per pair, budget and split, with 95% intervals over training seeds
    (`study_stats.seed_difference`: Welch's t on the per-seed means, each side's own seed variance;
    the variance pooled over every variant of the budget, `_family`, where a side has no spread of
    its own, `pooled`; episodes only where no variant of the budget has one, `method`), the
    detectable difference at the interval's df (`mdd`) and the seeds a side that would bring it to
    RESOLVED_MDD (not for a pooled σ); diff and ci95 are None while either side has no seed."""
    from unilact.eval.study_stats import seed_difference, seeds_needed

    rows = []
    for a, b in _pairs(cfg):
        for budget in cfg.study.budgets:
            ra, rb = _seed_results(cfg, found, a, budget), _seed_results(cfg, found, b, budget)
            family = _family(cfg, found, budget)
            for split in SPLITS:
                d = (
                    seed_difference(
                        ra, rb, seen=split == "seen", n_boot=cfg.study.n_boot, seed=cfg.study.boot_seed, family=family
                    )
                    if ra and rb
                    else None
                )
                if ra and rb and d is None:
                    continue  # no task of this split
                rows.append(
                    {
                        "a": a,
                        "b": b,
                        "budget": str(budget),
                        "split": split,
                        "diff": None if d is None else d["diff"],
                        "ci95": None if d is None else [d["lo"], d["hi"]],
                        "differs": None if d is None else d["differs"],
                        "seeds_a": len(ra),
                        "seeds_b": len(rb),
                        "method": None if d is None else d["method"],
                        "df": None if d is None else d["df"],
                        "pooled": None if d is None else d["pooled"],
                        "mdd": None if d is None else d["mdd"],
                        # at S seeds a side the Welch df of these σ, the interval's own when S_a = S_b
                        "seeds_for_10_points": seeds_needed(d["sigma_a"], RESOLVED_MDD, sigma_b=d["sigma_b"])
                        if d is not None and d["method"] == "t" and not d["pooled"]
                        else None,
                        "episodes_per_task": None if d is None else d["episodes_per_task"],
                    }
                )
    return rows


def per_task(cfg: Config, found: dict) -> dict:
    """{"A-B": {budget: {task: {"diff", "ci95"}}}}: the paired difference on each task alone."""
    from unilact.eval.study_stats import seed_difference

    out = {}
    for a, b in _pairs(cfg):
        for budget in cfg.study.budgets:
            ra, rb = _seed_results(cfg, found, a, budget), _seed_results(cfg, found, b, budget)
            if not ra or not rb:
                continue
            tasks, family = {}, _family(cfg, found, budget)
            for t in ra[0]["tasks"]:
                d = seed_difference(
                    ra, rb, tasks=[t], n_boot=min(cfg.study.n_boot, 2000), seed=cfg.study.boot_seed, family=family
                )
                tasks[t] = {"diff": d["diff"], "ci95": [d["lo"], d["hi"]], "seen": ra[0]["tasks"][t]["seen"]}
            out.setdefault(f"{a} - {b}", {})[str(budget)] = tasks
    return out


def seed_sigma(cfg: Config, found: dict) -> dict:
    """σ, the one seed-to-seed spread of the study: per variant and budget, the std over its seeds of
    its seen mean (the σ that variant's side of a Welch interval uses, docs/study.md), with its
    evaluation-noise part σ_eval and σ_train = sqrt(max(0, σ² − σ_eval²)); None below two seeds."""
    from unilact.eval.study_stats import evaluation_std

    st, out = cfg.study, {}
    for v in st.variants:
        for b in st.budgets:
            evals = [found[c]["eval"] for c in study_cells(cfg) if (c.variant, c.budget) == (v, b) and c in found]
            seen = [e["seen"] for e in evals if e.get("seen") is not None]
            noise = [x for e in evals if (x := evaluation_std(e, seen=True)) is not None]
            sigma = float(np.std(seen, ddof=1)) if len(seen) >= 2 else None
            sigma_eval = float(np.sqrt(np.mean(np.square(noise)))) if noise else None
            sigma_train = float(np.sqrt(max(0.0, sigma**2 - (sigma_eval or 0.0) ** 2))) if sigma is not None else None
            out.setdefault(v, {})[str(b)] = {
                "seeds": len(seen),
                "sigma": sigma,
                "sigma_eval": sigma_eval,
                "sigma_train": sigma_train,
            }
    return {"alpha": 0.05, "power": 0.8, "episodes_per_task": st.episodes_per_task, "variants": out}


def _protocol(cfg: Config) -> dict:
    from unilact.data.windows import held_out_count
    from unilact.sim.metaworld import resolve_tasks

    tasks = resolve_tasks(cfg.collect.tasks)
    seen = [t for t in tasks if t in resolve_tasks(cfg.collect.seen_tasks)]
    demos = round(cfg.collect.demo_fraction * cfg.collect.episodes_per_task)
    held = held_out_count(demos, cfg.data.holdout)
    return {
        "tasks": tasks,
        "seen_tasks": seen,
        "unseen_tasks": [t for t in tasks if t not in seen],
        "pool_episodes_per_task": cfg.collect.episodes_per_task,
        "demos_per_seen_task": demos,
        "held_out_demos_per_seen_task": held,
        "training_demos_per_seen_task": demos - held,
        "eval_episodes_per_task": cfg.study.episodes_per_task,
        "eval_seed": cfg.eval.seed,
        "seeds": cfg.study.seeds,
        "budgets": [str(b) for b in cfg.study.budgets],
        "steps": {"lam": cfg.lam_train.steps, "pretrain": cfg.pretrain.steps, "finetune": cfg.finetune.steps},
    }


# ---------------------------------------------------------------- report.md and plots


def write_study_report(out: Path, cfg: Config, results: Path | None = None) -> Path:
    """report.md, study.json, success_vs_demos.png, per_task.png and the study's config.yaml from
    every finished cell in `results` (default `out`), into `out` and `results`; missing cells are
    listed as missing."""
    out = Path(out)
    results = Path(results) if results else out
    found = finished_cells(results, cfg, study_cells(cfg))
    summary = summarize_study(cfg, found)
    times = stage_times(out, results)
    summary["stage_seconds"] = {k: v["seconds"] for k, v in times.items()}
    summary["stage_cpus"] = {k: v.get("cpu") for k, v in times.items()}  # None: recorded before CPUs were
    summary["stage_resumed"] = sorted(k for k, v in times.items() if v.get("resumed"))  # seconds: the last run's part
    summary["busy_wall_seconds"] = busy_wall_seconds(times)
    summary["latent_transfer"] = load_transfers(results)
    summary["oracle_plan"] = load_oracle_plans(results)
    text = study_markdown(cfg, summary)
    for folder in dict.fromkeys([out, results]):
        folder.mkdir(parents=True, exist_ok=True)
        write_text_atomic(folder / "config.yaml", dump_yaml(cfg))  # `--preset R/config.yaml --report-only` redoes it
        write_json_atomic(folder / "study.json", summary)
        plot_success_vs_demos(cfg, summary, folder / "success_vs_demos.png")
        plot_per_task(cfg, summary, folder / "per_task.png")
        write_text_atomic(folder / "report.md", text)
    return out / "report.md"


def stage_times(out: Path, results: Path) -> dict:
    """{stage: {"seconds", "finished"}}: results/stages.json (earlier runs of the study) updated with
    the stages finished in `out` (this one)."""
    now = _done_times(out)
    return _merge_stage_times(results, now) if now or (results / "stages.json").is_file() else {}


def _budget_label(summary: dict, budget: str) -> str:
    """`10`, or `all (42)` with the number of training demos per seen task a finished cell used."""
    if budget != "all":
        return budget
    for v in summary["variants"].values():
        demos = v["budgets"][budget]["demos_per_task"]
        if demos:
            counts = sorted(set(demos.values()))
            return f"all ({counts[0] if len(counts) == 1 else f'{counts[0]}–{counts[-1]}'})"
    return f"all (≈ {summary['protocol']['training_demos_per_seen_task']})"


# An interval that contains 0 reads "no difference" only where it excludes every difference of this size
# (points / 100) and the comparison would have found one 80% of the time; otherwise it is not resolved.
RESOLVED_MDD = 0.10


def _resolved(row: dict) -> bool:
    """Whether a comparison whose interval contains 0 says "no difference" (its MDD under RESOLVED_MDD
    and its interval inside ±RESOLVED_MDD) rather than "not resolved" (either larger, or no MDD:
    intervals over episodes only)."""
    lo, hi = row["ci95"]
    return row.get("mdd") is not None and row["mdd"] < RESOLVED_MDD and -RESOLVED_MDD < lo and hi < RESOLVED_MDD


def _difference(row: dict) -> str:
    if row["diff"] is None:
        return "missing"
    lo, hi = row["ci95"]
    text = f"{100 * row['diff']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]" + (", σ pooled" if row.get("pooled") else "")
    return text if row["differs"] else f"{text}, {'no difference' if _resolved(row) else 'not resolved'}"


def verdict(cfg: Config, summary: dict) -> str:
    """One sentence from the paired intervals alone: a difference whose interval contains 0 is
    no difference; a partial study says so first."""
    rows = [r for r in summary["comparisons"] if r["diff"] is not None]
    seeds = sorted({n for r in rows for n in (r["seeds_a"], r["seeds_b"])})
    scale = (
        f"{_span(seeds) if seeds else cfg.study.seeds} policy seed{'' if seeds == [1] else 's'} per side × "
        f"{cfg.study.episodes_per_task} episodes per task"
    )
    if _episodes_only(rows):
        scale += (
            "; where no variant of the budget has a seed spread to pool (one seed each, or every seed at "
            "0% or 100%, as on tasks no policy solves), its interval covers evaluation noise only, not the "
            "spread between training seeds"
        )
    lead = (
        ""
        if summary["complete"]
        else (f"Partial results ({summary['cells_finished']} of {summary['cells_expected']} cells), so provisional: ")
    )
    if not rows:
        return lead + "no comparison has results on both sides yet, so nothing can be concluded."
    subject = "unilact" if any(r["a"] == "unilact" for r in rows) else None
    mine = [r for r in rows if subject is None or r["a"] == subject]
    who = variant_label(cfg, subject) if subject else "no variant"
    against = _and(list(dict.fromkeys(variant_label(cfg, r["b"]) for r in mine)))

    others = {r["b"] for r in mine}

    def clause(direction: str, picked: list[dict]) -> str:
        # one item per (split, budget): "each of the other 3 variants" when it holds against all of them
        by_case: dict[tuple, list[dict]] = {}
        for r in picked:
            by_case.setdefault((r["split"], r["budget"]), []).append(r)
        merged: dict[tuple, list[str]] = {}  # the same variants on the same split: one item, its budgets joined
        for (split, budget), rs in by_case.items():
            whom = (
                f"each of the other {len(others)} variants"
                if len(rs) > 1 and {r["b"] for r in rs} == others
                else _and([variant_label(cfg, r["b"]) for r in rs])
            )
            diffs = list(dict.fromkeys(_difference(r) for r in rs))
            if len(diffs) == 1:
                amount = f"{diffs[0]} points" + (" against each" if len(rs) > 1 else "")
            else:
                amount = "; ".join(f"{_difference(r)} points against {variant_label(cfg, r['b'])}" for r in rs)
            merged.setdefault((whom, split), []).append(f"{_demos(budget)} ({amount})")
        return f"{direction} " + "; ".join(
            f"{whom} on {split} tasks at " + " and at ".join(ats) for (whom, split), ats in merged.items()
        )

    better = [r for r in mine if r["differs"] and r["diff"] > 0]
    worse = [r for r in mine if r["differs"] and r["diff"] < 0]
    level = [r for r in mine if not r["differs"]]
    unresolved = sum(not _resolved(r) for r in level)
    if unresolved == len(level):
        how = "none of them resolved" if len(level) > 1 else "not resolved"
    else:
        how = f"{unresolved} of them not resolved" if unresolved else "each resolved"
    how += (
        f" (an interval reaching ±{100 * RESOLVED_MDD:.0f} points or a detectable difference of "
        f"{100 * RESOLVED_MDD:.0f} points or more: a difference that large is not ruled out)"
        if unresolved
        else f" (within ±{100 * RESOLVED_MDD:.0f} points, a detectable difference under {100 * RESOLVED_MDD:.0f})"
    )
    if not better and not worse:
        return (
            f"{lead}{who} is not shown to differ from {against} at this scale ({scale}): every one of its "
            f"{len(mine)} paired 95% intervals (seen and unseen tasks, every demo budget) contains 0, {how}."
        )
    parts = ([clause("above", better)] if better else []) + ([clause("below", worse)] if worse else [])
    tail = (
        f", and is not shown to differ in its other {len(level)} comparisons (intervals contain 0, {how})"
        if level
        else ""
    )
    return f"{lead}{who} is {', and '.join(parts)}{tail} ({scale})."


def _episodes_only(comparisons: list[dict]) -> bool:
    """Whether a finished comparison fell back to the episodes: no variant of its budget with a seed
    spread to pool (one seed each, or every seed at 0% or 100%), so its interval covers
    evaluation noise only (`study_stats.COVERS["episodes"]`; rows without `method` predate it)."""
    return any(
        (r.get("method") or ("episodes" if r["seeds_a"] + r["seeds_b"] < 3 else "t")) == "episodes"
        for r in comparisons
        if r["diff"] is not None
    )


def _span(ns: list[int]) -> str:
    return str(ns[0]) if ns[0] == ns[-1] else f"{ns[0]}–{ns[-1]}"


def _demos(budget: str) -> str:
    return "1 demo per task" if str(budget) == "1" else f"{budget} demos per task"


def _and(items: list[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def study_markdown(cfg: Config, s: dict) -> str:
    """The report's text (tables from study.json's content)."""
    status = "complete" if s["complete"] else f"PARTIAL: {s['cells_finished']} of {s['cells_expected']} cells"
    lines = [f"# Study: does depth-aware latent pretraining help? ({status})", ""]
    if not s["complete"]:
        lines += [
            f"**Partial results: {len(s['missing'])} of {s['cells_expected']} (variant, budget, seed) cells are "
            "missing** (listed at the end); means, intervals and the verdict cover the finished cells only.",
            "",
        ]
    lines += [f"**Verdict.** {verdict(cfg, s)}", ""]
    lines += [f"- {line}" for line in budget_verdicts(cfg, s)] + [""]
    lines += _protocol_lines(cfg, s) + _success_lines(cfg, s) + _comparison_lines(cfg, s) + _sigma_lines(cfg, s)
    lines += _task_lines(cfg, s, seen=True) + _task_lines(cfg, s)
    lines += transfer_markdown(s.get("latent_transfer") or {}, {v: variant_label(cfg, v) for v in cfg.study.variants})
    lines += oracle_plan_markdown(s.get("oracle_plan") or {})
    lines += [
        "## Plots",
        "",
        "![success vs demos per task](success_vs_demos.png)",
        "",
        "![per-task paired differences](per_task.png)",
        "",
    ]
    lines += _cost_lines(cfg, s) + _missing_lines(s)
    return "\n".join(lines) + "\n"


def budget_verdicts(cfg: Config, s: dict) -> list[str]:
    """One sentence per demo budget from the comparison it rests on: UniLACT against no latents at
    the same total steps (else the first pair the study runs), on seen and on unseen tasks."""
    pairs = _pairs(cfg)
    if not pairs:
        return []
    a, b = ("unilact", "none") if ("unilact", "none") in pairs else pairs[0]
    rows = {(r["budget"], r["split"]): r for r in s["comparisons"] if (r["a"], r["b"]) == (a, b)}
    out = []
    for budget in (str(x) for x in cfg.study.budgets):
        parts, missing = [], []
        for split in SPLITS:
            r = rows.get((budget, split))
            if r is None or r["diff"] is None:
                missing.append(split)
                continue
            word = (
                ("better" if r["diff"] > 0 else "worse")
                if r["differs"]
                else "no different"
                if _resolved(r)
                else "not resolved"
            )
            lo, hi = r["ci95"]
            mdd = f"; MDD {100 * r['mdd']:.1f} points" if r.get("mdd") is not None and not r["differs"] else ""
            parts.append(
                f"{word} on {split} tasks ({100 * r['diff']:+.1f} points [{100 * lo:+.1f}, {100 * hi:+.1f}]{mdd})"
            )
        head = f"At {_budget_label(s, budget)} demos per seen task, {variant_label(cfg, a)} against {variant_label(cfg, b)}"
        if not parts:
            out.append(f"{head}: not measured yet.")
            continue
        rest = f"; {' and '.join(missing)} tasks not measured yet" if missing else ""
        out.append(f"{head}: {'; '.join(parts)}{rest}.")
    return out


def task_successes(cfg: Config, found: dict, seen: bool = False) -> dict:
    """{variant: {budget: {seed: {task: [successes, episodes]}}}} on the unseen tasks (`seen`: the seen ones)."""
    out: dict = {}
    for c, f in found.items():
        tasks = {t: [r["successes"], r["episodes"]] for t, r in f["eval"]["tasks"].items() if r["seen"] == seen}
        out.setdefault(c.variant, {}).setdefault(str(c.budget), {})[str(c.seed)] = tasks
    return out


def _task_lines(cfg: Config, s: dict, seen: bool = False) -> list[str]:
    table = s.get("seen_successes" if seen else "unseen_successes") or {}
    tasks = list(dict.fromkeys(t for v in table.values() for b in v.values() for r in b.values() for t in r))
    lines = (
        [
            "## Seen tasks: successes per policy",
            "",
            "Successes of the evaluation episodes on each task with action-labelled demos.",
            "",
        ]
        if seen
        else [
            "## Unseen tasks: successes per policy",
            "",
            "Successes of the evaluation episodes on each task that had action-free video only (no policy "
            "saw an action on it).",
            "",
        ]
    )
    if not tasks:
        return [*lines, "No finished cell yet.", ""]
    lines += [f"| variant | demos per task | seed | {' | '.join(tasks)} |", "|---|---|---|" + "---|" * len(tasks)]
    for v in cfg.study.variants:
        for b in (str(x) for x in cfg.study.budgets):
            for seed, row in sorted(table.get(v, {}).get(b, {}).items()):
                cells = " | ".join(f"{row[t][0]}/{row[t][1]}" if t in row else "–" for t in tasks)
                lines.append(f"| {variant_label(cfg, v)} | {_budget_label(s, b)} | {seed} | {cells} |")
    return [*lines, ""]


def _protocol_lines(cfg: Config, s: dict) -> list[str]:
    pr = s["protocol"]
    budgets = ", ".join(_budget_label(s, b) for b in pr["budgets"])
    return [
        "## Protocol and scale",
        "",
        f"- Dataset: the study's own, {pr['pool_episodes_per_task']} scripted-expert episodes of each of "
        f"{len(pr['tasks'])} tasks ({cfg.collect.camera} camera, {cfg.collect.resolution} px RGB-D, cached at "
        f"{cfg.data.resolution} px). Seen tasks ({', '.join(pr['seen_tasks']) or 'none'}): "
        f"{pr['demos_per_seen_task']} action-labelled demos each, {pr['held_out_demos_per_seen_task']} of them held "
        f"out of every stage ({cfg.data.holdout:.0%} of each task's demos and videos, split seed "
        f"{cfg.data.split_seed}); unseen tasks ({', '.join(pr['unseen_tasks']) or 'none'}): action-free video only.",
        f"- Demo budgets per seen task: {budgets} (`finetune.demos_per_task`): nested subsets of the training demos, "
        "the same for every variant and seed; the held-out episodes never change. The demos a budget leaves out "
        "are still non-held-out frames that stages 1–2 use as action-free video.",
        f"- One LAM per latent mode, trained once ({pr['steps']['lam']:,} steps, seed {s['lam_seed']}, fixed for "
        "every policy seed) on every non-held-out episode, video and demo frames, without actions.",
        "- What the seeds cover: each policy seed draws its stage-2 and stage-3 training, and its evaluation "
        "noise is inside its mean, so the intervals over seeds cover those. They do not cover the LAM or the "
        "data: one LAM per mode and one draw of the collected episodes, held-out split and budget demos serve "
        "every seed, so a LAM trained with another seed, or another demo draw, could move every seed of a "
        "variant together.",
        f"- Policy seeds 0–{cfg.study.seeds - 1} (stage-2 and stage-3 seeds). Pretrained variants: "
        f"{pr['steps']['pretrain']:,} steps of latent pretraining (once per seed, whatever the budget) + "
        f"{pr['steps']['finetune']:,} of fine-tuning; "
        + ", ".join(f"`{v}` = {variant_label(cfg, v)}" for v in cfg.study.variants if STUDY_VARIANTS[v] is None)
        + " (fine-tuned from scratch).",
        f"- Evaluation: {pr['eval_episodes_per_task']} episodes per task on layout seeds disjoint from collection "
        f"(eval.seed {pr['eval_seed']}), the same layouts for every policy (paired), {cfg.eval.max_steps}-step "
        "limit, success = the env's success flag. All settings: `config.yaml`; every cell's own in "
        "`cells/<cell>/`.",
        f"- {policy_head_line(dataclasses.asdict(cfg.policy))}",
        "",
    ]


def _success_lines(cfg: Config, s: dict) -> list[str]:
    lines = [
        "## Success rates (%)",
        "",
        "Mean over policy seeds of the mean over tasks; in brackets the 95% Student-t interval over seeds, "
        "mean ± t(0.975, S−1) · sd / √S, cut to [0, 100] (at two or three seeds it can pass either end); "
        "then each seed's own seen mean.",
        "",
        "| variant | demos per task | seeds | seen | unseen | overall | seen per seed |",
        "|---|---|---|---|---|---|---|",
    ]
    for entry in s["variants"].values():
        for b, cell in entry["budgets"].items():
            m = cell["mean"]
            per_seed = ", ".join(f"{_pct(r['seen'])} (s{r['seed']})" for r in cell["seeds"]) or "–"
            lines.append(
                f"| {entry['label']} | {_budget_label(s, b)} | {len(cell['seeds'])} of {cell['seeds_expected']} "
                f"| {_interval(m['seen'], cut=True)} | {_interval(m['unseen'], cut=True)} "
                f"| {_interval(m['overall'], cut=True)} | {per_seed} |"
            )
    return [*lines, ""]


def _comparison_lines(cfg: Config, s: dict) -> list[str]:
    lines = [
        "## Paired differences (percentage points)",
        "",
        "a − b of the mean over tasks of the per-task success rate (each variant averaged over its seeds), "
        "with its 95% interval over training seeds: Welch's t on the per-seed means (each seed's mean over the "
        "same layout seeds, so the layouts' own difficulty cancels and each seed's evaluation noise is inside its "
        "term), each side with its own seed variance (σ, next section) and the Welch–Satterthwaite degrees of "
        "freedom (df); a variance pooled over the variants of a budget would assume they spread alike, and its "
        "intervals lose their coverage when they do not (`experiments/study-intervals`). MDD: the smallest "
        "true difference the same test finds 80% of the time at α = 0.05, at the interval's own σ and df "
        "(δ · se, δ the noncentrality at which Student's t at that df reaches that power); then the seeds a "
        "side at which the same σ would bring it to "
        f"{100 * RESOLVED_MDD:.0f} points. An interval that contains 0 reads **no difference** where it lies "
        f"within ±{100 * RESOLVED_MDD:.0f} points and its MDD is under {100 * RESOLVED_MDD:.0f}, and **not "
        "resolved** otherwise: a difference that large is not ruled out.",
        "",
        f"Coverage: {COVERS['t']}.",
        "",
        "| a − b | demos per task | seen | unseen | df (seen) | MDD (seen) | seeds a side for a 10-point MDD |",
        "|---|---|---|---|---|---|---|",
    ]
    done = [r for r in s["comparisons"] if r["diff"] is not None]
    if any(r.get("pooled") for r in done):
        lines[4] = lines[4][:-1] + f"; rows marked σ pooled: {COVERS['pooled']}."
    if _episodes_only(s["comparisons"]):
        lines[4] = (
            lines[4][:-1] + f"; where no variant of the budget has a seed spread (one seed each, or every "
            f"seed at 0% or 100%), {COVERS['episodes']} (the paired bootstrap over episodes, "
            f"{cfg.study.n_boot:,} replicates): that interval says nothing yet about another training seed."
        )
    rows = {(r["a"], r["b"], r["budget"], r["split"]): r for r in s["comparisons"]}
    for a, b in _pairs(cfg):
        for budget in (str(x) for x in cfg.study.budgets):
            cells = [
                _difference(rows[(a, b, budget, sp)]) if (a, b, budget, sp) in rows else "– (no task)" for sp in SPLITS
            ]
            seen = rows.get((a, b, budget, "seen")) or {}
            power = [
                f"{seen['df']:.1f}" if seen.get("df") is not None else "–",
                _pct(seen.get("mdd")),
                str(seen.get("seeds_for_10_points") or "–"),
            ]
            lines.append(
                f"| {variant_label(cfg, a)} − {variant_label(cfg, b)} | {_budget_label(s, budget)} | "
                f"{cells[0]} | {cells[1]} | {' | '.join(power)} |"
            )
    return [*lines, ""]


def _sigma_lines(cfg: Config, s: dict) -> list[str]:
    sg = s["seed_sigma"]
    lines = [
        "## Seed-to-seed variation",
        "",
        "σ, the one seed-to-seed spread of this report: the std over a variant's seeds of its seen mean at one "
        "demo budget (training seed and evaluation noise), each variant and budget its own; it is that side's σ "
        "in the seen intervals and MDD above. σ_eval: evaluation noise alone, sqrt(Σ_t p_t(1 − p_t)/n) / K over "
        f"the K seen tasks at n = {sg['episodes_per_task']} episodes (root mean square over the seeds); σ_train = "
        "sqrt(max(0, σ² − σ_eval²)), the training-seed part.",
        "",
        "| variant | demos per task | seeds | σ (points) | σ_eval | σ_train |",
        "|---|---|---|---|---|---|",
    ]
    for v, budgets in sg["variants"].items():
        for b, row in budgets.items():
            lines.append(
                f"| {variant_label(cfg, v)} | {_budget_label(s, b)} | {row['seeds']} | {_pct(row['sigma'])} | "
                f"{_pct(row['sigma_eval'])} | {_pct(row['sigma_train'])} |"
            )
    return [*lines, ""]


def stage_kind(name: str) -> str:
    """`finetune-none-ft-10demos-s2` -> `finetune none-ft`, `eval-…` -> `eval`, `pretrain-rgb-s1` -> `pretrain rgb`,
    `oracle-plan-rgb-10demos-s0` -> `oracle-plan`, `transfer-unilact-s1` -> `transfer` (the diagnostics)."""
    m = re.match(r"(finetune|eval|oracle-plan)-(.+)-\w+demos-s\d+$", name)
    if m:
        return m[1] if m[1] != "finetune" else f"finetune {m[2]}"
    if re.match(r"transfer-.+-s\d+$", name):
        return "transfer"
    m = re.match(r"pretrain-(.+)-s\d+$", name)
    return f"pretrain {m[1]}" if m else name


def _cost_lines(cfg: Config, s: dict) -> list[str]:
    seconds = s["stage_seconds"]
    if not seconds:
        return ["## What it cost", "", "No stage time recorded yet.", ""]
    cpus = s.get("stage_cpus") or {}
    named = sorted({c for c in cpus.values() if c})
    several = len(set(cpus.get(name) for name in seconds)) > 1  # stages ran on more than one CPU (or unrecorded)
    resumed = set(s.get("stage_resumed") or [])
    kinds: dict[str, list[float]] = {}  # kind -> seconds of its uninterrupted runs
    parts: dict[str, list[float]] = {}  # kind -> seconds of its resumed runs' last part
    for name, sec in seconds.items():
        kind = stage_kind(name)
        kind = f"{kind} ({cpus.get(name) or 'CPU not recorded'})" if several else kind
        kinds.setdefault(kind, [])
        (parts.setdefault(kind, []) if name in resumed else kinds[kind]).append(sec)
    total, busy = sum(seconds.values()), s.get("busy_wall_seconds")
    where = (
        f"on {named[0]}"
        if named and not several
        else "on the CPUs named in the table"
        if several
        else "(their CPU not recorded)"
    )
    so_far = "" if s["complete"] else " so far"
    clock = (
        f" On the clock the study has taken **{_duration(busy)}**{so_far} (the time during which at least one "
        "stage ran: stages in other lanes, or an evaluation in the background, overlap, and the gaps "
        "between runs of the study do not count)."
        if busy
        else ""
    )
    lines = [
        "## What it cost",
        "",
        f"Wall time of the stages {where}: **{_duration(total)}** summed over the "
        f"{len(seconds)} stages recorded (across runs of the study `stages.json` keeps each stage's last run, so "
        f"a stage re-run by a later run, e.g. the LAMs needed again by unfinished cells, counts once).{clock}",
        "",
        "| stage | runs | min per run | min in all |",
        "|---|---|---|---|",
    ]
    for kind, secs in kinds.items():
        part = parts.get(kind, [])
        runs = f"{len(secs)}" + (f" (+{len(part)} resumed)" if part else "")
        per_run = f"{np.mean(secs) / 60:.1f}" if secs else "–"
        lines.append(f"| {kind} | {runs} | {per_run} | {(sum(secs) + sum(part)) / 60:.1f} |")
    lines.append("")
    if resumed:
        n = len(resumed & set(seconds))
        lines += [
            f"{n} {'stage was' if n == 1 else 'stages were'} stopped and resumed from checkpoints by a later run "
            "(`resumed` in the table): only that run's part of the time was recorded, so the sums undercount "
            "it and the per-run means leave it out.",
            "",
        ]
    if s["missing"] and kinds.get("eval") and not several:  # means over one CPU only
        mean = {k: float(np.mean(v)) for k, v in kinds.items() if v}
        unknown = sorted({m["variant"] for m in s["missing"] if f"finetune {m['variant']}" not in mean})
        counted = [m for m in s["missing"] if m["variant"] not in unknown]
        train = [mean[f"finetune {m['variant']}"] for m in counted]
        if cfg.study.lanes > 1:  # each lane runs its cells' evaluations itself
            left = (sum(train) + mean["eval"] * len(train)) / cfg.study.lanes
            how = f"on {cfg.study.lanes} lanes"
        elif cfg.study.background_eval:  # each evaluation overlaps the next cell's fine-tuning
            left, how = sum(max(t, mean["eval"]) for t in train), "with the evaluations in the background"
        else:
            left, how = sum(train) + mean["eval"] * len(train), "one stage at a time"
        besides = (
            f", besides the {len(s['missing']) - len(counted)} cells of {', '.join(unknown)}, whose fine-tuning "
            "has no uninterrupted run timed yet"
            if unknown
            else ""
        )
        lines += [
            f"At these means the {len(counted)} missing cells need about {_duration(left)} more of "
            f"fine-tuning and evaluation, {how}{besides} (plus the pretraining they need; a new checkout also "
            "redoes the collection, LAMs and labels).",
            "",
        ]
    return lines


def _duration(seconds: float) -> str:
    return f"{seconds / 60:.1f} min" if seconds < 3600 else f"{seconds / 3600:.1f} h ({seconds / 60:.0f} min)"


def _missing_lines(s: dict) -> list[str]:
    if not s["missing"]:
        return ["Every (variant, budget, seed) cell finished.", ""]
    lines = [f"## Missing cells ({len(s['missing'])} of {s['cells_expected']})", ""]
    return lines + [f"- {m['variant']}, {_demos(m['budget'])}, seed {m['seed']}" for m in s["missing"]] + [""]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _demos_x(s: dict, budget: str) -> float:
    """x of a budget: the mean over tasks of the demos its finished cells used, else the cap."""
    for v in s["variants"].values():
        demos = v["budgets"][budget]["demos_per_task"]
        if demos:
            return float(np.mean(list(demos.values())))
    return float(budget) if budget != "all" else float(s["protocol"]["training_demos_per_seen_task"])


def plot_success_vs_demos(cfg: Config, s: dict, path: Path) -> None:
    """Success (seen / unseen / overall) vs demos per seen task, one line per variant, the
    t-interval over seeds as a band; missing cells are gaps."""
    plt = _plt()
    budgets = [str(b) for b in cfg.study.budgets]
    x = np.array([_demos_x(s, b) for b in budgets])
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4), sharey=True)
    for ax, split in zip(axes, ("seen", "unseen", "overall"), strict=True):
        for entry in s["variants"].values():
            m = [entry["budgets"][b]["mean"][split] for b in budgets]
            y = np.array([np.nan if r["mean"] is None else 100 * r["mean"] for r in m])
            lo = np.array([np.nan if r["lo"] is None else 100 * r["lo"] for r in m])
            hi = np.array([np.nan if r["hi"] is None else 100 * r["hi"] for r in m])
            (line,) = ax.plot(x, y, "o-", label=entry["label"])
            ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.2, linewidth=0)
        ax.set_title(f"{'all' if split == 'overall' else split} tasks")
        ax.set_ylim(-5, 105)
        ax.set_xlabel("demos per seen task")
        ax.set_xticks(x, [_budget_label(s, b) for b in budgets])
    axes[0].set_ylabel("success % (mean over seeds, 95% t-band)")
    axes[0].legend(fontsize=7)
    if not s["complete"]:
        fig.suptitle(f"PARTIAL: {s['cells_finished']} of {s['cells_expected']} cells", color="red")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_per_task(cfg: Config, s: dict, path: Path) -> None:
    """Per-task paired differences (points, 95% bars over training seeds), one panel per budget, one colour per pair."""
    plt = _plt()
    budgets = [str(b) for b in cfg.study.budgets]
    tasks = s["protocol"]["seen_tasks"] + s["protocol"]["unseen_tasks"]
    fig, axes = plt.subplots(len(budgets), 1, figsize=(max(7, 0.9 * len(tasks)), 2.8 * len(budgets)), squeeze=False)
    pairs = list(s["per_task"])
    for ax, budget in zip(axes[:, 0], budgets, strict=True):
        for k, pair in enumerate(pairs):
            rows = s["per_task"][pair].get(budget, {})
            xs = [i + (k - (len(pairs) - 1) / 2) * 0.12 for i, t in enumerate(tasks) if t in rows]
            d = np.array([100 * rows[t]["diff"] for t in tasks if t in rows])
            ci = np.array([[100 * rows[t]["ci95"][0], 100 * rows[t]["ci95"][1]] for t in tasks if t in rows]).reshape(
                -1, 2
            )
            a, b = pair.split(" - ")
            ax.errorbar(
                xs,
                d,
                yerr=np.clip([d - ci[:, 0], ci[:, 1] - d], 0, None),
                fmt="o",
                ms=4,
                capsize=2,
                label=f"{variant_label(cfg, a)} − {variant_label(cfg, b)}",
            )
        ax.axhline(0, color="grey", linewidth=0.8)
        ax.axvline(len(s["protocol"]["seen_tasks"]) - 0.5, color="grey", linestyle=":", linewidth=0.8)
        ax.set_xticks(range(len(tasks)), [t.removesuffix("-v3") for t in tasks], rotation=30, ha="right", fontsize=7)
        ax.set_ylabel("difference (points)")
        ax.set_title(f"{_demos(_budget_label(s, budget))} (left of the dotted line: seen tasks)", fontsize=9)
    if pairs:
        axes[0, 0].legend(fontsize=7)
    else:
        axes[0, 0].text(0.5, 0.5, "no pair with results on both sides yet", ha="center", transform=axes[0, 0].transAxes)
    if not s["complete"]:
        fig.suptitle(f"PARTIAL: {s['cells_finished']} of {s['cells_expected']} cells", color="red")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
