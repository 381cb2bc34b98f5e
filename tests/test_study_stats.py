"""Statistics of the multi-seed study on synthetic eval.json results (deterministic seeds)."""

import math

import numpy as np
import pytest

from test_paired import result
from unilact.errors import UnilactError
from unilact.eval.study_stats import (
    detectable_difference,
    evaluation_std,
    hierarchical_difference,
    pooled_seed_std,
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
    a = [policy({"reach-v3": 35, "push-v3": 30, "drawer-close-v3": 10})] * 3
    b = [policy({"reach-v3": 25, "push-v3": 20, "drawer-close-v3": 10})] * 3
    d = hierarchical_difference(a, b, seen=True, n_boot=2000)
    assert d["diff"] == pytest.approx(0.2) and 0 < d["lo"] < 0.2 < d["hi"] and d["differs"]
    assert d["tasks"] == ["reach-v3", "push-v3"] and d["seeds_a"] == 3 and d["episodes_per_task"] == 50
    # paired: only the 10 layouts per task where they differ vary (width ≈ 4 · sqrt(0.2 · 0.8 / 100) = 0.16);
    # two unpaired 60% vs 40% means over 100 episodes each would give ≈ 4 · sqrt(2 · 0.24 / 100) = 0.28
    assert 0.12 < d["hi"] - d["lo"] < 0.2
    unseen = hierarchical_difference(a, b, seen=False, n_boot=2000)
    assert unseen["diff"] == unseen["lo"] == unseen["hi"] == 0.0 and not unseen["differs"]
    assert hierarchical_difference(a, b, tasks=["push-v3"], n_boot=500)["diff"] == pytest.approx(0.2)


def test_identical_policies_give_an_interval_around_zero():
    rng = np.random.default_rng(0)
    seeds = [result({t: list(rng.random(50) < 0.5) for t in ("reach-v3", "push-v3")}, SEEN) for _ in range(3)]
    d = hierarchical_difference(seeds, seeds, seen=True, n_boot=2000)
    assert d["diff"] == 0.0 and d["lo"] < 0 < d["hi"] and not d["differs"]


def test_seed_variance_widens_the_interval():
    b = [policy({"reach-v3": 25, "push-v3": 25})] * 3
    steady = [policy({"reach-v3": 30, "push-v3": 30})] * 3  # every seed 60%
    spread = [policy({"reach-v3": k, "push-v3": k}) for k in (20, 30, 40)]  # 40, 60, 80%: the same mean
    d_steady = hierarchical_difference(steady, b, seen=True, n_boot=2000)
    d_spread = hierarchical_difference(spread, b, seen=True, n_boot=2000)
    assert d_steady["diff"] == pytest.approx(d_spread["diff"]) == pytest.approx(0.1)
    assert d_spread["hi"] - d_spread["lo"] > 2 * (d_steady["hi"] - d_steady["lo"])
    assert d_steady["differs"] and not d_spread["differs"]  # 3 seeds that far apart cannot tell 10 points apart


def test_results_on_other_layouts_are_refused():
    a = [policy({"reach-v3": 30, "push-v3": 30})]
    other = result({t: [True] * 50 for t in ("reach-v3", "push-v3")}, SEEN, seed0=7)
    with pytest.raises(UnilactError, match="not paired: reach-v3 ran on other layouts"):
        hierarchical_difference(a, [policy({"reach-v3": 1, "push-v3": 1}), other], seen=True)
    with pytest.raises(UnilactError, match="need results of both variants"):
        hierarchical_difference(a, [], seen=True)


def test_pooled_sigma_and_detectable_difference():
    sigma, dof = pooled_seed_std([[0.4, 0.5, 0.6], [0.1, 0.2, 0.3], [0.9]])  # a lone seed adds nothing
    assert sigma == pytest.approx(0.1) and dof == 4
    assert pooled_seed_std([[0.5]]) == (None, 0)
    z = 1.959964 + 0.841621
    assert detectable_difference(0.03, 3) == pytest.approx(z * 0.03 * math.sqrt(2 / 3), rel=1e-5)
    assert seeds_needed(0.03, 0.10) == 2 and seeds_needed(0.06, 0.10) == math.ceil(2 * (z * 0.6) ** 2)
    # issue 14's arithmetic: 7 seen tasks at p = 0.5, 50 episodes: the difference of two means has SE 0.038
    seven = result({f"t{i}": list(np.arange(50) < 25) for i in range(7)}, {f"t{i}" for i in range(7)})
    assert evaluation_std(seven) * math.sqrt(2) == pytest.approx(math.sqrt(2 * 0.25 / (7 * 50)))
