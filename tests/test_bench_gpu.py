"""benchmarks/bench_gpu.py at very small shapes on CPU: every section runs and reports its rows, the
budget guard skips with its reason, a failing section is recorded while the others run, and
out-of-memory halves the batch."""

import dataclasses
import json
import math
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_gpu  # noqa: E402

CPU = torch.device("cpu")
SMALL = dataclasses.replace(bench_gpu.TINY, steps=1, warmup=1, infer_reps=1, real_episodes=8, real_frames=16)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench_gpu")
    bench_gpu.run_all(SMALL, CPU, 600, root / "out.json", root, mode="tiny")
    return json.loads((root / "out.json").read_text())  # what was written, not the object in memory


def test_every_section_runs_and_reports_its_figures(report):
    sections = report["sections"]
    assert list(sections) == list(bench_gpu.SECTIONS)
    assert report["failed"] == {} and report["skipped"] == {}
    assert all(s["status"] == "ok" and s["seconds"] > 0 for s in sections.values())
    assert sections["peak"]["bf16_matmul_tflops"] > 0
    for name, variant in (
        ("stage1", "cached features"),
        ("stage2", "cached features"),
        ("stage3", "encoder every step"),
    ):
        s = sections[name]
        assert s["variant"] == variant  # the paper preset has data.feature_cache on; stage 3 runs the encoder
        assert s["batch"] == s["preset_batch"] == 4 and s["oom_batches"] == []
        assert s["samples_s"] == pytest.approx(4 / (s["step_ms"] / 1e3))
        assert s["gflop"] > 0 and s["mfu"] == pytest.approx(
            s["flops_s"] / (sections["peak"]["bf16_matmul_tflops"] * 1e12)
        )
        assert s["loss_finite"] and sum(s["sdpa_kernels"].values()) > 0
        assert s["peak_mem_gb"] is None and s["fused_adamw"] is False  # CUDA-only figures on CPU
    for prec in ("fp32", "bf16"):
        r = sections["inference"][prec]
        assert r["precision"] == prec and 0 < r["skip_latents_ms"] and 0 < r["kv_cache_ms"]
        assert r["kv_cache_vs_paper"] == pytest.approx(r["kv_cache_ms"] / 27.0)
    assert sections["inference"]["fp32"]["codes_equal"]
    for name in ("stage1", "stage2", "stage3"):
        r = sections["real_run"][name]
        assert r["finite"] and r["falling"] and r["points"] >= 2 and r["steps"] == SMALL.real_steps
    for name in ("stage1", "stage2"):
        r = sections["feature_cache"][name]
        assert r["ratio"] == pytest.approx(r["encoder_ms"] / r["cached_ms"])
        assert r["gflop_encoder"] > r["gflop_cached"] > 0  # the cache removes the frozen encoder's forward


def test_table_has_a_row_for_every_figure(report):
    table = bench_gpu.format_table(report)
    for needle in (
        "bf16 matmul peak",
        "stage1 UniLARN",
        "stage2 GPT latent",
        "stage3 GPT actions",
        "MFU",
        "peak mem",
        "fused AdamW",
        "SDPA",
        "batch 1, fp32",
        "batch 1, bf16",
        "vs paper 27 ms",
        "stage1 loss",
        "stage3 loss",
        "falling True",
        "stage1, batch 4",
        "ratio",
    ):
        assert needle in table, needle
    assert "FAILED" not in table and "skipped" not in table


def test_budget_skips_what_does_not_fit_and_a_failure_does_not_stop_the_rest(tmp_path, monkeypatch):
    def broken(ctx):
        raise RuntimeError("boom")

    monkeypatch.setitem(bench_gpu.SECTION_FNS, "peak", broken)
    out = tmp_path / "out.json"
    bench_gpu.run_all(SMALL, CPU, 3, out, tmp_path, sections=("peak", "stage1", "real_run"))
    rep = json.loads(out.read_text())
    assert rep["sections"]["peak"]["status"] == "failed" and rep["failed"]["peak"] == "RuntimeError: boom"
    for name in ("stage1", "real_run"):  # estimated 6 s and 31 s: neither fits in 3 s
        s = rep["sections"][name]
        assert s["status"] == "skipped" and s["estimate_s"] > 3
        assert s["reason"].startswith(f"estimated {s['estimate_s']:.0f} s") and "--budget-s 3" in s["reason"]
    table = bench_gpu.format_table(rep)
    assert "FAILED" in table and table.count("skipped") == 2


def test_out_of_memory_halves_the_batch_until_it_fits():
    tried = []

    def measure(ctx, name, b, cached):
        tried.append(b)
        if b > 3:
            raise torch.OutOfMemoryError("fake: does not fit")
        return {"batch": b}

    ctx = bench_gpu.Context(CPU, SMALL, (), Path("."))
    row = bench_gpu.fit_batch(ctx, "stage1", 16, True, measure=measure)
    assert tried == [16, 8, 4, 2] and row["batch"] == 2 and row["preset_batch"] == 16
    assert row["oom_batches"] == [16, 8, 4] and "did not fit" in row["batch_note"]


def test_curve_summary():
    down = bench_gpu.curve_summary([4.0, 3.0, 2.5, 2.0, 1.5, 3.5, 1.0, 1.0])  # quarters: [4, 3] and [1, 1]
    assert down["falling"] and down["first_quarter"] == 3.5 and down["last_quarter"] == 1.0
    assert not bench_gpu.curve_summary([1.0, 2.0, 3.0, 4.0])["falling"]
    bad = bench_gpu.curve_summary([3.0, math.nan, 1.0])
    assert not bad["finite"] and not bad["falling"]
    assert not bench_gpu.curve_summary([])["finite"]
