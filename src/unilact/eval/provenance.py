"""What an evaluation evaluated, recorded in its eval.json beside the results.

    record = provenance(policy)   # {"policy": {...}, "code": {...}, "torch": "2.13.0", "cpu": "...", "torch_threads": 2}

- `policy`: the run directory, the sha256 of its model.safetensors (the weights, whatever the
  path), its LAM's (path and sha256), its variant (the LAM mode of its latents, or `none`), the
  preset it was trained with,
  its training seed and the run it was initialised from; None for an acting object that is not a
  trained `unilact.policy.Policy`;
- `code`: the git commit of the source that ran the evaluation and whether tracked files differed
  from it (None outside a checkout);
- `torch`, `cpu`, `torch_threads`: the numbers of one policy are bit-identical only on the same
  torch build, CPU kind and thread count.
"""

from __future__ import annotations

import hashlib
import json
import platform
import subprocess
from pathlib import Path

import yaml

from unilact.config import HEAD_KEYS


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def policy_record(run: str | Path) -> dict:
    """{path, sha256, variant, preset, seed, init, stage, step, head, lam} of a trained policy's run
    directory (`head`: its action-head settings, `config.HEAD_KEYS`; `lam`: the path and weights'
    sha256 of the LAM its latents come from, None without one).
    The preset and seed come from its config.json, or for a run that predates them there, its
    config.yaml (the seed; the preset is then None)."""
    run = Path(run).resolve()
    meta = json.loads((run / "config.json").read_text())
    seed, preset = meta.get("seed"), meta.get("preset")
    config = run / "config.yaml"
    if seed is None and config.is_file():
        resolved = yaml.safe_load(config.read_text()) or {}
        seed = (resolved.get(meta.get("stage") or "finetune") or {}).get("seed")
    latent = meta.get("latent")
    head = {k: v for k, v in (meta.get("policy") or {}).items() if k in HEAD_KEYS}
    lam = Path(meta["lam"]) / "model.safetensors" if meta.get("lam") else None
    lam = {"path": meta["lam"], "sha256": file_sha256(lam) if lam.is_file() else None} if lam else None
    return {
        "path": str(run),
        "sha256": file_sha256(run / "model.safetensors"),
        "variant": latent["mode"] if latent else "none",
        "preset": preset,
        "seed": seed,
        "init": meta.get("init"),
        "stage": meta.get("stage"),
        "step": meta.get("step"),
        "head": head,
        "lam": lam,
    }


def code_record() -> dict:
    """{"commit", "dirty"} of the source checkout this module runs from (None, None outside one)."""
    here = Path(__file__).parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10)
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    if head.returncode or status.returncode:
        return {"commit": None, "dirty": None}
    return {"commit": head.stdout.strip(), "dirty": bool(status.stdout.strip())}


def cpu_name(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """The CPU's model name with its x86 family and model ("AMD EPYC (family 26, model 2)": a
    virtual machine's name alone may not tell one generation from another), from /proc/cpuinfo on
    Linux, else what `platform` knows."""
    try:
        fields = {}
        for line in cpuinfo.read_text().splitlines():
            key, _, value = line.partition(":")
            if not key.strip():
                break  # the first processor's block
            fields.setdefault(key.strip(), value.strip())
    except OSError:
        fields = {}
    if "model name" not in fields:
        return platform.processor() or platform.machine()
    if "cpu family" in fields and "model" in fields:
        return f"{fields['model name']} (family {fields['cpu family']}, model {fields['model']})"
    return fields["model name"]


def provenance(policy) -> dict:
    """The record above for `policy` (an acting object; a `Policy` loaded from a run names it)."""
    import torch

    run = getattr(policy, "run", None)
    return {
        "policy": policy_record(run) if run is not None else None,
        "code": code_record(),
        "torch": torch.__version__,
        "cpu": cpu_name(),
        "torch_threads": torch.get_num_threads(),
    }
