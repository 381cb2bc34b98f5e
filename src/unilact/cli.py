"""The `unilact` command: a thin layer over library functions (docs/design.md, "Command line").

Each sub-command takes `--preset NAME` (a YAML in configs/) and dotted overrides such as
`collect.action_noise_std=0.1`; flags like `--episodes-per-task` are shorthands for overrides.
Errors of ours print as one line and exit 2; Ctrl-C exits 130.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import sys

from unilact.errors import UnilactError


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="cpu", help="preset name in configs/ or a YAML path (default: cpu)")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="dotted config overrides, e.g. collect.seed=3")


def _load(args, flags: dict[str, object]):
    from unilact.config import load_config

    extra = [f"{k}={json.dumps(v)}" for k, v in flags.items() if v is not None]
    return load_config(args.preset, list(args.overrides) + extra)


def cmd_collect(args) -> int:
    from unilact.sim.collect import collect

    cfg = _load(
        args,
        {
            "collect.tasks": args.tasks,
            "collect.episodes_per_task": args.episodes_per_task,
            "collect.workers": args.workers,
            "collect.seed": args.seed,
            "collect.camera": args.camera,
            "collect.resolution": args.resolution,
        },
    ).collect
    summary = collect(cfg, args.out, resume=args.resume, progress=not args.quiet)
    if summary.get("already_complete"):
        print(f"{args.out}: already complete ({summary['episodes']} episodes); nothing to do")
        return 0
    run = summary["this_run"]
    print(
        f"{args.out}: {summary['episodes']}/{summary['requested']} episodes, {summary['frames']} frames; "
        f"{summary['failed_attempts']} failed attempts dropped, {summary['gave_up']} slots given up"
    )
    for task, t in summary["per_task"].items():
        print(
            f"  {task:26s} {t['episodes']:4d} ep ({t['demo']} demo, {t['video']} video), {t['failed_attempts']} failed attempts"
        )
    if run["steps_per_s"]:
        print(
            f"  this run: {run['env_steps']} env steps in {run['wall_s']} s = {run['steps_per_s']} steps/s "
            f"({run['steps_per_s_per_worker']} per worker x {run['workers']}); peak RSS main "
            f"{run['peak_rss_mb_main']} MB, largest child process {run['peak_rss_mb_largest_child']} MB"
        )
    return 0


def cmd_validate(args) -> int:
    from unilact.data.validate import format_summary, validate_dataset

    summary, problems = validate_dataset(args.path)
    if problems:
        print(f"{args.path}: {len(problems)} problem(s)")
        for p in problems:
            print(f"  - {p}")
        return 1
    print(format_summary(summary))
    if args.contact_sheet:
        from unilact.data.sources import open_dataset
        from unilact.data.viz import contact_sheet

        print(f"  contact sheet: {contact_sheet(open_dataset(args.path), args.contact_sheet)}")
    return 0


def cmd_cache(args) -> int:
    from unilact.data.cache import build_cache

    cfg = _load(args, {"data.resolution": args.resolution}).data
    cache = build_cache(args.dataset, args.out, cfg, progress=not args.quiet)
    print(cache.describe())
    return 0


def cmd_depth(args) -> int:
    from unilact.data.depth_fill import fill_depth

    s = fill_depth(
        args.dataset, args.model, args.out, batch_size=args.batch_size, device=args.device, progress=not args.quiet
    )
    kind = "metric" if s["is_metric"] else "relative (normalised per frame downstream)"
    print(
        f"{s['out']}: {s['episodes']} episodes, {s['frames']} frames with {kind} depth "
        f"in {s['seconds']:.1f} s ({s['frames_per_s']:.1f} frames/s)"
    )
    return 0


def cmd_train_lam(args) -> int:
    from unilact.train.stage1 import train_lam

    cfg = _load(args, {"lam.mode": args.mode, "lam_train.steps": args.steps})
    run = train_lam(args.dataset, args.out, cfg, progress=not args.quiet)
    report = run / "lam_report.md"
    print(f"{run}: stage-1 model in model.safetensors; report {report if report.exists() else '(not written)'}")
    return 0


def cmd_lam_report(args) -> int:
    from unilact.train.stage1 import report_lam

    print(f"{report_lam(args.lam, progress=not args.quiet)}: rewritten")
    return 0


def cmd_label(args) -> int:
    from unilact.train.stage1 import label_dataset

    cache = label_dataset(
        args.lam, args.dataset, batch_size=args.batch_size, progress=not args.quiet, label_set=args.name
    )
    print(cache.describe())
    return 0


def cmd_pretrain(args) -> int:
    from unilact.train.stage2 import pretrain

    cfg = _load(args, {"pretrain.steps": args.steps, "policy.task": args.task})
    run = pretrain(args.lam, args.dataset, args.out, cfg, progress=not args.quiet)
    print(f"{run}: stage-2 policy in model.safetensors (metrics in metrics.jsonl)")
    return 0


def cmd_finetune(args) -> int:
    from unilact.train.stage3 import finetune

    cfg = _load(args, {"finetune.steps": args.steps})
    run = finetune(args.dataset, args.out, cfg, init=args.init, lam_run=args.lam, progress=not args.quiet)
    print(f"{run}: fine-tuned policy in model.safetensors; load it with Policy.from_pretrained({str(run)!r})")
    return 0


def cmd_eval(args) -> int:
    from pathlib import Path

    from unilact.eval.rollout import write_eval_markdown
    from unilact.pipeline import evaluate_stage

    cfg = _load(args, {"eval.tasks": args.tasks, "eval.episodes": args.episodes, "eval.num_envs": args.num_envs})
    result = evaluate_stage(Path(args.policy), Path(args.out), cfg, progress=not args.quiet, dataset=args.dataset)
    print(write_eval_markdown(result))
    print(f"{Path(args.out) / 'eval.json'}: pc_success {result['pc_success']:.1f}")
    return 0


def cmd_export_lerobot(args) -> int:
    from unilact.export_lerobot import export_lerobot

    out = export_lerobot(args.run, args.out, image_key=args.image_key, n_action_steps=args.n_action_steps)
    print(f"{out}: LeRobot policy folder; lerobot-eval --policy.path={out} (docs/lerobot.md)")
    return 0


def cmd_ablate(args) -> int:
    from unilact.ablate import build_ablation
    from unilact.errors import ConfigError

    cfg = _load(args, {"eval.pipeline_episodes": args.episodes})
    tables = [t.strip() for t in args.tables.split(",")]
    lams = {}
    for item in args.lam:
        mode, sep, run = item.partition("=")
        if not sep or not run:
            raise ConfigError(f"ablate --lam {item!r}: expected MODE=RUN_DIR, e.g. unilarn=runs/pipeline/lam-unilact")
        lams[mode] = run
    build_ablation(
        args.out, cfg, seeds=args.seeds, tables=tables, dataset=args.dataset, lams=lams, progress=not args.quiet
    ).run()
    print(f"{args.out}: ablations done; report {args.out}/report.md")
    return 0


def cmd_study(args) -> int:
    from pathlib import Path

    from unilact.study import build_study, run_study, running_notes, study_cells, write_study_report

    cfg = _load(args, {})
    p = build_study(args.out, cfg, results=args.results, progress=not args.quiet, lane=args.lane)
    if args.list:
        cells = len(study_cells(p.cfg))
        todo = sum(name.startswith("eval-") for name, _ in p.stages)
        print(
            f"{args.out}: {cells} cells, {cells - todo} finished in {args.results or args.out}; "
            f"{len(p.stages)} stages scheduled:"
        )
        notes = running_notes(p)
        for i, (name, _) in enumerate(p.stages, 1):
            note = ": done earlier" if p.done(name) else f": {notes[name]}" if name in notes else ""
            print(f"  [{i}/{len(p.stages)}] {name}{note}")
        return 0
    if args.report_only:
        p.check_config()
        path = write_study_report(Path(args.out), p.cfg, Path(args.results) if args.results else None)
        print(f"{path}: written from the finished cells")
        return 0
    if "OMP_NUM_THREADS" not in os.environ and (p.cfg.study.background_eval or p.cfg.study.lanes > 1):
        import torch  # a core for each lane, or one left to the evaluation that runs beside the training

        cores = os.cpu_count() or 2
        torch.set_num_threads(1 if p.cfg.study.lanes > 1 else max(1, cores - 1))
    run_study(p, Path(args.results) if args.results else None, lane=args.lane)
    if args.lane:
        print(f"{args.out}: lane {args.lane} has no unit left to run")
        return 0
    print(
        f"{args.out}: study done; report {args.out}/report.md"
        + (f" and {args.results}/report.md" if args.results else "")
    )
    return 0


def cmd_compare(args) -> int:
    from pathlib import Path

    from unilact.atomic import write_json_atomic
    from unilact.eval.compare import compare_markdown, compare_results, load_groups, plot_compare
    from unilact.pipeline import write_text_atomic

    groups, files = load_groups(args.runs, [t for t in (args.tasks or "").split(",") if t])
    across = tuple(k for k in (args.across or "").split(",") if k)
    summary = compare_results(groups, files, n_boot=args.n_boot, seed=args.boot_seed, across=across)
    text = compare_markdown(summary)
    print(text, end="")
    for path, write in (
        (args.out, lambda p: write_text_atomic(p, text)),
        (args.json, lambda p: write_json_atomic(p, summary)),
        (args.plot, lambda p: plot_compare(summary, p)),
    ):
        if path:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            write(Path(path))
            print(f"wrote {path}", file=sys.stderr)
    return 0


def cmd_eval_calvin(args) -> int:
    from unilact.eval.calvin import evaluate_calvin
    from unilact.policy import Policy

    policy = Policy.from_pretrained(args.policy)
    res = evaluate_calvin(
        policy,
        args.dataset_dir,
        args.out,
        num_chains=args.num_chains,
        ep_len=args.ep_len,
        execute=args.execute,
        progress=not args.quiet,
    )
    rates = ", ".join(f"{i}: {res['chain_sr'][i]:.3f}" for i in range(1, 6))
    print(f"{args.out}: Avg. Len {res['avg_seq_len']:.3f} over {res['num_chains']} chains; chain success {rates}")
    return 0


def cmd_eval_libero(args) -> int:
    from pathlib import Path

    from unilact.eval.libero import check_suite, evaluate_libero
    from unilact.eval.rollout import write_eval_markdown
    from unilact.policy import Policy

    check_suite(args.suite)  # before loading the policy
    out = Path(args.out or Path(args.policy) / f"eval-libero-{args.suite}")
    policy = Policy.from_pretrained(args.policy, device=args.device)
    given = {
        "episodes": args.episodes,
        "camera": args.camera,
        "arm_scale": args.arm_scale,
        "videos_per_task": args.videos_per_task,
    }
    res = evaluate_libero(
        policy,
        args.suite,
        out,
        tasks=args.tasks,
        max_steps=args.max_steps,
        execute=args.execute,
        resolution=args.resolution,
        resume=not args.no_resume,
        progress=not args.quiet,
        **{k: v for k, v in given.items() if v is not None},
    )
    print(write_eval_markdown(res))
    t = res["timing"]
    print(
        f"{out / 'eval.json'}: pc_success {res['pc_success']:.1f}; {res['env_steps']} policy steps, "
        f"{t['sim_steps_per_s']} sim steps/s, {res['env_steps_per_s']} steps/s end to end; env creation "
        f"{t['env_create_s_mean']} s, reset {t['reset_s_mean']} s, settle {t['settle_s_mean']} s (means)"
    )
    return 0


def cmd_serve(args) -> int:
    from unilact.serve.server import check_exposure, serve

    check_exposure(args.host, args.api_key, args.allow_no_auth)  # before torch and the model load
    from unilact.policy import Policy

    policy = Policy.from_pretrained(args.policy, device=args.device)
    print(
        f"serving {args.policy} on ws://{args.host}:{args.port} (GET /healthz; "
        f"{'API key required' if args.api_key else 'no API key'}); Ctrl-C stops",
        flush=True,
    )
    serve(
        policy,
        host=args.host,
        port=args.port,
        api_key=args.api_key,
        image_key=args.image_key,
        prompt_key=args.prompt_key,
        max_message_bytes=args.max_message_mb << 20,
        max_batch=args.max_batch,
        allow_no_auth=args.allow_no_auth,
    )
    return 0


def cmd_pipeline(args) -> int:
    from unilact.pipeline import build_pipeline

    cfg = _load(args, {"eval.pipeline_episodes": args.episodes})
    p = build_pipeline(args.out, cfg, progress=not args.quiet, lane=args.lane)
    p.run()  # while the baselines' lane runs beside it, this process leaves it a core (Pipeline._share_cores)
    print(
        f"{args.out}: the {args.lane} lane's stages done"
        if args.lane
        else f"{args.out}: every stage done; report {args.out}/report.md"
    )
    return 0


def cmd_results_pages(args) -> int:
    from unilact.results_pages import results_pages

    differ = results_pages(args.root, check=args.check)
    for page, block in differ:
        print(f"{page}: block {block} {'differs from its files' if args.check else 'rewritten'}")
    if args.check and differ:
        print("unilact results-pages: run it without --check to rewrite them", file=sys.stderr)
        return 1
    if not differ:
        print("every generated block matches its files")
    return 0


def cmd_info(args) -> int:
    import torch

    from unilact.models.blocks import count_parameters
    from unilact.models.unilarn import UniLARN

    if args.policy:
        return _policy_info(args.policy)
    cfg = _load(args, {})
    print(f"preset {args.preset}:")
    # sizes only, on the meta device (no memory) while no checkpoint is named: transformers refuses to
    # load one there, so a preset with its directories filled in is built for real (frozen weights loaded)
    with torch.device("meta") if not cfg.lam.mae_dir else contextlib.nullcontext():
        lam = UniLARN(cfg.lam, unloaded_ok=True)
    trainable, total = count_parameters(lam), count_parameters(lam, trainable_only=False)
    print(
        f"  stage 1 UniLARN ({cfg.lam.mode}, encoder {cfg.lam.encoder}): {trainable / 1e6:.2f} M trainable, "
        f"{(total - trainable) / 1e6:.2f} M frozen"
    )
    for name, part in (("IDM", lam.idm), ("FDM", lam.fdm)):
        print(f"    {name}s: {count_parameters(part) / 1e6:.2f} M trainable")
    from unilact.models.policy import policy_for_preset

    policy = policy_for_preset(cfg, action_dim=7, meta=not cfg.policy.mae_dir)
    trainable, total = count_parameters(policy), count_parameters(policy, trainable_only=False)
    print(
        f"  stages 2-3 UniLACT GPT ({cfg.policy.depth} x {cfg.policy.width}, text {cfg.policy.text_encoder}, "
        f"image encoder {cfg.policy.encoder}): {trainable / 1e6:.2f} M trainable, "
        f"{(total - trainable) / 1e6:.2f} M frozen (the paper reports 89.8 M trainable)"
    )
    for name in ("gpt", "image", "text_proj", "visual_proj", "heads", "code_embed", "action_mlp"):
        if hasattr(policy, name):
            print(f"    {name}: {count_parameters(getattr(policy, name)) / 1e6:.2f} M trainable")
    return 0


def _policy_info(run: str) -> int:
    from unilact.models.blocks import count_parameters
    from unilact.train.stage2 import load_policy

    model, meta = load_policy(run)
    trainable, total = count_parameters(model), count_parameters(model, trainable_only=False)
    latent = model.latent
    print(
        f"{run}: {meta['stage']} run at step {meta.get('step')}, {trainable / 1e6:.2f} M trainable + "
        f"{(total - trainable) / 1e6:.2f} M frozen parameters"
    )
    print(
        f"  GPT {model.cfg.depth} x {model.cfg.width}; actions: chunk {model.chunk} x {model.action_dim} dims "
        f"(gripper dim {model.gripper_dim}); latents: "
        f"{f'{latent.mode} LAM, N = {latent.queries}, targets {model.targets}' if latent else 'none'}"
    )
    print(
        f"  data: {meta['dataset']} at {meta['resolution']} px, {len(meta['train_episodes'])} training / "
        f"{len(meta['val_episodes'])} held-out episodes; LAM {meta.get('lam')}; init {meta.get('init')}"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="unilact", description="UniLACT: depth-aware latent actions for VLA policies")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("collect", help="record scripted-expert Meta-World RGB-D demonstrations (LeRobot v3.0)")
    p.add_argument("--out", required=True, help="dataset directory to create (or --resume)")
    p.add_argument("--tasks", help="mt10 or a,b,c (Meta-World v3 task names)")
    p.add_argument("--episodes-per-task", type=int, help="successful episodes per task")
    p.add_argument("--workers", type=int, help="parallel collection processes")
    p.add_argument("--seed", type=int, help="base seed of all layouts")
    p.add_argument("--camera", help="workspace (ours) or a Meta-World camera name")
    p.add_argument("--resolution", type=int, help="frame size in pixels (16-1024)")
    p.add_argument("--resume", action="store_true", help="finish an interrupted collection in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_config_args(p)
    p.set_defaults(func=cmd_collect)

    p = sub.add_parser("validate", help="check a dataset and print its summary, or every problem found")
    p.add_argument("path", help="dataset directory")
    p.add_argument("--contact-sheet", metavar="PNG", help="also render first/middle/last RGB-D frames per task")
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("cache", help="decode a dataset once into memory-mapped arrays at the training resolution")
    p.add_argument("--dataset", required=True, help="any supported dataset (LeRobot, CALVIN split, RLDS)")
    p.add_argument("--out", help="cache directory (default: DATASET.cache beside the dataset)")
    p.add_argument("--resolution", type=int, help="training resolution in pixels")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_config_args(p)
    p.set_defaults(func=cmd_cache)

    p = sub.add_parser("depth", help="fill depth for an RGB-only dataset with Depth-Anything-V2 (local model dir)")
    p.add_argument("--dataset", required=True, help="any supported dataset")
    p.add_argument("--model", required=True, help="local Depth-Anything-V2 directory (transformers format)")
    p.add_argument("--out", help="new LeRobot dataset (default: DATASET-depth beside it)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--device", default="cpu")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_depth)

    p = sub.add_parser("train-lam", help="stage 1: train the UniLARN latent action model (resumable)")
    p.add_argument("--dataset", required=True, help="any supported dataset with RGB (and depth for depth modes)")
    p.add_argument("--out", required=True, help="run directory (resumed when it holds a checkpoint)")
    p.add_argument("--mode", help="unilarn | unified | rgb | depth | rgb+depth")
    p.add_argument("--steps", type=int, help="optimiser steps")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_config_args(p)
    p.set_defaults(func=cmd_train_lam)

    p = sub.add_parser("lam-report", help="rewrite a trained LAM's stage-1 report from its weights and data")
    p.add_argument("--lam", required=True, help="a `unilact train-lam` run directory")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_lam_report)

    p = sub.add_parser(
        "label", help="run a trained LAM once over a dataset; store z_rgb/z_depth/z_unified in its cache"
    )
    p.add_argument("--lam", required=True, help="run directory of `unilact train-lam`")
    p.add_argument("--dataset", required=True)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--name", help="label-set name in the cache (default: the LAM run's name + a path hash)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_label)

    p = sub.add_parser("pretrain", help="stage 2: latent pretraining of the GPT policy on LAM labels (resumable)")
    p.add_argument("--lam", required=True, help="run directory of `unilact train-lam` (labels are made if missing)")
    p.add_argument("--dataset", required=True, help="the dataset to pretrain on (every episode, video and demo)")
    p.add_argument("--out", required=True, help="run directory (resumed when it holds a checkpoint)")
    p.add_argument("--task", help="single (one target modality per batch) | multi (three heads, summed losses)")
    p.add_argument("--steps", type=int, help="optimiser steps")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_config_args(p)
    p.set_defaults(func=cmd_pretrain)

    p = sub.add_parser("finetune", help="stage 3: action fine-tuning on the demo episodes (resumable)")
    p.add_argument("--dataset", required=True, help="dataset whose `demo` episodes carry actions")
    p.add_argument("--out", required=True, help="run directory (resumed when it holds a checkpoint)")
    p.add_argument("--init", help="a `unilact pretrain` run to start from (default: from scratch)")
    p.add_argument("--lam", help="from scratch with the latent loss on this LAM's labels (no --init)")
    p.add_argument("--steps", type=int, help="optimiser steps")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_config_args(p)
    p.set_defaults(func=cmd_finetune)

    p = sub.add_parser("eval", help="closed-loop Meta-World rollouts of a trained policy (success per task, videos)")
    p.add_argument("--policy", required=True, help="a `unilact finetune` run directory")
    p.add_argument("--out", required=True, help="output folder: eval.json, success.png, videos/")
    p.add_argument("--tasks", help="mt10 or a,b,c (default: eval.tasks)")
    p.add_argument(
        "--dataset",
        help="the dataset the policy was fine-tuned on, whose camera, resolution and seen "
        "tasks the evaluation uses (default: the path stored in the policy's config.json)",
    )
    p.add_argument("--episodes", type=int, help="episodes per task")
    p.add_argument("--num-envs", type=int, help="envs stepped in lockstep with one batched policy call")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_config_args(p)
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("eval-calvin", help="the official CALVIN long-horizon protocol (needs calvin_env installed)")
    p.add_argument("--policy", required=True, help="a `unilact finetune` run trained on CALVIN (7-dim actions)")
    p.add_argument("--dataset-dir", required=True, help="CALVIN dataset root (e.g. task_ABC_D) or its validation split")
    p.add_argument("--out", default="calvin_eval", help="results.json / results.md / chains.jsonl (resumable)")
    p.add_argument("--num-chains", type=int, default=1000, help="five-task chains (official: 1000)")
    p.add_argument("--ep-len", type=int, default=360, help="env steps per subtask (official: 360)")
    p.add_argument("--execute", type=int, help="actions executed per policy call (default: the whole chunk)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_eval_calvin)

    p = sub.add_parser("eval-libero", help="the LIBERO benchmark on its real simulator (install: make libero)")
    p.add_argument("--policy", required=True, help="a `unilact finetune` run directory (7-dim, or Meta-World's 4)")
    p.add_argument(
        "--suite", required=True, help="libero_spatial | libero_object | libero_goal | libero_10 | libero_90"
    )
    p.add_argument("--out", help="eval.json, success.png, videos/, episodes.jsonl (default: POLICY/eval-libero-SUITE)")
    p.add_argument("--tasks", help="task ids or names, comma-separated (default: all 10)")
    p.add_argument("--episodes", type=int, help="init states per task: the first N of the 50 (default: all)")
    p.add_argument("--max-steps", type=int, help="policy steps per episode (default: the suite's limit, openpi's)")
    p.add_argument("--execute", type=int, help="actions executed per policy call (default: the whole chunk)")
    p.add_argument("--camera", help="agentview (default) | robot0_eye_in_hand")
    p.add_argument("--resolution", type=int, help="render size in pixels (default: the policy's training resolution)")
    p.add_argument(
        "--arm-scale", type=float, help="4-dim Meta-World policies: LIBERO arm action per unit (default 0.2)"
    )
    p.add_argument("--videos-per-task", type=int, help="videos of the first init states of each task (default 1)")
    p.add_argument("--no-resume", action="store_true", help="start over instead of continuing episodes.jsonl")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_eval_libero)

    p = sub.add_parser("serve", help="serve a trained policy over a websocket (openpi's protocol) for a real robot")
    p.add_argument("--policy", required=True, help="a `unilact finetune` run directory")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1: this machine only; 0.0.0.0: every interface, "
        "needs --api-key or --allow-no-auth)",
    )
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--api-key", help="require `Authorization: Api-Key KEY` from clients")
    p.add_argument(
        "--allow-no-auth",
        action="store_true",
        help="listen on a non-loopback --host without --api-key (anyone who reaches the port drives the robot)",
    )
    p.add_argument("--image-key", default="observation/image", help="observation key of the RGB frame (H, W, 3) uint8")
    p.add_argument("--prompt-key", default="prompt", help="observation key of the instruction")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--max-message-mb", type=int, default=16, help="larger requests are refused (that client only)")
    p.add_argument(
        "--max-batch",
        type=int,
        default=1,
        help="serve up to this many waiting requests in one batched act (1 = bit-identical to act)",
    )
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("pipeline", help="every stage on Meta-World: collect ... eval -> report.md (resumable)")
    p.add_argument("--out", required=True, help="pipeline directory (an interrupted run resumes)")
    p.add_argument(
        "--episodes", type=int, help="evaluation episodes per task (eval.pipeline_episodes; default: eval.episodes)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--lane", help=argparse.SUPPRESS)  # the baselines' process of eval.pipeline_parallel
    _add_config_args(p)
    p.set_defaults(func=cmd_pipeline)

    p = sub.add_parser(
        "ablate", help="the paper's comparison tables (latent modality, output modalities, single/multi)"
    )
    p.add_argument("--out", required=True, help="ablation directory (an interrupted run resumes)")
    p.add_argument("--dataset", help="an existing dataset to use (default: collect one with the preset)")
    p.add_argument("--seeds", type=int, default=1, help="policy seeds per variant (mean +- std)")
    p.add_argument(
        "--episodes", type=int, help="evaluation episodes per task (eval.pipeline_episodes; default: eval.episodes)"
    )
    p.add_argument("--tables", default="modality,outputs,task", help="which tables: modality,outputs,task")
    p.add_argument(
        "--lam",
        action="append",
        default=[],
        metavar="MODE=RUN",
        help="use a LAM trained already on this dataset for MODE (repeatable), e.g. rgb=runs/p/lam-rgb",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    _add_config_args(p)
    p.set_defaults(func=cmd_ablate)

    p = sub.add_parser(
        "study",
        help="the multi-seed paired study: UniLACT vs RGB-only vs no latents per demo budget "
        "(resumable, docs/study.md)",
    )
    p.add_argument("--out", required=True, help="study directory (an interrupted study resumes)")
    p.add_argument(
        "--results",
        help="folder that receives each finished cell (eval.json, small config and meta) and "
        "the report, e.g. docs/results/study-cpu; cells found there with the same settings are not run "
        "again (default: --out)",
    )
    p.add_argument(
        "--report-only",
        action="store_true",
        help="write report.md / study.json / plots from the cells "
        "finished so far (missing cells marked) and run nothing",
    )
    p.add_argument("--list", action="store_true", help="print the stages that would run, and run nothing")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--lane", type=int, default=0, help=argparse.SUPPRESS)  # a lane process that lane 0 started
    _add_config_args(p)
    p.set_defaults(func=cmd_study)

    p = sub.add_parser(
        "compare",
        help="per-task table and paired differences of eval.json results you trained "
        "yourself, several seeds per name (docs/eval.md)",
    )
    p.add_argument(
        "runs",
        nargs="+",
        metavar="NAME=EVAL[,EVAL...]",
        help="a variant's eval.json files (or `unilact eval --out` folders), one per training seed",
    )
    p.add_argument(
        "--tasks",
        help="compare over these tasks only (a,b,c; every result must have run them), "
        "e.g. a 10-task pipeline evaluation against 7-task runs",
    )
    p.add_argument(
        "--across",
        metavar="SETTING[,SETTING]",
        help="evaluation settings the results may differ in "
        "on purpose (e.g. camera), or code, torch, lam; any other difference is refused",
    )
    p.add_argument("--out", help="also write the Markdown report here")
    p.add_argument("--json", help="also write the summary (fractions, intervals) as JSON here")
    p.add_argument("--plot", help="also write a per-task bar chart (PNG) here")
    p.add_argument("--n-boot", type=int, default=10_000, help="bootstrap replicates (default 10000)")
    p.add_argument("--boot-seed", type=int, default=0, help="bootstrap RNG seed (the report is deterministic)")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser(
        "export-lerobot",
        help="write a fine-tuned run as a LeRobot policy folder (needs the "
        "lerobot_policy_unilact plugin; docs/lerobot.md)",
    )
    p.add_argument("run", help="a `unilact finetune` run directory")
    p.add_argument("out", help="the LeRobot policy folder to write (must not exist or be empty)")
    p.add_argument("--image-key", help="the camera feature the policy reads (default: the run's dataset's RGB camera)")
    p.add_argument("--n-action-steps", type=int, help="actions executed per chunk (default: the whole chunk)")
    p.set_defaults(func=cmd_export_lerobot)

    p = sub.add_parser(
        "results-pages",
        help="rewrite the numbers of docs/results/README.md and README.md's Results from the committed result files",
    )
    p.add_argument("--check", action="store_true", help="write nothing; exit 1 naming each page and block that differs")
    p.add_argument("--root", default=None, help="the repository checkout (default: the one this package is in)")
    p.set_defaults(func=cmd_results_pages)

    p = sub.add_parser("info", help="model sizes (trainable / frozen parameters) of a preset, or of a trained policy")
    p.add_argument("--policy", help="a `pretrain` / `finetune` run directory: its sizes and the data it used")
    _add_config_args(p)
    p.set_defaults(func=cmd_info)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )
    logging.getLogger("OpenGL").setLevel(logging.WARNING)  # PyOpenGL announces a missing optional module
    try:
        return args.func(args)
    except UnilactError as e:
        print(f"unilact {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"unilact {args.command}: interrupted; partial results are kept and resumable", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
