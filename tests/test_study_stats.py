"""Statistics of the multi-seed study on synthetic eval.json results (deterministic seeds)."""

import math

import numpy as np
import pytest

from test_paired import result
from unilact.errors import UnilactError
from unilact.eval.study_stats import (
    COVERS,
    detectable_difference,
    evaluation_std,
    pooled_seed_std,
    seed_difference,
    seed_interval,
    seeds_needed,
    t_quantile,
)

SEEN = {"reach-v3", "push-v3"}


def policy(first: dict[str, int], n: int = 50) -> dict:
    """A result that solves the first `first[task]` of the `n` layouts of each task (same layouts for all)."""
    return result({t: list(np.arange(n) < k) for t, k in first.items()}, SEEN)


def test_t_quantiles_and_interval_over_seeds():
    for df, t in ((1, 12.706), (2, 4.303), (3, 3.182), (4, 2.776), (10, 2.228), (30, 2.042)):
        assert t_quantile(0.975, df) == pytest.approx(t, abs=5e-4)
    m = seed_interval([0.4, 0.5, 0.6])  # sd 0.1, half-width t(0.975, 2) * 0.1 / sqrt(3)
    assert m["mean"] == pytest.approx(0.5) and m["std"] == pytest.approx(0.1)
    assert m["hi"] - m["mean"] == pytest.approx(4.3027 * 0.1 / math.sqrt(3), rel=1e-4)
    assert seed_interval([0.3])["lo"] is None and seed_interval([])["mean"] is None


def test_a_known_difference_is_recovered():
    a = [policy({"reach-v3": 35 + k, "push-v3": 30 - k, "drawer-close-v3": 10}) for k in (-2, 0, 2)]
    b = [policy({"reach-v3": 25 + k, "push-v3": 20, "drawer-close-v3": 10}) for k in (1, 0, -1)]
    d = seed_difference(a, b, seen=True)
    assert d["diff"] == pytest.approx(0.2) and 0 < d["lo"] < 0.2 < d["hi"] and d["differs"]
    assert d["tasks"] == ["reach-v3", "push-v3"] and d["seeds_a"] == 3 and d["episodes_per_task"] == 50
    assert (d["method"], d["df"]) == ("t", 4) and "training seeds" in d["covers"]
    # the seeds' seen means are 0.6, 0.6, 0.6 and 0.41, 0.40, 0.39: pooled sd 0.01 / sqrt(2), t(0.975, 4)
    half = 2.7764 * math.sqrt((0.01**2 * 2) / 4 * (2 / 3))
    assert d["hi"] - d["diff"] == pytest.approx(half, rel=1e-3)
    unseen = seed_difference(a, b, seen=False)
    assert unseen["diff"] == unseen["lo"] == unseen["hi"] == 0.0 and not unseen["differs"]
    assert seed_difference(a, b, tasks=["push-v3"])["diff"] == pytest.approx(0.2)


def test_identical_policies_give_an_interval_around_zero():
    rng = np.random.default_rng(0)
    seeds = [result({t: list(rng.random(50) < 0.5) for t in ("reach-v3", "push-v3")}, SEEN) for _ in range(3)]
    d = seed_difference(seeds, seeds, seen=True)
    assert d["diff"] == 0.0 and d["lo"] < 0 < d["hi"] and not d["differs"]


def test_seed_variance_widens_the_interval():
    b = [policy({"reach-v3": 25, "push-v3": 25})] * 3
    steady = [policy({"reach-v3": 30 + k, "push-v3": 30 - k}) for k in (-1, 0, 1)]  # every seed 60%
    spread = [policy({"reach-v3": k, "push-v3": k}) for k in (20, 30, 40)]  # 40, 60, 80%: the same mean
    d_steady, d_spread = seed_difference(steady, b, seen=True), seed_difference(spread, b, seen=True)
    assert d_steady["diff"] == pytest.approx(d_spread["diff"]) == pytest.approx(0.1)
    assert d_spread["hi"] - d_spread["lo"] > 2 * (d_steady["hi"] - d_steady["lo"])
    assert d_steady["differs"] and not d_spread["differs"]  # 3 seeds that far apart cannot tell 10 points apart


def test_one_seed_a_side_falls_back_to_the_episodes_and_says_so():
    a, b = [policy({"reach-v3": 30, "push-v3": 30})], [policy({"reach-v3": 20, "push-v3": 20})]
    d = seed_difference(a, b, seen=True, n_boot=2000)
    assert d["method"] == "episodes" and d["df"] is None and d["covers"] == COVERS["episodes"]
    assert "training-seed variance not included" in d["covers"] and d["diff"] == pytest.approx(0.2) and d["differs"]
    two = seed_difference(a, [*b, policy({"reach-v3": 22, "push-v3": 18})], seen=True)
    assert two["method"] == "t" and two["df"] == 1  # one seed against two: the seed variance of the two
    wide = seed_difference(a, [policy({"reach-v3": 0, "push-v3": 0}), policy({"reach-v3": 50, "push-v3": 50})], seen=True)
    assert (wide["lo"], wide["hi"]) == (-1.0, 1.0) and not wide["differs"]  # t(0.975, 1) = 12.7: cut to the range


def test_the_seed_variance_is_pooled_over_the_family():
    """Four variants at two seeds: df = 4 for every pair, σ from all four, 1/S_a + 1/S_b of the pair."""
    family = [[policy({"reach-v3": m + k, "push-v3": m + k}) for k in (-2, 2)] for m in (20, 25, 30, 35)]
    d = seed_difference(family[3], family[0], seen=True, family=family)
    assert (d["method"], d["df"]) == ("t", 4) and "pooled over every variant" in d["covers"]
    # each variant's two seeds are its mean ± 4 points: Σ (x - x̄)² = 4 · 2 · 0.04², σ² = that / 4
    half = 2.7764 * math.sqrt(4 * 2 * 0.04**2 / 4 * (1 / 2 + 1 / 2))
    assert d["diff"] == pytest.approx(0.3) and d["hi"] - d["diff"] == pytest.approx(half, rel=1e-3)
    rebuilt = seed_difference(list(family[3]), list(family[0]), seen=True, family=[list(g) for g in family])
    assert rebuilt["df"] == 4 and rebuilt["hi"] == d["hi"]  # the pair's lists built anew are still in the family
    alone = seed_difference(family[3], family[0], seen=True)  # the pair alone: df 2, a wider t quantile
    assert alone["df"] == 2 and alone["hi"] - alone["lo"] > d["hi"] - d["lo"]
    one = [policy({"reach-v3": 10, "push-v3": 10})]
    two_one = seed_difference(family[1], one, seen=True, family=[*family, one])
    assert (two_one["method"], two_one["df"]) == ("t", 4)  # a lone seed adds no df, the pair takes the family's
    lone = [policy({"reach-v3": 12, "push-v3": 12})]
    both = seed_difference(lone, one, seen=True, family=[*family, one, lone])
    assert (both["method"], both["df"]) == ("t", 4) and both["covers"] == COVERS["t"]  # one seed each, σ of the family
    assert both["hi"] - both["diff"] == pytest.approx(2.7764 * math.sqrt(4 * 2 * 0.04**2 / 4 * 2), rel=1e-3)


def test_a_variant_at_a_floor_adds_nothing_to_the_pooled_variance():
    """Seeds that all score 0% (unseen tasks nothing solves) are a floor, not a seed spread of 0:
    pooled in, they would shrink σ and make a spread-out variant look significantly above them."""
    spread = [policy({"reach-v3": k, "push-v3": k}) for k in (0, 9, 10)]  # 0, 18, 20%
    floors = [[policy({"reach-v3": 0, "push-v3": 0})] * 3 for _ in range(2)]
    d = seed_difference(spread, floors[0], seen=True, family=[spread, *floors])
    assert d["df"] == 2  # only the spread-out variant's seeds estimate σ
    assert d["diff"] == pytest.approx(0.1267, abs=1e-3) and not d["differs"]
    assert d == seed_difference(spread, floors[0], seen=True)  # the same as the pair alone


# ---------------------------------------------------------------- under a known null


def null_results(rng, reps: int, seeds: int, tasks: int = 7, episodes: int = 50, skill_sd: float = 0.5,
                 variants: int = 2):  # fmt: skip
    """`reps` studies of `variants` variants that are the same policy class: per task a base rate,
    per layout a difficulty every policy shares (the same layout seeds), per policy seed a skill on
    the logit scale. -> (per study, per variant, the seeds' eval.json-like results), the seeds' spread."""
    base = np.linspace(-0.5, 2.5, tasks)[:, None]
    layout = rng.normal(0.0, 1.0, (reps, 1, 1, tasks, episodes))
    skill = rng.normal(0.0, skill_sd, (reps, variants, seeds, 1, 1))
    success = rng.random(layout.shape[:1] + skill.shape[1:3] + layout.shape[3:]) < 1 / (1 + np.exp(-(base + layout + skill)))
    spread = float(np.sqrt(success.mean((-1, -2)).var(-1, ddof=1).mean()))  # std over seeds of a split mean
    names = [f"task-{k}" for k in range(tasks)]
    layouts = [list(range(1000 * k, 1000 * k + episodes)) for k in range(tasks)]

    def as_results(per_seed):  # (seeds, tasks, episodes) -> one result per seed
        return [{"tasks": {t: {"seen": True, "rate": float(o.mean()), "episodes": episodes,
                               "per_episode": [{"seed": s, "success": v} for s, v in zip(layouts[k], o.tolist(), strict=True)]}
                           for k, (t, o) in enumerate(zip(names, seed, strict=True))}} for seed in per_seed]  # fmt: skip

    return [[as_results(study[v]) for v in range(variants)] for study in success], spread


@pytest.mark.parametrize("seeds", [2, 3])
def test_false_positive_rate_at_two_and_three_seeds_is_nominal(seeds):
    """Two variants of one distribution, with a seed-to-seed spread of ~8 points (like 73.4 / 85.4%
    at two seeds of one protocol): at α = 0.05 about 5% of comparisons may call a difference. A
    bootstrap that resamples 2-3 seeds called one in ~19% / ~11% of them."""
    studies, spread = null_results(np.random.default_rng(seeds), reps=500, seeds=seeds)
    assert 0.06 < spread < 0.10
    calls = [seed_difference(a, b, seen=True)["differs"] for a, b in studies]
    assert 0.02 <= np.mean(calls) <= 0.08, np.mean(calls)


@pytest.mark.parametrize("seeds", [2, 3])
def test_false_positive_rate_with_the_variance_pooled_over_a_family_is_nominal(seeds):
    """Four variants of one distribution (8-point seed spread), every pair's σ pooled over all four
    (df 4 at two seeds, 8 at three): each pair calls a difference in about 5% of studies."""
    studies, spread = null_results(np.random.default_rng(10 + seeds), reps=200, seeds=seeds, variants=4)
    assert 0.06 < spread < 0.10
    calls = [seed_difference(f[a], f[b], seen=True, family=f)["differs"] for f in studies
             for a, b in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))]  # fmt: skip
    assert 0.02 <= np.mean(calls) <= 0.08, np.mean(calls)


def test_results_on_other_layouts_are_refused():
    a = [policy({"reach-v3": 30, "push-v3": 30})]
    other = result({t: [True] * 50 for t in ("reach-v3", "push-v3")}, SEEN, seed0=7)
    with pytest.raises(UnilactError, match="not paired: reach-v3 ran on other layouts"):
        seed_difference(a, [policy({"reach-v3": 1, "push-v3": 1}), other], seen=True)
    with pytest.raises(UnilactError, match="need results of both variants"):
        seed_difference(a, [], seen=True)


def test_pooled_sigma_and_detectable_difference():
    sigma, dof = pooled_seed_std([[0.4, 0.5, 0.6], [0.1, 0.2, 0.3], [0.9]])  # a lone seed adds nothing
    assert sigma == pytest.approx(0.1) and dof == 4
    assert pooled_seed_std([[0.5]]) == (None, 0)
    z = 1.959964 + 0.841621  # the normal approximation, too small at few seeds
    for seeds, ratio in ((2, 2.018), (3, 1.342), (5, 1.143)):  # Student's noncentral t, df = 2 (S - 1)
        assert detectable_difference(0.03, seeds) == pytest.approx(ratio * z * 0.03 * math.sqrt(2 / seeds), rel=1e-3)
    assert detectable_difference(0.03, 1) is None
    for sigma in (0.03, 0.06):  # the fewest seeds whose detectable difference reaches 10 points
        n = seeds_needed(sigma, 0.10)
        assert detectable_difference(sigma, n) <= 0.10 < (detectable_difference(sigma, n - 1) if n > 2 else 1)
    assert seeds_needed(0.03, 0.10) == 3
    # 7 seen tasks at p = 0.5, 50 episodes: the difference of two means has SE 0.038
    seven = result({f"t{i}": list(np.arange(50) < 25) for i in range(7)}, {f"t{i}" for i in range(7)})
    assert evaluation_std(seven) * math.sqrt(2) == pytest.approx(math.sqrt(2 * 0.25 / (7 * 50)))
