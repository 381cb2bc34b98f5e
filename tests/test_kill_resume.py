"""The kill test (scripts/kill_test.py): the smoke pipeline killed with SIGKILL at 8 random moments,
resumed after each, ends with the weights and evaluations of an uninterrupted run and no temporary
left anywhere under its folder. Slow (two smoke pipelines and eight restarts, a few minutes on 2
cores): `pytest -m slow tests/test_kill_resume.py`."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "kill_test.py"


@pytest.mark.slow
def test_the_smoke_pipeline_killed_8_times_ends_as_an_uninterrupted_run(tmp_path):
    r = subprocess.run(
        [sys.executable, str(SCRIPT), "--runs", "1", "--kills", "8", "--out", str(tmp_path / "kt")],
        capture_output=True,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        timeout=3600,
    )
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert "| killed-0 |" in r.stdout and "PASS" in r.stdout


def _script():
    import importlib.util

    spec = importlib.util.spec_from_file_location("kill_test", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_kill_test_finds_every_kind_of_temporary_and_ignores_only_timings_and_the_run_folder(tmp_path):
    kt = _script()
    run = tmp_path / "run"
    for rel in (
        "a/model.safetensors.tmp-12-34",
        "data.cache.old-7/manifest.json",
        "data.cache.tmp-9/rgb.npy",
        "data/.staging/episode_000000.json",
        "data/.unilact-partial.json",
        "eval-x/eval.json",
    ):
        (run / rel).parent.mkdir(parents=True, exist_ok=True)
        (run / rel).write_text("{}")
    assert kt.leftovers(run) == [
        "run/a/model.safetensors.tmp-12-34",
        "run/data.cache.old-7",
        "run/data.cache.tmp-9",
        "run/data/.staging",
        "run/data/.unilact-partial.json",
    ]
    doc = {
        "wall_s": 1.0,
        "policy_s": 2.0,
        "env_steps_per_s": 3.0,
        "env_steps": 4,
        "policy": {"path": str(run / "finetune"), "lam": {"path": str(run / "lam"), "sha256": "x"}},
    }
    assert kt.normalise_eval(doc, run) == {
        "env_steps": 4,
        "policy": {"path": "<run>/finetune", "lam": {"path": "<run>/lam", "sha256": "x"}},
    }
    assert kt.stage_at_kill("[1/3] collect ...\n[1/3] collect: done in 0.1 min\n[2/3] cache ...\n", run) == "cache"
