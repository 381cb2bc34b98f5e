"""Paired evaluation: the same layouts for every policy, paired-bootstrap differences, the pipeline's table."""

import json

import numpy as np
import pytest

from unilact.config import load_config
from unilact.errors import UnilactError
from unilact.eval.paired import format_difference, paired_bootstrap, paired_difference, percentile_interval


def test_paired_bootstrap_known_cases():
    same = paired_bootstrap([np.array([1, 0, 1, 0])], [np.array([1, 0, 1, 0])])
    assert same["diff"] == same["lo"] == same["hi"] == 0.0 and not same["differs"]
    always = paired_bootstrap([np.ones(10, bool), np.ones(4, bool)], [np.zeros(10, bool), np.zeros(4, bool)])
    assert always["diff"] == always["lo"] == always["hi"] == 1.0 and always["differs"]
    assert always["groups"] == 2 and always["episodes"] == 14
    # the mean over groups of per-group differences (groups weigh the same, like the per-task means)
    assert paired_bootstrap([np.ones(10), np.zeros(2)], [np.zeros(10), np.zeros(2)])["diff"] == 0.5
    a, b = [np.arange(20) % 3 == 0], [np.arange(20) % 2 == 0]
    assert paired_bootstrap(a, b, seed=1) == paired_bootstrap(a, b, seed=1)  # deterministic
    with pytest.raises(UnilactError, match="group 0 has 3 and 2 episodes"):
        paired_bootstrap([np.ones(3)], [np.ones(2)])


def test_an_interval_ending_at_a_float_round_off_of_zero_is_no_difference():
    # the replicates are sums of per-task fractions: a replicate that is exactly 0 can be -1e-18
    boot = np.r_[np.linspace(-0.2, -0.01, 95), np.full(5, -1e-18)]
    lo, hi, differs = percentile_interval(boot, 0.95)
    assert hi == 0.0 and not differs
    assert percentile_interval(boot - 1e-3, 0.95)[2]  # a real gap below 0 still differs


def test_a_real_case_whose_interval_ended_at_minus_1e_18_is_no_difference():
    rng = np.random.default_rng(0)  # 7 tasks x 50 episodes: the interval's upper end came out -9.7e-19
    for _ in range(331):  # the 331st draw of 7 tasks, each b's then a's 50 outcomes
        pairs = [(rng.random(50) < 0.5, rng.random(50) < 0.5) for _ in range(7)]
    b, a = [p[0] for p in pairs], [p[1] for p in pairs]
    d = paired_bootstrap(a, b, n_boot=2000, seed=0)
    assert d["hi"] == 0.0 and not d["differs"] and d["diff"] == pytest.approx(-0.0714, abs=1e-4)


def test_pairing_tells_apart_what_unpaired_intervals_cannot():
    """Layouts that are easy for both policies: B solves the first 25 of 50, A those and 5 more.
    Unpaired, 60% vs 50% is well inside the noise; paired, A is never worse on any layout."""
    from unilact.eval.rollout import wilson

    b = np.arange(50) < 25
    a = np.arange(50) < 30
    d = paired_bootstrap([a], [b])
    assert d["diff"] == pytest.approx(0.1) and d["lo"] > 0 and d["differs"]
    lo_a, _ = wilson(30, 50)
    _, hi_b = wilson(25, 50)
    assert lo_a < hi_b  # the two Wilson intervals overlap
    noisy = paired_bootstrap([np.roll(a, 7)], [b])  # the same rates on unrelated layouts: no difference
    assert not noisy["differs"] and "no difference" in format_difference(noisy)


def result(successes: dict[str, list[bool]], seen: set[str], seed0: int = 0) -> dict:
    """An eval.json-like result: per task, episode i on layout seed seed0 + 1000 k + i."""
    from unilact.eval.rollout import wilson

    tasks = {}
    for k, (t, s) in enumerate(successes.items()):
        eps = [{"episode": i, "seed": seed0 + 1000 * k + i, "success": bool(v), "steps": 1} for i, v in enumerate(s)]
        tasks[t] = {
            "successes": int(sum(s)),
            "episodes": len(s),
            "rate": float(np.mean(s)),
            "ci95": list(wilson(int(sum(s)), len(s))),
            "seen": t in seen,
            "per_episode": eps,
        }

    def mean(which):
        rates = [r["rate"] for r in tasks.values() if which is None or r["seen"] == which]
        return float(np.mean(rates)) if rates else None

    return {"tasks": tasks, "seen": mean(True), "unseen": mean(False), "overall": mean(None)}


def test_paired_difference_needs_the_same_layouts():
    a = result({"reach-v3": [True] * 4, "drawer-close-v3": [False] * 4}, {"reach-v3"})
    b = result({"reach-v3": [False] * 4, "drawer-close-v3": [False] * 4}, {"reach-v3"})
    assert paired_difference(a, b, seen=True)["diff"] == 1.0
    assert paired_difference(a, b, seen=False)["diff"] == 0.0
    with pytest.raises(UnilactError, match="not paired: reach-v3 ran on other layouts"):
        paired_difference(a, result({"reach-v3": [True] * 4, "drawer-close-v3": [False] * 4}, {"reach-v3"}, seed0=7))
    no_unseen = result({"reach-v3": [True] * 4}, {"reach-v3"})
    assert paired_difference(no_unseen, no_unseen, seen=False) is None


@pytest.mark.parametrize(
    "key, a_value, b_value",
    [
        ("max_steps", 150, 250),
        ("decode", True, False),
        ("camera", "near", "workspace"),
        ("instructions", "train", "held_out"),
        ("execute_setting", None, 2),
    ],
)
def test_evaluations_with_other_settings_are_refused_naming_the_field(key, a_value, b_value):
    a = result({"reach-v3": [True] * 4}, {"reach-v3"})
    b = result({"reach-v3": [False] * 4}, {"reach-v3"})
    base = {
        "seed": 0,
        "episodes": 4,
        "max_steps": 150,
        "execute": 5,
        "execute_setting": None,
        "camera": "near",
        "resolution": 64,
        "instructions": "train",
        "decode": True,
    }
    a["settings"], b["settings"] = {**base, key: a_value}, {**base, key: b_value}
    named = "execute" if key == "execute_setting" else key
    with pytest.raises(UnilactError, match=rf"other settings \(settings.{named}\w*: {a_value!r} vs {b_value!r}\)"):
        paired_difference(a, b)
    del b["settings"][key]  # written before the key was recorded: what both have is compared
    assert paired_difference(a, b)["diff"] == 1.0


def test_whole_chunk_execution_pairs_policies_of_other_chunks():
    a, b = (result({"reach-v3": [True] * 4}, {"reach-v3"}) for _ in range(2))
    a["settings"], b["settings"] = {"execute": 5, "execute_setting": None}, {"execute": 3, "execute_setting": None}
    assert paired_difference(a, b)["diff"] == 0.0
    del a["settings"]["execute_setting"]  # older: only what was executed is known
    with pytest.raises(UnilactError, match=r"settings.execute: 5 vs 3"):
        paired_difference(a, b)


def test_pipeline_report_gives_paired_differences(tmp_path):
    from unilact.pipeline import write_pipeline_report

    cfg = load_config("smoke", ["eval.baselines=[rgb,none,none-ft]"])  # seen: reach-v3; unseen: drawer-close-v3
    rng = np.random.default_rng(0)
    for name, p in (("unilact", 0.9), ("rgb", 0.5), ("none", 0.5), ("none-ft", 0.3)):
        r = result({t: list(rng.random(20) < p) for t in ("reach-v3", "drawer-close-v3")}, {"reach-v3"})
        (tmp_path / f"eval-{name}").mkdir()
        (tmp_path / f"eval-{name}" / "eval.json").write_text(json.dumps(r))
    (tmp_path / "pipeline.json").write_text(json.dumps({"stages": {}}))
    text = write_pipeline_report(tmp_path, cfg).read_text()
    assert "Paired differences" in text and "| difference | seen | unseen |" in text
    assert "Coverage: intervals over episodes only; training-seed variance not included" in text
    assert "Policy head: the cpu presets' skip route" in text  # the smoke preset's head, from its config
    rows = [ln for ln in text.splitlines() if ln.startswith("| ") and " − " in ln]
    total, ft = cfg.pretrain.steps + cfg.finetune.steps, cfg.finetune.steps  # both no-latent budgets have a row
    assert [r.split(" | ")[0] for r in rows] == [
        "| UniLACT (unilarn latents) − RGB-only latents (Moto-style)",
        f"| UniLACT (unilarn latents) − no latent pretraining ({total} steps)",
        f"| RGB-only latents (Moto-style) − no latent pretraining ({total} steps)",
        f"| UniLACT (unilarn latents) − no latent pretraining ({ft} steps)",
        f"| RGB-only latents (Moto-style) − no latent pretraining ({ft} steps)",
    ]
    a, b = (json.loads((tmp_path / f"eval-{n}" / "eval.json").read_text()) for n in ("unilact", "none"))
    assert format_difference(paired_difference(a, b, seen=True)) in rows[1]
    assert f"as `none-ft`, {ft}" in text
    text = write_pipeline_report(tmp_path, load_config("smoke", ["eval.baselines=[rgb,none]"])).read_text()
    assert "none-ft" not in text  # a row the config does not train is neither shown nor described


def test_every_policy_of_a_comparison_is_evaluated_on_the_same_layouts(tmp_path, monkeypatch):
    """The pipeline's and ablate's eval stages all run with one eval config and episode count, and
    the layouts are a function of (eval.seed, task, episode) alone, whatever the policy."""
    from unilact import ablate, pipeline

    calls = []
    monkeypatch.setattr(
        pipeline,
        "evaluate_stage",
        lambda run, out, cfg, progress, episodes=None: calls.append((run, cfg.eval, episodes)),
    )
    cfg = load_config("smoke", ["eval.pipeline_episodes=3"])
    for p in (
        pipeline.build_pipeline(tmp_path / "p", cfg, progress=False),
        pipeline.build_pipeline(tmp_path / "p", cfg, progress=False, lane="baselines"),
        ablate.build_ablation(
            tmp_path / "a", cfg, seeds=2, tables=["modality"], dataset=tmp_path / "d", progress=False
        ),
    ):
        for name, fn in p.stages:
            if name.startswith("eval-"):
                fn()
    assert len(calls) == 1 + 2 + 6 * 2 and len({(repr(ev), n) for _, ev, n in calls}) == 1 and calls[0][2] == 3


def test_two_policies_run_the_same_layout_seeds(tmp_path):
    from test_rollout import ConstantPolicy
    from unilact.eval.rollout import evaluate

    kw = dict(episodes=2, max_steps=2, resolution=32, videos_per_task=0, progress=False)
    a = evaluate(ConstantPolicy(value=0.5), ["reach-v3"], tmp_path / "a", **kw)
    b = evaluate(ConstantPolicy(chunk=3, value=-0.5), ["reach-v3"], tmp_path / "b", **kw)
    seeds = [[e["seed"] for e in r["tasks"]["reach-v3"]["per_episode"]] for r in (a, b)]
    assert seeds[0] == seeds[1] and len(set(seeds[0])) == 2
    assert paired_difference(a, b)["diff"] == 0.0


def test_paired_difference_pairs_tasks_by_name_not_by_listing_order():
    a = result({"reach-v3": [True] * 4, "push-v3": [False] * 4}, {"reach-v3", "push-v3"})
    b = result({"reach-v3": [False] * 4, "push-v3": [False] * 4}, {"reach-v3", "push-v3"})
    b_reordered = {**b, "tasks": dict(reversed(list(b["tasks"].items())))}
    assert paired_difference(a, b_reordered)["diff"] == paired_difference(a, b)["diff"] == 0.5
    with pytest.raises(UnilactError, match="not paired: tasks"):
        paired_difference(a, result({"reach-v3": [True] * 4}, {"reach-v3"}))
