"""The paper presets end to end at their real shapes, on a CPU, before a GPU runs them.

    scripts/check_paper_preset.sh [WORK_DIR]        # the same as: python scripts/paper_preset_check.py

Nothing is downloaded: MAE ViT-L/16 (`ViTMAEForPreTraining`, the layout of facebook/vit-mae-large)
and T5-base (`T5ForConditionalGeneration`, the layout of google-t5/t5-base, with a word-level
tokenizer) are built at their real sizes with random weights and saved as local checkpoints. Then
a few short episodes are collected at 224 px and every stage runs through the `unilact` CLI, one
process each, with `--preset paper`, `paper_calvin` or `paper_oxe`; the only overrides are the
checkpoint directories the presets leave to fill in, step counts, batch sizes, evaluation /
checkpoint / log intervals, fp32 (bf16 is emulated on a CPU without avx512_bf16), the RLDS
fixture's depth key and the length of the closed-loop episode:

- paper (Meta-World): collect, cache, train-lam (the feature cache on), label, pretrain, finetune,
  eval (one episode of one task), serve (one request from `unilact.serve.client`);
- paper_calvin on a CALVIN split in the real layout (tests/fixtures/calvin_layout.py): cache,
  train-lam, label, pretrain, finetune, serve;
- paper_oxe on an RLDS dataset (tests/fixtures/rlds_layout.py): train-lam, pretrain, then
  `finetune --preset paper_calvin --init` on the CALVIN split (the cross-dataset route).

Printed at the end: parameters per stage against the paper's 89.8 M, seconds per optimiser step
at batch 2, each process's wall time and peak RSS, the feature cache's size per frame and
modality against the ~0.4 MB docs/design.md states, one `Policy.act` call's latency, and the
stage-1 report's time (it reads the cached features). `run_check` returns the same figures.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BATCH = 2
EVAL_SAMPLES = 2  # held-out windows per evaluation (the presets' 512 would take hours at these sizes on a CPU)
PAPER_PARAMS_M = 89.8  # the paper's trainable parameters of the policy (stages 2-3)
FEATURE_MB_DOC = 0.4  # docs/design.md / data/features.py: MAE ViT-L/16 at 224 px, float16, per frame and modality


# ---------------------------------------------------------------- checkpoints from configurations


def save_mae_vit_large(path: Path) -> Path:
    """A random MAE ViT-L/16 at 224 px in facebook/vit-mae-large's layout (encoder + MAE decoder)."""
    import torch
    from transformers import ViTMAEConfig, ViTMAEForPreTraining

    torch.manual_seed(0)
    config = ViTMAEConfig(
        hidden_size=1024,
        num_hidden_layers=24,
        num_attention_heads=16,
        intermediate_size=4096,
        image_size=224,
        patch_size=16,
        decoder_hidden_size=512,
        decoder_num_hidden_layers=8,
        decoder_num_attention_heads=16,
        decoder_intermediate_size=2048,
        mask_ratio=0.75,
    )
    ViTMAEForPreTraining(config).save_pretrained(path)
    return path


def save_t5_base(path: Path, sentences: list[str]) -> Path:
    """A random T5-base (encoder and decoder, vocabulary 32128, as google-t5/t5-base) with a
    word-level tokenizer over `sentences` (T5's SentencePiece model cannot be built offline; the
    ids it gives stay below the embedding's 32128 rows, which is all the encoder needs)."""
    import torch
    from tokenizers import Tokenizer, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast, T5Config, T5ForConditionalGeneration

    torch.manual_seed(0)
    words = sorted({w for s in sentences for w in re.findall(r"\w+|[^\w\s]", s.lower())})
    vocab = {w: i for i, w in enumerate(["<pad>", "</s>", "<unk>", *words])}  # T5's pad 0, eos 1, unk 2
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", 1)])
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, unk_token="<unk>", pad_token="<pad>", eos_token="</s>")
    config = T5Config(
        vocab_size=32128,
        d_model=768,
        d_kv=64,
        d_ff=3072,
        num_layers=12,
        num_heads=12,
        feed_forward_proj="relu",
        pad_token_id=0,
        eos_token_id=1,
        decoder_start_token_id=0,
    )
    T5ForConditionalGeneration(config).save_pretrained(path)
    fast.save_pretrained(path)
    return path


def instruction_sentences() -> list[str]:
    """Every instruction the three datasets hold (Meta-World paraphrases, the fixtures')."""
    from fixtures.calvin_layout import DEFAULT_WINDOWS
    from fixtures.rlds_layout import rlds_episode_data
    from unilact.sim.instructions import _PARAPHRASES

    out = [s for v in _PARAPHRASES.values() for s in v] + [w[3] for w in DEFAULT_WINDOWS]
    return out + [e["instruction"] for e in rlds_episode_data(episodes=4, steps=(2,), size=8)]


# ---------------------------------------------------------------- running one stage


@dataclass
class Stage:
    preset: str
    name: str
    seconds: float
    peak_rss_mb: float
    s_per_step: float | None = None
    extra: dict = field(default_factory=dict)


def run_stage(cmd: list[str], log: Path, env: dict) -> tuple[float, float, str]:
    """Run one command, its output into `log` -> (wall seconds, peak RSS in MB, output). The peak
    is the child's own (os.wait4), so stages never mix their figures."""
    t0 = time.perf_counter()
    with log.open("w") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=ROOT)
        _, status, usage = os.wait4(proc.pid, 0)
    seconds = time.perf_counter() - t0
    text = log.read_text()
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        tail = "\n".join(text.splitlines()[-25:])
        raise RuntimeError(f"{' '.join(cmd[:3])} ... exited {code}; the end of {log}:\n{tail}")
    return seconds, usage.ru_maxrss / 1024, text  # ru_maxrss: KiB on Linux


def step_seconds(run: Path) -> float | None:
    """Seconds per optimiser step after the first, from metrics.jsonl's cumulative samples/s
    (elapsed at step k = k * batch / rate_k; logged every step, evaluated and saved only at the end)."""
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x]
    rates = {r["step"]: r["train/samples_per_s"] for r in rows if "train/samples_per_s" in r}
    if len(rates) < 2:
        return None
    first, last = min(rates), max(rates)
    elapsed = {k: k * BATCH / v for k, v in rates.items()}
    return (elapsed[last] - elapsed[first]) / (last - first)


def feature_sizes(cache: Path) -> dict:
    """MB per frame of each modality's cached features, their dtype and shape."""
    import numpy as np

    out = {}
    for npy in sorted(cache.glob("features/*/*.npy")):
        arr = np.load(npy, mmap_mode="r")
        out[npy.stem] = {
            "mb_per_frame": npy.stat().st_size / len(arr) / 1e6,
            "shape": list(arr.shape[1:]),
            "dtype": str(arr.dtype),
            "frames": len(arr),
        }
    return out


def machine() -> str:
    """The CPU, its bf16 support and the load average: a shared machine's timings say so."""
    import platform

    name, flags = platform.processor() or platform.machine(), ""
    try:
        info = Path("/proc/cpuinfo").read_text()
        name = re.search(r"model name\s*: (.*)", info).group(1)
        flags = re.search(r"flags\s*: (.*)", info).group(1).split()
    except (OSError, AttributeError):
        pass
    bf16 = "avx512_bf16" if "avx512_bf16" in flags else "no avx512_bf16"
    load = " / ".join(f"{x:.1f}" for x in os.getloadavg())
    return f"{name}, {os.cpu_count()} CPUs, {bf16}; load average {load} (1 / 5 / 15 min)"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---------------------------------------------------------------- the check


class Check:
    """Runs the stages of the three presets in `work`, recording a `Stage` per process."""

    def __init__(self, work: Path, threads: int, say=print):
        self.work, self.say = work, say
        self.env = {
            **os.environ,
            "OMP_NUM_THREADS": str(threads),
            "MKL_NUM_THREADS": str(threads),
            "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")]),
            "HF_HUB_OFFLINE": "1",
            "TRANSFORMERS_OFFLINE": "1",
            "PYTHONUNBUFFERED": "1",
        }
        self.stages: list[Stage] = []
        (work / "logs").mkdir(parents=True, exist_ok=True)
        probe = "import torch; print('cuda' if torch.cuda.is_available() else 'cpu')"
        self.device = subprocess.run(
            [sys.executable, "-c", probe], capture_output=True, text=True, env=self.env, check=True
        ).stdout.strip()  # the stages train there too

    def cli(self, preset: str, name: str, *args: str, run: Path | None = None) -> Stage:
        cmd = [sys.executable, "-m", "unilact.cli", *args]
        log = self.work / "logs" / f"{preset}-{name}.log"
        seconds, rss, _ = run_stage(cmd, log, self.env)
        stage = Stage(preset, name, seconds, rss, step_seconds(run) if run else None)
        self.stages.append(stage)
        per_step = f", {stage.s_per_step:.1f} s/step" if stage.s_per_step else ""
        self.say(f"  {preset:12s} {name:10s} {seconds:7.1f} s, peak RSS {rss / 1024:5.2f} GB{per_step}")
        return stage

    def python(self, preset: str, name: str, code: str) -> tuple[Stage, dict]:
        """A Python snippet in its own process; its last output line is a JSON object."""
        log = self.work / "logs" / f"{preset}-{name}.log"
        seconds, rss, text = run_stage([sys.executable, "-c", code], log, self.env)
        result = json.loads(text.strip().splitlines()[-1])
        stage = Stage(preset, name, seconds, rss, extra=result)
        self.stages.append(stage)
        self.say(f"  {preset:12s} {name:10s} {seconds:7.1f} s, peak RSS {rss / 1024:5.2f} GB  {result}")
        return stage, result


def train_overrides(steps: int, sections=("lam_train", "pretrain", "finetune")) -> list[str]:
    """Step counts, batch sizes, evaluation size and intervals only (plus fp32): everything else
    stays the preset's. Evaluated and saved once, at the last step; logged every step."""
    keys = {
        "steps": steps,
        "batch_size": BATCH,
        "eval_every": steps,
        "ckpt_every": steps,
        "log_every": 1,
        "eval_samples": EVAL_SAMPLES,
        "precision": "fp32",
    }
    return [f"{s}.{k}={v}" for s in sections for k, v in keys.items()]


ACT_SNIPPET = """
import json, time, numpy as np, torch
from unilact.policy import Policy
device = "cuda" if torch.cuda.is_available() else "cpu"
policy = Policy.from_pretrained({run!r}, device=device)
rgb = np.random.default_rng(0).integers(0, 256, (224, 224, 3), dtype=np.uint8)
times = []
for _ in range(3):
    policy.reset()
    t0 = time.perf_counter()
    chunk = policy.act(rgb, {instruction!r})
    times.append(time.perf_counter() - t0)
print(json.dumps({{"first_ms": round(times[0] * 1e3), "then_ms": round(sum(times[1:]) / 2 * 1e3),
                  "chunk": list(np.asarray(chunk).shape), "threads": torch.get_num_threads(), "device": device}}))
"""

CLIENT_SNIPPET = """
import json, time, numpy as np
from unilact.serve.client import PolicyClient
client = PolicyClient("127.0.0.1", {port}, wait_s=600, timeout_s=600)
rgb = np.random.default_rng(0).integers(0, 256, (224, 224, 3), dtype=np.uint8)
t0 = time.perf_counter()
reply = client.infer({{"observation/image": rgb, "prompt": {instruction!r}}})
ms = (time.perf_counter() - t0) * 1e3
print(json.dumps({{"reply_ms": round(ms), "actions": list(reply["actions"].shape),
                  "chunk": client.metadata.get("chunk"), "action_dim": client.metadata.get("action_dim")}}))
"""


def serve_once(check: Check, preset: str, policy: Path, instruction: str) -> dict:
    """`unilact serve` in the background, one request from `unilact.serve.client`, then stop it."""
    port = free_port()
    log = check.work / "logs" / f"{preset}-serve.log"
    t0 = time.perf_counter()
    with log.open("w") as f:
        server = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "unilact.cli",
                "serve",
                "--policy",
                str(policy),
                "--port",
                str(port),
                "--device",
                check.device,
            ],
            stdout=f,
            stderr=subprocess.STDOUT,
            env=check.env,
            cwd=ROOT,
        )
    try:
        _, result = check.python(preset, "client", CLIENT_SNIPPET.format(port=port, instruction=instruction))
    finally:
        server.terminate()
        _, _, usage = os.wait4(server.pid, 0)
    stage = Stage(preset, "serve", time.perf_counter() - t0, usage.ru_maxrss / 1024, extra=result)
    check.stages.append(stage)
    check.say(
        f"  {preset:12s} {'serve':10s} {stage.seconds:7.1f} s, peak RSS {stage.peak_rss_mb / 1024:5.2f} GB"
        " (server, until stopped)"
    )
    return result


def parameters(check: Check, run: Path | None, preset: str | None = None) -> dict:
    """`unilact info` of a preset or a trained policy, its M-parameter figures parsed."""
    args = ["--policy", str(run)] if run else ["--preset", preset]
    out = subprocess.run(
        [sys.executable, "-m", "unilact.cli", "info", *args],
        capture_output=True,
        text=True,
        env=check.env,
        cwd=ROOT,
        check=True,
    ).stdout
    figures = [float(x) for x in re.findall(r"([\d.]+) M trainable", out)]
    frozen = [float(x) for x in re.findall(r"([\d.]+) M frozen", out)]
    return {"text": out.strip(), "trainable_m": figures, "frozen_m": frozen}


REPORT_SNIPPET = """
import json, time, numpy as np
from unilact.data.cache import FrameCache
from unilact.data.features import load_features
from unilact.data.windows import PairWindows
from unilact.eval.lam_quality import _run
from unilact.train.stage1 import load_lam
model, meta = load_lam({run!r})
cache = FrameCache(meta["cache"])
feats = load_features(cache, model.cfg.mae_dir, model.modalities)
kw = dict(episodes=meta["val_episodes"] or meta["train_episodes"], invalid_fill=meta["data"]["depth_invalid_fill"])
cached, encoder = PairWindows(cache, meta["frame_offset"], features=feats, **kw), PairWindows(cache, meta["frame_offset"], **kw)
idx = np.arange({pairs})
_run(model, cached, idx, recon=False)  # warm-up
out = {{"pairs": int(len(cached))}}
for name, windows, recon in (("encoder_recon", encoder, True), ("cached_recon", cached, True), ("cached_codes", cached, False)):
    t0 = time.perf_counter()
    _run(model, windows, idx, recon=recon)
    out[name + "_s_per_pair"] = round((time.perf_counter() - t0) / len(idx), 2)
print(json.dumps(out))
"""


def report_times(t: dict, pairs: int, train_pairs: int) -> dict:
    """Stage 1's end-of-run evaluation + report over `pairs` held-out pairs (the presets' 512 at
    most) and a probe over `train_pairs`, from the per-pair times `REPORT_SNIPPET` measured.
    Before: the last evaluation, the report and the probe's two passes each ran the frozen encoder
    and the decoders. Now: the first two read cached features; the probe runs no decoder."""
    probe = train_pairs + min(pairs, train_pairs // 2)
    return {
        "before_s": (2 * pairs + probe) * t["encoder_recon_s_per_pair"],
        "after_s": 2 * pairs * t["cached_recon_s_per_pair"] + probe * t["cached_codes_s_per_pair"],
    }


def feature_seconds(log: Path) -> dict:
    """Seconds the frozen-encoder features of each modality took, from the progress bars in `log`."""
    out = {}
    for m, clock in re.findall(r"features (\w+): 100%[^\[]*\[([\d:]+)<", log.read_text()):
        parts = [int(x) for x in clock.split(":")]
        out[m] = sum(v * 60**k for k, v in enumerate(reversed(parts)))
    return out


def run_check(work: str | Path, threads: int = 2, say=print) -> dict:
    """Every stage of paper, paper_calvin and paper_oxe in `work` -> the figures (also printed)."""
    sys.path.insert(0, str(ROOT / "tests"))  # the CALVIN and RLDS layout fixtures
    from fixtures.calvin_layout import write_calvin_split
    from fixtures.rlds_layout import write_rlds_dataset

    t_start = time.perf_counter()
    work = Path(work)
    check = Check(work, threads, say)
    say(f"paper-preset check in {work} (device {check.device}, {threads} CPU threads, batch {BATCH}, fp32)")
    say(f"  {machine()}")
    t0 = time.perf_counter()
    mae, t5 = work / "ckpt" / "vit-mae-large", work / "ckpt" / "t5-base"
    # in a child process: this one stays small, so the children it forks start small (their peak RSS is ours)
    build = (
        f"import sys; sys.path[:0] = [{str(ROOT / 'scripts')!r}, {str(ROOT / 'tests')!r}]; import paper_preset_check as c; "
        f"from pathlib import Path; c.save_mae_vit_large(Path({str(mae)!r})); "
        f"c.save_t5_base(Path({str(t5)!r}), c.instruction_sentences()); print('{{}}')"
    )
    check.python("setup", "checkpoints", build)
    say(
        f"  checkpoints: MAE ViT-L/16 and T5-base with random weights in {time.perf_counter() - t0:.0f} s "
        f"({sum(p.stat().st_size for p in (work / 'ckpt').rglob('*')) / 1e9:.1f} GB)"
    )
    check.ckpt = [f"lam.mae_dir={mae}", f"policy.mae_dir={mae}", f"policy.text_dir={t5}"]
    results: dict = {
        "work": str(work),
        "device": check.device,
        "threads": threads,
        "batch": BATCH,
        "eval_samples": EVAL_SAMPLES,
        "machine": machine(),
    }

    # ---- paper: Meta-World at 224 px
    say("paper (Meta-World reach, 224 px)")
    mw, runs = work / "metaworld", work / "runs"
    p = ["--preset", "paper", *check.ckpt, *train_overrides(PAPER_STEPS)]
    check.cli(
        "paper",
        "collect",
        "collect",
        "--out",
        str(mw),
        "--tasks",
        "reach",
        "--episodes-per-task",
        "1",
        "--resolution",
        "224",
        "--quiet",
        "collect.post_success_steps=0",
    )
    check.cli("paper", "cache", "cache", "--dataset", str(mw), "--quiet", *p)
    lam = check.cli(
        "paper", "train-lam", "train-lam", "--dataset", str(mw), "--out", str(runs / "lam"), *p, run=runs / "lam"
    )  # progress bars on: the feature time is read from them
    lam.extra["feature_s"] = feature_seconds(work / "logs" / "paper-train-lam.log")
    _, rep = check.python("paper", "lam-report", REPORT_SNIPPET.format(run=str(runs / "lam"), pairs=1))
    check.cli("paper", "label", "label", "--lam", str(runs / "lam"), "--dataset", str(mw), "--quiet")
    check.cli(
        "paper",
        "pretrain",
        "pretrain",
        "--lam",
        str(runs / "lam"),
        "--dataset",
        str(mw),
        "--out",
        str(runs / "pre"),
        "--quiet",
        *p,
        run=runs / "pre",
    )
    check.cli(
        "paper",
        "finetune",
        "finetune",
        "--init",
        str(runs / "pre"),
        "--dataset",
        str(mw),
        "--out",
        str(runs / "ft"),
        "--quiet",
        *p,
        run=runs / "ft",
    )
    check.cli(
        "paper",
        "eval",
        "eval",
        "--policy",
        str(runs / "ft"),
        "--out",
        str(runs / "eval"),
        "--tasks",
        "reach",
        "--episodes",
        "1",
        "--quiet",
        *p,
        f"eval.max_steps={EVAL_STEPS}",
        "eval.videos_per_task=1",
    )
    instruction = "reach the red goal marker"
    _, act = check.python("paper", "act", ACT_SNIPPET.format(run=str(runs / "ft"), instruction=instruction))
    serve = serve_once(check, "paper", runs / "ft", instruction)
    frames = feature_sizes(Path(f"{mw}.cache"))
    results["paper"] = {
        "features": frames,
        "feature_s": lam.extra["feature_s"],
        "act": act,
        "serve": serve,
        "lam_report": rep,
        "report_at_512": report_times(rep, min(512, rep["pairs"]), rep["pairs"]),
        "eval": {
            k: v
            for k, v in json.loads((runs / "eval" / "eval.json").read_text()).items()
            if k in ("overall", "env_steps", "policy_calls", "policy_s", "wall_s")
        },
    }

    # ---- paper_calvin on a CALVIN split in the real layout
    say("paper_calvin (CALVIN split fixture, 200 px static camera)")
    calvin = write_calvin_split(
        work / "calvin" / "task_ABC_D" / "training", play_episodes=CALVIN_PLAY, windows=CALVIN_WINDOWS
    )
    c_runs = work / "runs-calvin"
    c = ["--preset", "paper_calvin", *check.ckpt, *train_overrides(STEPS)]
    check.cli("paper_calvin", "cache", "cache", "--dataset", str(calvin), "--quiet", *c)
    check.cli(
        "paper_calvin",
        "train-lam",
        "train-lam",
        "--dataset",
        str(calvin),
        "--out",
        str(c_runs / "lam"),
        "--quiet",
        *c,
        run=c_runs / "lam",
    )
    check.cli("paper_calvin", "label", "label", "--lam", str(c_runs / "lam"), "--dataset", str(calvin), "--quiet")
    check.cli(
        "paper_calvin",
        "pretrain",
        "pretrain",
        "--lam",
        str(c_runs / "lam"),
        "--dataset",
        str(calvin),
        "--out",
        str(c_runs / "pre"),
        "--quiet",
        *c,
        run=c_runs / "pre",
    )
    check.cli(
        "paper_calvin",
        "finetune",
        "finetune",
        "--init",
        str(c_runs / "pre"),
        "--dataset",
        str(calvin),
        "--out",
        str(c_runs / "ft"),
        "--quiet",
        *c,
        run=c_runs / "ft",
    )
    c_serve = serve_once(check, "paper_calvin", c_runs / "ft", CALVIN_WINDOWS[0][3])
    results["paper_calvin"] = {"features": feature_sizes(calvin.parent / "training.cache"), "serve": c_serve}

    # ---- paper_oxe on an RLDS dataset, then fine-tuned on CALVIN with paper_calvin
    say("paper_oxe (RLDS fixture, 224 px) -> finetune --preset paper_calvin --init")
    oxe = write_rlds_dataset(
        work / "oxe" / "fractal20220817_data" / "0.1.0", episodes=2, steps=OXE_STEPS, size=224, depth=True
    )
    o_runs = work / "runs-oxe"
    o = ["--preset", "paper_oxe", *check.ckpt, *train_overrides(STEPS), "data.depth_key=steps/observation/depth"]
    check.cli(
        "paper_oxe",
        "train-lam",
        "train-lam",
        "--dataset",
        str(oxe),
        "--out",
        str(o_runs / "lam"),
        "--quiet",
        *o,
        run=o_runs / "lam",
    )
    check.cli(
        "paper_oxe",
        "pretrain",
        "pretrain",
        "--lam",
        str(o_runs / "lam"),
        "--dataset",
        str(oxe),
        "--out",
        str(o_runs / "pre"),
        "--quiet",
        *o,
        run=o_runs / "pre",
    )
    check.cli(
        "paper_oxe",
        "ft-calvin",
        "finetune",
        "--init",
        str(o_runs / "pre"),
        "--dataset",
        str(calvin),
        "--out",
        str(o_runs / "ft-calvin"),
        "--quiet",
        *c,
        run=o_runs / "ft-calvin",
    )
    results["paper_oxe"] = {
        "features": feature_sizes(oxe.parent / "0.1.0.cache"),
        "finetune_init": json.loads((o_runs / "ft-calvin" / "config.json").read_text())["init"],
    }

    # ---- parameters
    results["params"] = {
        "paper preset": parameters(check, None, "paper"),
        "paper pretrain": parameters(check, runs / "pre"),
        "paper finetune": parameters(check, runs / "ft"),
        "paper_calvin finetune": parameters(check, c_runs / "ft"),
        "paper_oxe pretrain": parameters(check, o_runs / "pre"),
        "paper_oxe -> paper_calvin finetune": parameters(check, o_runs / "ft-calvin"),
    }
    results["stages"] = [s.__dict__ for s in check.stages]
    results["machine_at_end"] = machine()
    results["total_s"] = time.perf_counter() - t_start
    (work / "paper_preset_check.json").write_text(json.dumps(results, indent=2) + "\n")
    say(summary(results))
    return results


PAPER_STEPS, STEPS = 3, 2  # optimiser steps: paper's give 2 timed steps after the first; the others only need to finish
EVAL_STEPS = 10  # env steps of the closed-loop episode: 2 policy calls of a 5-action chunk
# CALVIN: two short play episodes (inclusive frame ids), a language window in each (the rest: video)
CALVIN_PLAY = ((358482, 358493), (358530, 358541))
CALVIN_WINDOWS = (
    (358482, 358491, "open_drawer", "pull the handle to open the drawer"),
    (358530, 358539, "turn_on_lightbulb", "use the switch to turn on the light bulb"),
)
OXE_STEPS = (10, 12)


def summary(r: dict) -> str:
    lines = ["", f"== figures ({r['device']}, {r['threads']} CPU threads, fp32, batch {r['batch']}) =="]
    info = r["params"]["paper preset"]["trainable_m"]
    lines.append(
        f"parameters, paper preset: stage 1 UniLARN {info[0]:.2f} M trainable (IDMs {info[1]:.2f} M, "
        f"FDMs {info[2]:.2f} M); stages 2-3 GPT {info[3]:.2f} M trainable vs the paper's "
        f"{PAPER_PARAMS_M} M ({info[3] - PAPER_PARAMS_M:+.2f} M)"
    )
    frozen = r["params"]["paper preset"]["frozen_m"]
    lines.append(
        f"  frozen: {frozen[0]:.2f} M (MAE ViT-L/16) in stage 1, {frozen[1]:.2f} M (+ T5-base encoder) in stages 2-3"
    )
    for name, p in r["params"].items():
        if name != "paper preset":
            lines.append(f"  {name}: {p['trainable_m'][0]:.2f} M trainable + {p['frozen_m'][0]:.2f} M frozen")
    lines.append("")
    lines.append(f"{'preset':13s} {'stage':10s} {'wall s':>8s} {'s/step':>7s} {'peak RSS GB':>12s}")
    for s in r["stages"]:
        per_step = f"{s['s_per_step']:.2f}" if s["s_per_step"] else "-"
        lines.append(
            f"{s['preset']:13s} {s['name']:10s} {s['seconds']:8.1f} {per_step:>7s} {s['peak_rss_mb'] / 1024:12.2f}"
        )
    lines.append("")
    for preset in ("paper", "paper_calvin", "paper_oxe"):
        for m, f in r[preset]["features"].items():
            lines.append(
                f"feature cache, {preset} {m}: {f['mb_per_frame']:.3f} MB per frame ({f['dtype']} "
                f"{' x '.join(map(str, f['shape']))}, {f['frames']} frames) vs ~{FEATURE_MB_DOC} MB stated"
            )
    paper = r["paper"]
    n = next(iter(paper["features"].values()))["frames"]
    for m, sec in paper["feature_s"].items():
        lines.append(f"  computing them (paper, {m}): {sec} s for {n} frames = {sec / n:.2f} s per frame")
    rep, at = paper["lam_report"], paper["report_at_512"]
    lines.append(
        f"stage-1 report per held-out pair: encoder + decoders {rep['encoder_recon_s_per_pair']} s (before), "
        f"cached features + decoders {rep['cached_recon_s_per_pair']} s, cached, probe (no decoder) "
        f"{rep['cached_codes_s_per_pair']} s"
    )
    lines.append(
        f"  the end-of-run evaluation + report on this collection's {rep['pairs']} pairs at the presets' "
        f"eval_samples=512: before {at['before_s'] / 60:.1f} min, now {at['after_s'] / 60:.1f} min"
    )
    act = paper["act"]
    lines.append(
        f"Policy.act at paper size (224 px, {act['device']}, {act['threads']} threads): first call {act['first_ms']} ms, "
        f"then {act['then_ms']} ms per call (mean of 2) -> chunk {act['chunk']}"
    )
    for preset in ("paper", "paper_calvin"):
        s = r[preset]["serve"]
        lines.append(f"serve ({preset}): one request answered in {s['reply_ms']} ms, actions {s['actions']}")
    ev = paper["eval"]
    lines.append(
        f"eval (paper, reach, 1 episode of at most {EVAL_STEPS} steps): {ev['env_steps']} env steps, "
        f"{ev['policy_calls']} policy calls, {ev['policy_s'] / max(1, ev['policy_calls']):.2f} s per call, "
        f"success {ev['overall']:.0%} (random weights)"
    )
    lines.append(f"paper_oxe -> paper_calvin: fine-tuned from {r['paper_oxe']['finetune_init']}")
    lines.append(f"machine at the start: {r['machine']}")
    lines.append(f"machine at the end:   {r['machine_at_end']}")
    lines.append(f"total {r['total_s'] / 60:.1f} min")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("work", nargs="?", help="work folder (default: a temporary one, removed afterwards)")
    parser.add_argument("--threads", type=int, default=2, help="OMP_NUM_THREADS of every stage")
    parser.add_argument("--keep", action="store_true", help="keep the temporary work folder")
    args = parser.parse_args(argv)
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="paper-preset-"))
    try:
        run_check(work, args.threads)
    finally:
        if not args.work and not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
