"""Statistics of the multi-seed study on synthetic eval.json results (deterministic seeds)."""

import json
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
    welch_se_df,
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
    assert (d["method"], d["df"], d["pooled"]) == ("t", 2.0, False) and "training seeds" in d["covers"]
    # the seeds' seen means are 0.6, 0.6, 0.6 and 0.41, 0.40, 0.39: Welch, a's variance 0, b's sd 0.01, t(0.975, 2)
    half = 4.3027 * 0.01 / math.sqrt(3)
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
    assert two["method"] == "t" and two["df"] == 1 and two["pooled"]  # one seed against two: the variance of the two
    wide = seed_difference(
        a, [policy({"reach-v3": 0, "push-v3": 0}), policy({"reach-v3": 50, "push-v3": 50})], seen=True
    )
    assert (wide["lo"], wide["hi"]) == (-1.0, 1.0) and not wide["differs"]  # t(0.975, 1) = 12.7: cut to the range


def test_a_side_without_a_spread_of_its_own_takes_the_familys_pooled_variance():
    """Four variants at two seeds: a pair with a spread on both sides is Welch on its own seeds (df 2,
    whatever the family); a side with one seed takes σ pooled over the family (df 4), 1/S_a + 1/S_b."""
    family = [[policy({"reach-v3": m + k, "push-v3": m + k}) for k in (-2, 2)] for m in (20, 25, 30, 35)]
    d = seed_difference(family[3], family[0], seen=True, family=family)
    assert (d["method"], d["df"], d["pooled"]) == ("t", 2.0, False) and d["covers"] == COVERS["t"]
    assert d == seed_difference(family[3], family[0], seen=True)  # the family is not used
    one = [policy({"reach-v3": 10, "push-v3": 10})]
    two_one = seed_difference(family[1], one, seen=True, family=[*family, one])
    assert (two_one["method"], two_one["df"], two_one["pooled"]) == ("t", 4, True)  # a lone seed adds no df
    assert two_one["covers"] == COVERS["pooled"] and "assumed equal" in two_one["covers"]
    # each variant's two seeds are its mean ± 4 points: Σ (x - x̄)² = 4 · 2 · 0.04², σ² = that / 4
    half = 2.7764 * math.sqrt(4 * 2 * 0.04**2 / 4 * (1 / 2 + 1 / 1))
    assert two_one["diff"] == pytest.approx(0.3) and two_one["hi"] - two_one["diff"] == pytest.approx(half, rel=1e-3)
    lone = [policy({"reach-v3": 12, "push-v3": 12})]
    both = seed_difference(lone, one, seen=True, family=[*family, one, lone])
    assert (both["method"], both["df"]) == ("t", 4) and both["pooled"]  # one seed each, σ of the family
    assert both["hi"] - both["diff"] == pytest.approx(2.7764 * math.sqrt(4 * 2 * 0.04**2 / 4 * 2), rel=1e-3)


def test_the_pairs_own_lists_are_found_in_the_family_by_value():
    """a and b loaded again (other dicts, the same results) are not added to the family a second time."""
    family = [[policy({"reach-v3": m + k, "push-v3": m + k}) for k in (-2, 2)] for m in (20, 25)]
    one = [policy({"reach-v3": 10, "push-v3": 10})]
    reloaded = json.loads(json.dumps([*family, one]))
    d = seed_difference(reloaded[0], reloaded[2], seen=True, family=[*family, one])
    assert d["df"] == 2 and d["pooled"]  # two variants of two seeds, each counted once (by identity: df 3)


def test_each_pair_keeps_its_own_seed_variance():
    """One variant's seeds 30 points apart, two steady ones: the steady pair's interval is its own
    (a few points), not the spread-out one's; the spread-out pair's is Welch's at df ≈ 1. Pooled over
    the three (df 3), both would read ±27 points."""
    spread = [policy({"reach-v3": k, "push-v3": k}, n=200) for k in (120, 180)]  # 60, 90%
    steady = [policy({"reach-v3": k, "push-v3": k}, n=200) for k in (160, 161)]  # 80.0, 80.5%
    level = [policy({"reach-v3": k, "push-v3": k}, n=200) for k in (159, 160)]  # 79.5, 80.0%
    family = [spread, steady, level]
    calm = seed_difference(steady, level, seen=True, family=family)
    se, df = welch_se_df(np.array([0.8, 0.805]), np.array([0.795, 0.8]))
    assert calm["df"] == pytest.approx(df) and df == pytest.approx(2.0) and not calm["pooled"]
    assert calm["hi"] - calm["diff"] == pytest.approx(t_quantile(0.975, df) * se) and calm["hi"] - calm["lo"] < 0.05
    wide = seed_difference(spread, steady, seen=True, family=family)
    se, df = welch_se_df(np.array([0.6, 0.9]), np.array([0.8, 0.805]))
    assert wide["df"] == pytest.approx(df) and 1.0 <= df < 1.01 and not wide["pooled"]
    assert wide["lo"] == pytest.approx(max(-1.0, wide["diff"] - t_quantile(0.975, df) * se))


def unequal_results(rng, reps: int, seeds: int, sigmas: tuple[float, ...], episodes: int = 400):
    """`reps` studies of variants with the same true seen mean (50%) and per-seed spread `sigmas` (std of
    a seed's mean): each seed solves the first k of each task's layouts, k from N(50%, σ), so the seeds'
    means are 0.5 + N(0, σ²) to 1/episodes."""
    k = np.clip(
        np.rint(episodes * (0.5 + rng.normal(0, 1, (reps, len(sigmas), seeds)) * np.asarray(sigmas)[:, None])),
        0,
        episodes,
    ).astype(int)
    return [[[policy({"reach-v3": int(x), "push-v3": int(x)}, n=episodes) for x in v] for v in study] for study in k]


def test_intervals_cover_when_one_variant_spreads_more_than_the_others():
    """σ 10, 1 and 1 points at two seeds, the truth a - b = 0: Welch's 95% interval contains it about
    94% of the time for the spread-out pair (experiments/study-intervals), where the pooled interval
    of the three (df 3) did in about 80%, and 98% for the steady pair, where pooled was over 99%."""
    studies = unequal_results(np.random.default_rng(7), reps=300, seeds=2, sigmas=(0.10, 0.01, 0.01))
    covered = {
        pair: np.mean([not seed_difference(f[pair[0]], f[pair[1]], seen=True, family=f)["differs"] for f in studies])
        for pair in ((0, 1), (1, 2))
    }
    assert 0.91 <= covered[(0, 1)] <= 0.98, covered
    assert 0.92 <= covered[(1, 2)] <= 0.99, covered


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


def null_results(
    rng, reps: int, seeds: int, tasks: int = 7, episodes: int = 50, skill_sd: float = 0.5, variants: int = 2
):
    """`reps` studies of `variants` variants that are the same policy class: per task a base rate,
    per layout a difficulty every policy shares (the same layout seeds), per policy seed a skill on
    the logit scale. -> (per study, per variant, the seeds' eval.json-like results), the seeds' spread."""
    base = np.linspace(-0.5, 2.5, tasks)[:, None]
    layout = rng.normal(0.0, 1.0, (reps, 1, 1, tasks, episodes))
    skill = rng.normal(0.0, skill_sd, (reps, variants, seeds, 1, 1))
    success = rng.random(layout.shape[:1] + skill.shape[1:3] + layout.shape[3:]) < 1 / (
        1 + np.exp(-(base + layout + skill))
    )
    spread = float(np.sqrt(success.mean((-1, -2)).var(-1, ddof=1).mean()))  # std over seeds of a split mean
    names = [f"task-{k}" for k in range(tasks)]
    layouts = [list(range(1000 * k, 1000 * k + episodes)) for k in range(tasks)]

    def as_results(per_seed):  # (seeds, tasks, episodes) -> one result per seed
        return [
            {
                "tasks": {
                    t: {
                        "seen": True,
                        "rate": float(o.mean()),
                        "episodes": episodes,
                        "per_episode": [{"seed": s, "success": v} for s, v in zip(layouts[k], o.tolist(), strict=True)],
                    }
                    for k, (t, o) in enumerate(zip(names, seed, strict=True))
                }
            }
            for seed in per_seed
        ]

    return [[as_results(study[v]) for v in range(variants)] for study in success], spread


@pytest.mark.parametrize("seeds", [2, 3])
def test_false_positive_rate_at_two_and_three_seeds_is_at_most_nominal(seeds):
    """Two variants of one distribution, with a seed-to-seed spread of ~8 points (like 73.4 / 85.4%
    at two seeds of one protocol): at α = 0.05 at most about 5% of comparisons may call a difference
    (Welch with equal variances is conservative at two seeds: about 2%, experiments/study-intervals).
    A bootstrap that resamples 2-3 seeds called one in ~19% / ~11% of them."""
    studies, spread = null_results(np.random.default_rng(seeds), reps=500, seeds=seeds)
    assert 0.06 < spread < 0.10
    calls = [seed_difference(a, b, seen=True)["differs"] for a, b in studies]
    assert 0.005 <= np.mean(calls) <= 0.08, np.mean(calls)


@pytest.mark.parametrize("seeds", [2, 3])
def test_false_positive_rate_in_a_family_is_at_most_nominal(seeds):
    """Four variants of one distribution (8-point seed spread), every pair on its own seeds: each
    pair calls a difference in at most about 5% of studies."""
    studies, spread = null_results(np.random.default_rng(10 + seeds), reps=200, seeds=seeds, variants=4)
    assert 0.06 < spread < 0.10
    calls = [
        seed_difference(f[a], f[b], seen=True, family=f)["differs"]
        for f in studies
        for a, b in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
    ]
    assert 0.005 <= np.mean(calls) <= 0.08, np.mean(calls)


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
    # unequal σ: the Welch df of two seeds a side falls towards 1, and the figure grows far past the equal case's
    assert detectable_difference(0.1475, 2, sigma_b=0.004) > 2.5 * detectable_difference(0.1475 / math.sqrt(2), 2)
    for sigma in (0.03, 0.06):  # the fewest seeds whose detectable difference reaches 10 points
        n = seeds_needed(sigma, 0.10)
        assert detectable_difference(sigma, n) <= 0.10 < (detectable_difference(sigma, n - 1) if n > 2 else 1)
    assert seeds_needed(0.03, 0.10) == 3
    # 7 seen tasks at p = 0.5, 50 episodes: the difference of two means has SE 0.038
    seven = result({f"t{i}": list(np.arange(50) < 25) for i in range(7)}, {f"t{i}" for i in range(7)})
    assert evaluation_std(seven) * math.sqrt(2) == pytest.approx(math.sqrt(2 * 0.25 / (7 * 50)))


def test_the_detectable_difference_is_at_the_intervals_own_df_and_se():
    """mdd = δ(df) · se of the interval itself: Welch's df and standard error, so the figure and the
    interval cannot read two σ or two df; with equal σ and seeds, `detectable_difference` agrees."""
    a = [policy({"reach-v3": k, "push-v3": k}) for k in (20, 24)]
    b = [policy({"reach-v3": k, "push-v3": k}) for k in (30, 34)]
    d = seed_difference(a, b, seen=True, family=[a, b, [policy({"reach-v3": 0, "push-v3": 50})] * 2])
    assert d["df"] == pytest.approx(2.0) and d["sigma_a"] == pytest.approx(d["sigma_b"]) == pytest.approx(
        0.08 / math.sqrt(2)
    )
    assert d["mdd"] == pytest.approx(detectable_difference(d["sigma_a"], 2), rel=1e-6)
    assert d["mdd"] == pytest.approx(5.6535 * d["se"], rel=1e-4)  # δ at df 2
    assert seeds_needed(d["sigma_a"], 0.10, sigma_b=d["sigma_b"]) == seeds_needed(d["sigma_a"], 0.10)
