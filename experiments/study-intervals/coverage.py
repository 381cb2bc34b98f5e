"""Coverage of the study's 95% intervals over seeds when variants spread unequally over seeds.

    OMP_NUM_THREADS=1 .venv/bin/python experiments/study-intervals/coverage.py   # writes coverage.md, coverage.json

A family of three variants with the same true mean, each seed's split mean drawn as that mean plus
N(0, σ_v²); for each pair, how often the 95% interval of a − b contains the true 0, by the pooled
interval (the seed variance pooled over the three, df = Σ (S − 1), `study_stats.pooled_t_interval`)
and by Welch's (each side's own variance, Welch–Satterthwaite df, `study_stats.welch_se_df`), at 2,
3 and 5 seeds a variant. The intervals are computed vectorised here and checked against the
library's functions on the first replicates.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from scipy.stats import t

from unilact.eval.study_stats import pooled_t_interval, t_quantile, welch_se_df

HERE = Path(__file__).parent
REPS = 20_000
LEVEL = 0.95
SEEDS = (2, 3, 5)
# σ of each variant's per-seed mean, in points: equal; one variant ten times the others; the
# strong-budget study at all demos (docs/results/study-cpu-long: UniLACT, RGB-only, no latents).
PATTERNS = {
    "equal (5, 5, 5)": (5.0, 5.0, 5.0),
    "one 10x (10, 1, 1)": (10.0, 1.0, 1.0),
    "study-cpu-long, all demos (14.75, 0.40, 0.20)": (14.75, 0.40, 0.20),
}
PAIRS = ((0, 1), (0, 2), (1, 2))
CHECKED = 200  # replicates whose intervals are recomputed with the library's scalar functions


def intervals(x: np.ndarray, a: int, b: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{method: (lo, hi)} of mean(x_a) - mean(x_b) over the replicates of x (reps, variants, seeds)."""
    seeds = x.shape[-1]
    d = x[:, a].mean(-1) - x[:, b].mean(-1)
    ss = ((x - x.mean(-1, keepdims=True)) ** 2).sum((-1, -2))  # the within-variant sum of squares of the family
    df = x.shape[1] * (seeds - 1)
    half = t.ppf((1 + LEVEL) / 2, df) * np.sqrt(ss / df * 2 / seeds)
    va, vb = x[:, a].var(-1, ddof=1) / seeds, x[:, b].var(-1, ddof=1) / seeds
    dfw = (va + vb) ** 2 / ((va**2 + vb**2) / (seeds - 1))
    halfw = t.ppf((1 + LEVEL) / 2, dfw) * np.sqrt(va + vb)
    return {"pooled": (d - half, d + half), "welch": (d - halfw, d + halfw)}


def check(x: np.ndarray, a: int, b: int, got: dict) -> None:
    """The first CHECKED replicates' intervals equal the library's (`pooled_t_interval`, `welch_se_df`)."""
    seeds = x.shape[-1]
    for r in range(CHECKED):
        d = float(x[r, a].mean() - x[r, b].mean())
        ss = float(((x[r] - x[r].mean(-1, keepdims=True)) ** 2).sum())
        lo, hi = pooled_t_interval(d, ss, x.shape[1] * (seeds - 1), seeds, seeds, LEVEL)
        assert math.isclose(lo, got["pooled"][0][r], abs_tol=1e-9) and math.isclose(
            hi, got["pooled"][1][r], abs_tol=1e-9
        )
        se, df = welch_se_df(x[r, a], x[r, b])
        half = t_quantile((1 + LEVEL) / 2, df) * se
        assert math.isclose(d + half, got["welch"][1][r], abs_tol=1e-9), (r, d + half, got["welch"][1][r])


def main() -> None:
    rng = np.random.default_rng(0)
    rows = []
    for name, sigmas in PATTERNS.items():
        for seeds in SEEDS:
            x = rng.normal(0.0, 1.0, (REPS, 3, seeds)) * np.asarray(sigmas)[None, :, None]
            for a, b in PAIRS:
                got = intervals(x, a, b)
                check(x, a, b, got)
                cover = {m: float(np.mean((lo <= 0) & (0 <= hi))) for m, (lo, hi) in got.items()}
                width = {m: float(np.median(hi - lo) / 2) for m, (lo, hi) in got.items()}
                rows.append(
                    {
                        "pattern": name,
                        "sigmas": sigmas,
                        "seeds": seeds,
                        "pair": [a, b],
                        "coverage": cover,
                        "median_half_width": width,
                    }
                )
    (HERE / "coverage.json").write_text(json.dumps({"reps": REPS, "level": LEVEL, "rows": rows}, indent=1) + "\n")
    se = 100 * math.sqrt(LEVEL * (1 - LEVEL) / REPS)
    lines = [
        "# Coverage of 95% intervals over seeds, three variants of equal true mean",
        "",
        f"Written by `experiments/study-intervals/coverage.py` ({REPS:,} simulated studies per row, seed 0; a "
        f"coverage's standard error is about {se:.2f} points). σ in points of each variant's per-seed mean; "
        "pooled: the seed variance pooled over the three variants (df = 3 (S − 1)), as the study did; Welch: "
        "each pair's own seed variances, Welch–Satterthwaite df, as it does now. Half-width: the median, in "
        "points.",
        "",
        "| σ of the three variants | seeds | pair (σ_a, σ_b) | pooled coverage % | Welch coverage % | "
        "pooled half-width | Welch half-width |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        a, b = r["pair"]
        lines.append(
            f"| {r['pattern']} | {r['seeds']} | {r['sigmas'][a]:g}, {r['sigmas'][b]:g} | "
            f"{100 * r['coverage']['pooled']:.1f} | {100 * r['coverage']['welch']:.1f} | "
            f"{r['median_half_width']['pooled']:.1f} | {r['median_half_width']['welch']:.1f} |"
        )
    for m in ("pooled", "welch"):
        cov = [100 * r["coverage"][m] for r in rows]
        lines += [
            "",
            f"{'Pooled' if m == 'pooled' else 'Welch'}: coverage {min(cov):.1f}–{max(cov):.1f}% over every row.",
        ]
    (HERE / "coverage.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
