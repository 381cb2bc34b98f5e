"""Statistics of a multi-seed study (`unilact study`, docs/study.md): seeds are the unit of replication.

    seed_interval([0.41, 0.47, 0.44])            # mean over seeds, Student-t 95% interval
    hierarchical_difference(unilact, rgb, True)  # lists of eval.json results, one per seed: a - b, seen tasks
    detectable_difference(sigma=0.03, seeds=3)   # the smallest a - b found 80% of the time at alpha 0.05

A variant's success on a split is the mean over its seeds of the mean over tasks of the per-task
success rate. The paired difference of two variants is bootstrapped at both levels: each replicate
resamples the seeds of each variant with replacement (independently: seed s of one variant shares
nothing with seed s of another) and the episode indices within each task, the same indices for
every seed of both variants, since every policy of a study runs the same layout seeds (episode j of
a task is one scene for all of them). Results on other layouts are refused (`paired.aligned_outcomes`).
"""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np

from unilact.errors import UnilactError
from unilact.eval.paired import aligned_outcomes, percentile_interval


def t_quantile(p: float, df: int) -> float:
    """Quantile `p` of Student's t with `df` degrees of freedom (scipy.stats.t)."""
    from scipy.stats import t

    if df < 1 or not 0 < p < 1:
        raise ValueError(f"t_quantile: need df >= 1 and 0 < p < 1, got df={df}, p={p}")
    return float(t.ppf(p, df))


def seed_interval(values: list[float], level: float = 0.95) -> dict:
    """Mean over seeds with its Student-t interval, mean ± t(level, n-1) · s / √n
    -> {"mean", "lo", "hi", "n", "std"}; the interval and std are None below two seeds."""
    x = np.asarray([v for v in values if v is not None], float)
    if len(x) == 0:
        return {"mean": None, "lo": None, "hi": None, "n": 0, "std": None}
    mean = float(x.mean())
    if len(x) < 2:
        return {"mean": mean, "lo": None, "hi": None, "n": 1, "std": None}
    std = float(x.std(ddof=1))
    half = t_quantile((1 + level) / 2, len(x) - 1) * std / math.sqrt(len(x))
    return {"mean": mean, "lo": mean - half, "hi": mean + half, "n": len(x), "std": std}


def mean_rate(per_task: dict, which: bool | None) -> float | None:
    """The mean of the tasks' success rates over the seen (True), unseen (False) or all (None)
    tasks of an eval result's `tasks`; None when there is no such task."""
    rates = [t["rate"] for t in per_task.values() if which is None or t["seen"] == which]
    return float(np.mean(rates)) if rates else None


def seed_outcomes(a: list[dict], b: list[dict], seen: bool | None = None,
                  tasks: list[str] | None = None) -> tuple[list[str], list[np.ndarray], list[np.ndarray]]:  # fmt: skip
    """(tasks, per task a (S_a, E_t) and b (S_b, E_t) success arrays) of two variants' per-seed
    eval.json results, every one checked against a[0]: same tasks, same layout seeds."""
    if not a or not b:
        raise UnilactError(f"hierarchical_difference: need results of both variants, got {len(a)} and {len(b)} seeds")
    ref = a[0]
    names = None
    per_a, per_b = [], []
    for group, out in ((a, per_a), (b, per_b)):
        for r in group:
            names, _, outcomes = aligned_outcomes(ref, r, seen)
            out.append(outcomes)
    keep = [i for i, t in enumerate(names) if tasks is None or t in tasks]
    stack = [[np.stack([o[i] for o in per]).astype(float) for i in keep] for per in (per_a, per_b)]
    return [names[i] for i in keep], stack[0], stack[1]


def hierarchical_difference(a: list[dict], b: list[dict], seen: bool | None = None, tasks: list[str] | None = None,
                            n_boot: int = 10_000, seed: int = 0, level: float = 0.95) -> dict | None:  # fmt: skip
    """Variant a - variant b on the seen / unseen / all tasks (or `tasks` only), each a list of
    eval.json results (one per policy seed), with a hierarchical paired-bootstrap interval.

    Returns {"diff", "lo", "hi", "level", "n_boot", "tasks", "seeds_a", "seeds_b",
    "episodes_per_task", "differs"} (`differs`: the interval excludes 0), or None when there is no
    such task. diff = mean over tasks of (a's mean over seeds - b's) of the per-task success rate."""
    names, xa, xb = seed_outcomes(a, b, seen, tasks)
    if not names:
        return None
    rng = np.random.default_rng(seed)
    pick_a = rng.integers(0, len(a), size=(n_boot, len(a)))  # seeds drawn per replicate, for all tasks
    pick_b = rng.integers(0, len(b), size=(n_boot, len(b)))
    boot = np.zeros(n_boot)
    for ta, tb in zip(xa, xb, strict=True):  # ta (S_a, E), tb (S_b, E)
        eps = rng.integers(0, ta.shape[1], size=(n_boot, ta.shape[1]))  # the same episodes for both variants
        rate_a, rate_b = ta[:, eps].mean(-1).T, tb[:, eps].mean(-1).T  # (n_boot, S)
        boot += np.take_along_axis(rate_a, pick_a, 1).mean(1) - np.take_along_axis(rate_b, pick_b, 1).mean(1)
    lo, hi, differs = percentile_interval(boot / len(xa), level)
    diff = float(np.mean([ta.mean() - tb.mean() for ta, tb in zip(xa, xb, strict=True)]))
    return {"diff": diff, "lo": lo, "hi": hi, "level": level, "n_boot": n_boot, "tasks": names,
            "seeds_a": len(a), "seeds_b": len(b), "episodes_per_task": int(xa[0].shape[1]),
            "differs": differs}  # fmt: skip


def percent(x: float | None) -> str:
    """A fraction as `70.9` (percent, one decimal), `–` for None."""
    return "–" if x is None else f"{100 * x:.1f}"


def seed_mean_text(m: dict, missing: str = "missing", cut: bool = False) -> str:
    """A `seed_interval` as `70.9 [62.0, 79.8]`, `70.9 (1 seed)`, or `missing` without seeds;
    `cut`: clip the interval to [0, 100] (a t-interval over a few seeds can pass either end)."""
    if m["mean"] is None:
        return missing
    if m["lo"] is None:
        return f"{percent(m['mean'])} (1 seed)"
    lo, hi = (max(0.0, m["lo"]), min(1.0, m["hi"])) if cut else (m["lo"], m["hi"])
    return f"{percent(m['mean'])} [{percent(lo)}, {percent(hi)}]"


def pooled_seed_std(groups: list[list[float]]) -> tuple[float | None, int]:
    """Pooled std over seeds, sqrt(Σ_g Σ_s (x_gs - x̄_g)² / Σ_g (n_g - 1)), of several groups
    (e.g. variants) -> (σ, degrees of freedom); None when no group has two seeds."""
    ss, dof = 0.0, 0
    for g in groups:
        x = np.asarray([v for v in g if v is not None], float)
        if len(x) >= 2:
            ss += float(((x - x.mean()) ** 2).sum())
            dof += len(x) - 1
    return (math.sqrt(ss / dof), dof) if dof else (None, 0)


def evaluation_std(result: dict, seen: bool | None = True) -> float | None:
    """Binomial std of one policy's split mean from its evaluation episodes alone:
    sqrt(Σ_t p_t (1 - p_t) / n_t) / K over the split's K tasks."""
    rates = [(r["rate"], r["episodes"]) for r in result["tasks"].values() if seen is None or r["seen"] == seen]
    if not rates:
        return None
    return math.sqrt(sum(p * (1 - p) / n for p, n in rates)) / len(rates)


def detectable_difference(sigma: float, seeds: int, alpha: float = 0.05, power: float = 0.8) -> float:
    """Smallest difference of two variants' means over `seeds` seeds each that a two-sided test at
    `alpha` finds with probability `power`: (z_{1-α/2} + z_{power}) · σ · sqrt(2 / seeds), where σ
    is the std over seeds of one policy's measured mean (training seed and evaluation noise)."""
    z = NormalDist().inv_cdf(1 - alpha / 2) + NormalDist().inv_cdf(power)
    return z * sigma * math.sqrt(2 / seeds)


def seeds_needed(sigma: float, difference: float, alpha: float = 0.05, power: float = 0.8) -> int:
    """Seeds per variant for `detectable_difference` to reach `difference`: ⌈2 (z_a + z_b)² σ² / d²⌉."""
    z = NormalDist().inv_cdf(1 - alpha / 2) + NormalDist().inv_cdf(power)
    return max(2, math.ceil(2 * (z * sigma / difference) ** 2))
