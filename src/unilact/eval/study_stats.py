"""Statistics of a multi-seed study (`unilact study`, docs/study.md): seeds are the unit of replication.

    seed_interval([0.41, 0.47, 0.44])        # mean over seeds, Student-t 95% interval
    seed_difference(unilact, rgb, True, family=[none, unilact, rgb])   # a - b, seen tasks, Welch over seeds
    detectable_difference(sigma=0.03, seeds=3)   # the smallest a - b found 80% of the time at alpha 0.05

A variant's success on a split is the mean over its seeds of the mean over tasks of the per-task
success rate. Every policy of a study runs the same layout seeds (episode j of a task is one scene
for all of them; results on other layouts are refused, `paired.aligned_outcomes`), so the layouts'
own difficulty is the same in every seed's mean and cancels in a difference. What remains to vary
between two variants' means is each seed's term: its training seed and its own evaluation noise
over those episodes. The interval of a - b is therefore a t interval on the per-seed means, and
each side keeps its own seed variance: Welch's standard error sqrt(s_a²/S_a + s_b²/S_b) with the
Welch–Satterthwaite degrees of freedom (s_a²/S_a + s_b²/S_b)² / Σ (s²/S)² / (S - 1). Variants of
one recipe need not spread alike over seeds (at all demos of the strong-budget study one variant's
seeds were 14.75 points apart, the others' 0.40 and 0.20): a variance pooled over them gave the
spread-out pair ±27 points where its own seeds support ±130, and the steady pair ±27 where its own
support ±2. experiments/study-intervals simulates both at 2, 3 and 5 seeds: Welch covers a 95%
interval 93.9-97.9% of the time with equal or unequal variances, the pooled interval 76.9-85.7% for a
spread-out variant against a steady one (and 99.5-100.0% for two steady ones). The t quantile at that df carries the uncertainty of the seed variance itself, which
resampling two or three seeds cannot (a bootstrap over 2-3 seeds underestimates their variance by
(S - 1) / S and put 19% / 11% of null comparisons outside their intervals; tests/test_study_stats.py
simulates it).

A side with one seed, or with every seed at 0% (or 100%: a floor such as the unseen tasks nothing
solves, which says nothing about the seed variance), has no variance of its own: then the pair
takes the seed variance pooled over every variant of its comparison family with a spread (all
variants of one `unilact compare` call, or of one study budget), Σ_v Σ_s (x_vs - x̄_v)² over df =
Σ_v (S_v - 1), and the standard error σ · sqrt(1/S_a + 1/S_b): equal seed variance assumed, and the
result says so (`pooled`). Only when no variant of the family has a spread is there no seed
variance to estimate: then the interval is the paired bootstrap over episodes
(`paired.paired_bootstrap`), which covers evaluation noise only (`covers`).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from unilact.errors import UnilactError
from unilact.eval.paired import aligned_outcomes, paired_bootstrap


@functools.lru_cache(maxsize=256)
def t_quantile(p: float, df: float) -> float:
    """Quantile `p` of Student's t with `df` degrees of freedom, fractional for Welch (scipy.stats.t)."""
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


def seed_outcomes(
    a: list[dict], b: list[dict], seen: bool | None = None, tasks: list[str] | None = None, across: tuple[str, ...] = ()
) -> tuple[list[str], list[np.ndarray], list[np.ndarray]]:
    """(tasks, per task a (S_a, E_t) and b (S_b, E_t) success arrays) of two variants' per-seed
    eval.json results, every one checked against a[0]: same tasks, same layout seeds."""
    if not a or not b:
        raise UnilactError(f"seed_difference: need results of both variants, got {len(a)} and {len(b)} seeds")
    ref = a[0]
    names = None
    per_a, per_b = [], []
    for group, out in ((a, per_a), (b, per_b)):
        for r in group:
            names, _, outcomes = aligned_outcomes(ref, r, seen, across)
            out.append(outcomes)
    keep = [i for i, t in enumerate(names) if tasks is None or t in tasks]
    stack = [[np.stack([o[i] for o in per]).astype(float) for i in keep] for per in (per_a, per_b)]
    return [names[i] for i in keep], stack[0], stack[1]


def split_seed_means(
    results: list[dict],
    ref: dict,
    seen: bool | None = None,
    tasks: list[str] | None = None,
    across: tuple[str, ...] = (),
) -> np.ndarray:
    """(S,) each seed's mean over the split's tasks (or `tasks` only) of its per-task success rate,
    from the per-episode outcomes, every result checked against `ref` (`paired.aligned_outcomes`)."""
    means = []
    for r in results:
        names, _, outcomes = aligned_outcomes(ref, r, seen, across)
        keep = [o for t, o in zip(names, outcomes, strict=True) if tasks is None or t in tasks]
        means.append(float(np.mean([np.asarray(o, float).mean() for o in keep])) if keep else np.nan)
    return np.asarray(means, float)


def _same_results(g: list[dict], f: list[dict]) -> bool:
    """Whether two per-seed lists hold the same eval results, compared by value: a caller may build
    a variant's list anew for the pair and for its family, or load it again from disk, and counting
    it twice would double its df."""
    return g is f or g == f


def family_seed_ss(
    family: list[list[dict]],
    ref: dict,
    seen: bool | None = None,
    tasks: list[str] | None = None,
    across: tuple[str, ...] = (),
) -> tuple[float, int]:
    """(Σ_v Σ_s (x_vs - x̄_v)², Σ_v (S_v - 1)) of the per-seed split means over the variants of
    `family` with two seeds or more: the within-variant sum of squares and its degrees of freedom.
    A variant whose every seed scores 0% (or every seed 100%), e.g. on unseen tasks nothing solves,
    is left out: that is a floor or a ceiling, not a seed spread of 0, and counting it would shrink
    σ for the others."""
    ss, df = 0.0, 0
    for results in family:
        if len(results) >= 2:
            x = split_seed_means(results, ref, seen, tasks, across)
            if x.max() == 0.0 or x.min() == 1.0:  # at the floor or the ceiling on every seed
                continue
            ss += float(((x - x.mean()) ** 2).sum())
            df += len(x) - 1
    return ss, df


def _has_spread(x: np.ndarray) -> bool:
    """Whether per-seed means can estimate a seed variance: two seeds or more, not all at 0% (a
    floor) nor all at 100% (a ceiling)."""
    return len(x) >= 2 and not (x.max() == 0.0 or x.min() == 1.0)


def welch_se_df(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(Welch's standard error of mean(x) - mean(y), its Welch–Satterthwaite degrees of freedom):
    sqrt(v_x + v_y) with v = s² / n, and (v_x + v_y)² / (v_x² / (n_x - 1) + v_y² / (n_y - 1)),
    which lies between min(n - 1) and n_x + n_y - 2. Both sides need two values or more."""
    terms = [(float(np.var(z, ddof=1)) / len(z), len(z) - 1) for z in (np.asarray(x, float), np.asarray(y, float))]
    se2 = terms[0][0] + terms[1][0]
    if se2 == 0.0:  # no spread on either side: the df of a zero variance, n_x + n_y - 2
        return 0.0, float(terms[0][1] + terms[1][1])
    return math.sqrt(se2), se2**2 / sum(v**2 / df for v, df in terms)


def seed_difference(
    a: list[dict],
    b: list[dict],
    seen: bool | None = None,
    tasks: list[str] | None = None,
    level: float = 0.95,
    n_boot: int = 10_000,
    seed: int = 0,
    across: tuple[str, ...] = (),
    family: list[list[dict]] | None = None,
) -> dict | None:
    """Variant a - variant b on the seen / unseen / all tasks (or `tasks` only), each a list of
    eval.json results (one per policy seed), with a t interval over the per-seed means.

    Returns {"diff", "lo", "hi", "level", "method", "df", "se", "pooled", "mdd", "sigma_a", "sigma_b",
    "covers", "tasks", "seeds_a", "seeds_b", "episodes_per_task", "differs"} (`differs`: the
    interval excludes 0), or None when there is no such task. diff = mean over tasks of (a's mean
    over seeds - b's) of the per-task success rate. method `t`: diff ± t(df) · se, cut at -1 and +1
    (the range of a difference of rates; few degrees of freedom can give a wider one). When both
    sides have a seed spread of their own (`_has_spread`), se and df are Welch's (`welch_se_df`):
    each side's own seed variance. Otherwise (`pooled`) se = σ · sqrt(1/S_a + 1/S_b), σ² the
    within-variant variance pooled over the variants of `family` with a spread (every variant of the
    comparison, each a list of per-seed results; a and b are added unless there, compared by value;
    default [a, b]), df = Σ_v (S_v - 1) over them: equal seed variance assumed. When no variant of
    the family has a spread, `episodes`: the paired bootstrap over episodes (`n_boot` replicates from
    `seed`), which leaves training-seed variance out (`covers` says what the interval covers).
    mdd: the smallest true a - b that this test finds with 80% power at 1 - level, δ(df) · se, at
    the interval's own df and se (σ_a, σ_b as measured: sigma_a, sigma_b, the stds of se); None for
    `episodes`. `across`: evaluation settings the results
    may differ in (`paired.check_same_settings`)."""
    names, xa, xb = seed_outcomes(a, b, seen, tasks, across)
    if not names:
        return None
    diff = float(np.mean([ta.mean() - tb.mean() for ta, tb in zip(xa, xb, strict=True)]))
    out = {
        "diff": diff,
        "level": level,
        "tasks": names,
        "seeds_a": len(a),
        "seeds_b": len(b),
        "episodes_per_task": int(xa[0].shape[1]),
    }
    ma = np.mean([ta.mean(-1) for ta in xa], axis=0)  # (S_a,) each seed's mean over tasks of its rates
    mb = np.mean([tb.mean(-1) for tb in xb], axis=0)
    if _has_spread(ma) and _has_spread(mb):
        se, df = welch_se_df(ma, mb)
        var_a, var_b, pooled = float(ma.var(ddof=1)), float(mb.var(ddof=1)), False
    else:
        family = [a, b] if family is None else list(family)
        family += [g for g in (a, b) if not any(_same_results(g, f) for f in family)]
        ss, df = family_seed_ss(family, a[0], seen, names, across)
        if df < 1:  # no variant with a seed spread: nothing to estimate a seed variance from
            d = paired_bootstrap([ta[0] for ta in xa], [tb[0] for tb in xb], n_boot=n_boot, seed=seed, level=level)
            return {
                **out,
                "lo": d["lo"],
                "hi": d["hi"],
                "differs": d["differs"],
                "method": "episodes",
                "df": None,
                "se": None,
                "pooled": None,
                "mdd": None,
                "sigma_a": None,
                "sigma_b": None,
                "n_boot": n_boot,
                "covers": COVERS["episodes"],
            }
        var_a = var_b = ss / df
        se, pooled = math.sqrt(var_a * (1 / len(ma) + 1 / len(mb))), True
    d = float(ma.mean() - mb.mean())
    half = t_quantile((1 + level) / 2, df) * se
    lo, hi = round(d - half, 12), round(d + half, 12)  # as `percentile_interval`, so an exact 0 stays 0
    lo, hi = max(lo, -1.0), min(hi, 1.0)  # a difference of success rates lies in [-1, 1]: at df 1-2 t can pass it
    return {
        **out,
        "lo": lo,
        "hi": hi,
        "differs": not lo <= 0.0 <= hi,
        "method": "t",
        "df": df,
        "se": se,
        "pooled": pooled,
        "mdd": _noncentrality(df, 1 - level, 0.8) * se,
        "sigma_a": math.sqrt(var_a),
        "sigma_b": math.sqrt(var_b),
        "covers": COVERS["pooled" if pooled else "t"],
    }


# What an interval of `seed_difference` covers, by method (and, for `t`, whether its variance was pooled):
# the line reports print beside it.
COVERS = {
    "t": "intervals over training seeds (Welch's t on the per-seed means: each variant's own seed variance, "
    "Welch–Satterthwaite degrees of freedom; each seed's evaluation noise inside its term)",
    "pooled": "intervals over training seeds with the seed variance pooled over every variant compared and "
    "assumed equal across them (a side with one seed, or every seed at 0% or 100%, has none of its "
    "own; each seed's evaluation noise inside its term)",
    "episodes": "intervals over episodes only; training-seed variance not included",
}


def pooled_t_interval(d: float, ss: float, df: int, n_a: int, n_b: int, level: float = 0.95) -> tuple[float, float]:
    """(lo, hi) of a difference of means `d` of groups of n_a and n_b values, by Student's t with a
    pooled within-group sum of squares `ss` over `df` degrees of freedom: d ± t(level, df) ·
    sqrt(ss / df · (1/n_a + 1/n_b)). The bounds are rounded to 12 decimals, as
    `percentile_interval` does, so an exact 0 stays 0."""
    if df < 1:
        raise UnilactError(f"pooled_t_interval: need df >= 1, got {df}")
    half = t_quantile((1 + level) / 2, df) * math.sqrt(ss / df * (1 / n_a + 1 / n_b))
    return round(d - half, 12), round(d + half, 12)


def t_difference(x: np.ndarray, y: np.ndarray, level: float = 0.95) -> tuple[float, float, int]:
    """(lo, hi, df) of mean(x) - mean(y) by Student's two-sample t with the pooled variance of x and
    y alone (`pooled_t_interval`, df = n_x + n_y - 2, at least 1)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    df = len(x) + len(y) - 2
    if df < 1:
        raise UnilactError(f"t_difference: need at least three values in all, got {len(x)} and {len(y)}")
    ss = float(((x - x.mean()) ** 2).sum() + ((y - y.mean()) ** 2).sum())
    return (*pooled_t_interval(float(x.mean() - y.mean()), ss, df, len(x), len(y), level), df)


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


def detectable_difference(
    sigma: float, seeds: int, alpha: float = 0.05, power: float = 0.8, sigma_b: float | None = None
) -> float | None:
    """Smallest difference of two variants' means over `seeds` seeds each, their seed stds `sigma`
    and `sigma_b` (default `sigma`), that the two-sided Welch test of `seed_difference` finds with
    probability `power` at `alpha`: δ · sqrt((σ² + σ_b²) / seeds), δ the noncentrality at which
    Student's noncentral t at the Welch–Satterthwaite df of those σ (2 (seeds - 1) when equal)
    reaches that power (the normal approximation, z_{1-α/2} + z_{power} = 2.80, is 2.0x too small
    at 2 seeds, 1.34x at 3). σ is the std over seeds of one policy's measured mean (training seed and
    evaluation noise). None below two seeds (no test)."""
    if seeds < 2:
        return None
    va, vb = sigma**2 / seeds, (sigma if sigma_b is None else sigma_b) ** 2 / seeds
    df = (va + vb) ** 2 / ((va**2 + vb**2) / (seeds - 1)) if va + vb > 0 else 2 * (seeds - 1)
    return _noncentrality(df, alpha, power) * math.sqrt(va + vb)


_LEGENDRE = np.polynomial.legendre.leggauss(400)  # nodes and weights on [-1, 1]


@functools.lru_cache(maxsize=1024)
def _noncentrality(df: float, alpha: float, power: float) -> float:
    """δ with P(|T'_{df, δ}| > t_{1-α/2, df}) = power. The power is integrated over R = sqrt(χ²_df),
    the t's denominator times sqrt(df): E_R[Φ(δ - c R/√df) + Φ(-δ - c R/√df)], by Gauss–Legendre on
    √df ± 12 (scipy.stats.nct returns NaN near df = 1, where a Welch df of two seeds a side lies)."""
    from scipy.optimize import brentq
    from scipy.special import ndtr
    from scipy.stats import chi

    x, w = _LEGENDRE
    lo, hi = max(0.0, math.sqrt(df) - 12.0), math.sqrt(df) + 12.0
    r = lo + (hi - lo) * (x + 1) / 2
    weights = w * (hi - lo) / 2 * chi.pdf(r, df)
    shift = t_quantile(1 - alpha / 2, df) * r / math.sqrt(df)

    def gap(delta: float) -> float:
        return float(weights @ (ndtr(delta - shift) + ndtr(-delta - shift))) - power

    top = t_quantile(1 - alpha / 2, df) + 4.0
    while gap(top) < 0:
        top *= 2
    return float(brentq(gap, 0.0, top, xtol=1e-10))


def seeds_needed(
    sigma: float, difference: float, alpha: float = 0.05, power: float = 0.8, sigma_b: float | None = None
) -> int:
    """Seeds per variant for `detectable_difference` to reach `difference` (at least 2)."""
    seeds = 2
    while detectable_difference(sigma, seeds, alpha, power, sigma_b) > difference and seeds < 100_000:
        seeds += 1
    return seeds
