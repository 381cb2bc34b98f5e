"""Compare policies trained by hand: `unilact compare NAME=EVAL[,EVAL...] ...` (docs/eval.md).

    unilact compare none=runs/none-s0/eval,runs/none-s1/eval unilact=runs/u-s0/eval --out cmp.md

Each EVAL is an `eval.json` (or the folder holding one); several under one name are that
variant's training seeds. `unilact study` does the same for the cells it trains itself; this is
for runs made with `finetune` / `pretrain` and a preset of one's own (e.g. `cpu_long`).

Every result must record its evaluation settings and have run the same tasks on the same layout
seeds with the same ones (paired, `paired.aligned_outcomes`), by the same code and torch build, and
two policies of one latent variant must read the same LAM; no policy may be given twice
(`paired.check_comparable`). Otherwise the comparison is refused, naming both files, the field and
both values; `--across camera` (or `code`, `torch`, `lam`) compares across one on purpose (the
report says so);
`--tasks a,b` compares over those tasks only (each result must have run them). Reported:
- per name: the per-task success averaged over its seeds, and the seen / unseen mean with a
  Student-t 95% interval over seeds (none with one seed);
- per pair of names: a - b with its 95% interval over training seeds (Student t on the per-seed
  means, `study_stats.seed_difference`), the seed variance pooled over every name of the call with
  two seeds or more (df = Σ (seeds - 1) over them; equal seed variance across the names assumed),
  so a pair with one seed on a side, or on both, still gets the family's σ. When no name has two
  seeds it is the paired bootstrap over episodes, which holds both trained policies fixed: it says
  nothing about training-seed noise, and the report says so;
- with two seeds of some name: the pooled seed-to-seed σ of the seen mean and the smallest
  difference detectable at the seeds given (Student's noncentral t).
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np

from unilact.config import policy_head_line
from unilact.errors import UnilactError
from unilact.eval.paired import COMPARED_SETTINGS, aligned_outcomes, check_comparable, provenance_field
from unilact.eval.study_stats import (
    COVERS,
    detectable_difference,
    evaluation_std,
    mean_rate,
    pooled_seed_std,
    seed_difference,
    seed_interval,
    seed_mean_text,
    seeds_needed,
)
from unilact.eval.study_stats import percent as _pct

SPLITS = ("seen", "unseen")


def load_result(path: str | Path) -> dict:
    """The eval.json at `path` (a file, or a folder holding eval.json), checked to have per-episode outcomes."""
    path = Path(path)
    file = path / "eval.json" if path.is_dir() else path
    if not file.is_file():
        raise UnilactError(f"{file}: no such eval.json (pass the file or the folder `unilact eval --out` wrote)")
    try:
        result = json.loads(file.read_text())
    except json.JSONDecodeError as e:
        raise UnilactError(f"{file}: not JSON ({e})") from None
    tasks = result.get("tasks") if isinstance(result, dict) else None
    if not isinstance(tasks, dict) or not tasks:
        raise UnilactError(f"{file}: field 'tasks' is missing or empty; is this an `unilact eval` result?")
    for name, t in tasks.items():
        if not isinstance(t, dict) or not isinstance(t.get("per_episode"), list) or "seen" not in t:
            raise UnilactError(
                f"{file}: tasks.{name} has no 'per_episode' list or 'seen' flag; "
                "it cannot be paired (re-run `unilact eval`)"
            )
    return {**result, "file": str(file)}  # what a refusal names (`paired.check_comparable`)


def parse_spec(spec: str) -> tuple[str, list[str]]:
    """`NAME=A,B` -> ("NAME", ["A", "B"])."""
    name, sep, paths = spec.partition("=")
    files = [p for p in paths.split(",") if p]
    if not sep or not name or not files:
        raise UnilactError(f"compare: {spec!r} is not NAME=EVAL[,EVAL...] (e.g. none=runs/none-s0/eval)")
    return name, files


def restrict_tasks(result: dict, tasks: list[str], file: str) -> dict:
    """`result` with only `tasks` (in that order), its seen / unseen / overall means recomputed
    over them as `unilact eval` computes them (the mean of the tasks' rates); a task the result
    did not run is an error naming the file."""
    missing = [t for t in tasks if t not in result["tasks"]]
    if missing:
        raise UnilactError(f"compare: {file} has no task {', '.join(missing)} (it ran {', '.join(result['tasks'])})")
    kept = {t: result["tasks"][t] for t in tasks}
    means = {split: mean_rate(kept, which) for split, which in (("seen", True), ("unseen", False), ("overall", None))}
    return {**result, "tasks": kept, **means}


def load_groups(specs: list[str], tasks: list[str] | None = None) -> tuple[dict[str, list[dict]], dict[str, list[str]]]:
    """({name: [result per seed]}, {name: [its files]}) of `NAME=EVAL,...` arguments, in their order;
    with `tasks`, each result restricted to those (`restrict_tasks`: e.g. a 10-task pipeline
    evaluation against 7-task runs of the seen tasks)."""
    groups, files = {}, {}
    for spec in specs:
        name, paths = parse_spec(spec)
        if name in groups:
            raise UnilactError(f"compare: name {name!r} is given twice; list all its seeds in one NAME=A,B,...")
        results = [load_result(p) for p in paths]
        if tasks:
            results = [restrict_tasks(r, tasks, p) for r, p in zip(results, paths, strict=True)]
        groups[name], files[name] = results, paths
    if len(groups) < 1:
        raise UnilactError("compare: give at least one NAME=EVAL")
    return groups, files


def _check_paired(groups: dict[str, list[dict]], files: dict[str, list[str]], across: tuple[str, ...] = ()) -> None:
    """Every two results of the call comparable (`paired.check_comparable`) and paired (`aligned_outcomes`)."""
    named = [
        {**r, "file": f"{f} ({name})"}
        for name, results in groups.items()
        for r, f in zip(results, files[name], strict=True)
    ]
    settings = tuple(k for k in across if k in COMPARED_SETTINGS)
    for a, b in itertools.combinations(named, 2):
        try:
            check_comparable(a, b, across)
            aligned_outcomes(a, b, across=settings)
        except UnilactError as e:
            raise UnilactError(f"compare: {e}") from None


def compare_results(
    groups: dict[str, list[dict]],
    files: dict[str, list[str]] | None = None,
    n_boot: int = 10_000,
    seed: int = 0,
    across: tuple[str, ...] = (),
) -> dict:
    """The comparison's summary (units: success fractions in [0, 1]; ci95 = [lo, hi]). `across`:
    evaluation settings the results differ in on purpose (e.g. `camera`; `paired.check_same_settings`)."""
    files = files or {n: [f"{n}[{i}]" for i in range(len(rs))] for n, rs in groups.items()}
    _check_paired(groups, files, across)
    settings_across = tuple(k for k in across if k in COMPARED_SETTINGS)
    ref = next(iter(groups.values()))[0]
    tasks = list(ref["tasks"])
    seen = {t: bool(ref["tasks"][t]["seen"]) for t in tasks}
    variants = {}
    for name, results in groups.items():
        per_seed = [{t: float(r["tasks"][t]["rate"]) for t in tasks} for r in results]
        variants[name] = {
            "files": files[name],
            "seeds": len(results),
            "per_seed": per_seed,
            "per_task": {t: float(np.mean([s[t] for s in per_seed])) for t in tasks},
            "episodes_per_task": sorted({int(r["tasks"][t]["episodes"]) for r in results for t in tasks}),
            "heads": list(
                dict.fromkeys(
                    policy_head_line(r["policy"]["head"])
                    for r in results
                    if (r.get("policy") or {}).get("head") is not None
                )
            ),
            **{split: seed_interval([r.get(split) for r in results]) for split in SPLITS},
        }
    pairs, family = [], list(groups.values())  # the seed variance is pooled over every variant of the call
    for a, b in itertools.combinations(groups, 2):
        for split in SPLITS:
            d = seed_difference(
                groups[a],
                groups[b],
                seen=split == "seen",
                n_boot=n_boot,
                seed=seed,
                across=settings_across,
                family=family,
            )
            if d is not None:
                pairs.append(
                    {
                        "a": a,
                        "b": b,
                        "split": split,
                        "diff": d["diff"],
                        "ci95": [d["lo"], d["hi"]],
                        "differs": d["differs"],
                        "seeds_a": d["seeds_a"],
                        "seeds_b": d["seeds_b"],
                        "method": d["method"],
                        "df": d["df"],
                    }
                )
    sigma, dof = pooled_seed_std([[r.get("seen") for r in rs] for rs in groups.values()])
    noise = [x for rs in groups.values() for r in rs if (x := evaluation_std(r, seen=True)) is not None]
    sigma_eval = float(np.sqrt(np.mean(np.square(noise)))) if noise else None
    seeds = min(len(rs) for rs in groups.values())
    spread = {
        "sigma": sigma,
        "dof": dof,
        "sigma_eval": sigma_eval,
        "seeds": seeds,
        "mdd": None,
        "seeds_for_10_points": None,
    }
    if sigma is not None:
        used = max(sigma, sigma_eval or 0.0)
        spread.update(mdd=detectable_difference(used, seeds), seeds_for_10_points=seeds_needed(used, 0.10))
    values = {
        k: sorted(
            {
                repr((r.get("settings") or {}).get(k) if k in COMPARED_SETTINGS else provenance_field(r, k))
                for rs in groups.values()
                for r in rs
            }
        )
        for k in across
    }
    return {
        "units": "success fractions in [0, 1]; ci95 = [lo, hi]",
        "tasks": tasks,
        "seen": seen,
        "across": values,
        "variants": variants,
        "pairs": pairs,
        "seed_spread": spread,
        "n_boot": n_boot,
        "boot_seed": seed,
    }


def head_lines(s: dict) -> list[str]:
    """The policy head of every variant (from its eval.json files' `policy.head`): one line when they
    all have the same, else one per variant; eval.json files written before it was recorded say so."""
    heads = {name: v.get("heads") or [] for name, v in s["variants"].items()}
    distinct = list(dict.fromkeys(h for hs in heads.values() for h in hs))
    if not distinct:
        return [
            "Policy head: not recorded in these eval.json files (written before evaluations recorded their policy)."
        ]
    if len(distinct) == 1 and all(heads.values()):
        return [distinct[0]]
    return [
        f"- {name}: {'; '.join(hs) if hs else 'policy head not recorded (an older eval.json)'}"
        for name, hs in heads.items()
    ]


def interval_coverage(pairs: list[dict]) -> str:
    """One line: what the pairs' intervals cover (`study_stats.COVERS`; pairs without `method`, from
    a summary written before it was recorded, are the t method unless both sides have one seed)."""
    methods = {p.get("method") or ("episodes" if p["seeds_a"] + p["seeds_b"] < 3 else "t") for p in pairs}
    if methods == {"t"}:
        return f"Coverage: {COVERS['t']}."
    if methods == {"episodes"}:
        return f"Coverage: {COVERS['episodes']} (one trained policy a side)."
    return (
        f"Coverage: {COVERS['t']}; where both sides have one seed and no variant has two, {COVERS['episodes']} "
        "(those rows' seeds read 1 vs 1)."
    )


def _mean(m: dict) -> str:
    """`70.9 [62.0, 79.8]` cut at 0 and 100, `70.9 (1 seed)`, `–` without seeds."""
    return seed_mean_text(m, missing="–", cut=True)


def _short(task: str) -> str:
    return task.removesuffix("-v3")


def compare_markdown(s: dict) -> str:
    """The summary as a Markdown report: per-task table, split means, paired differences, seed spread."""
    seen_tasks = [t for t in s["tasks"] if s["seen"][t]]
    unseen_tasks = [t for t in s["tasks"] if not s["seen"][t]]
    order = seen_tasks + unseen_tasks
    splits = [sp for sp, ts in zip(SPLITS, (seen_tasks, unseen_tasks), strict=True) if ts]
    lines = [
        "# Comparison of evaluated policies (`unilact compare`)",
        "",
        "Success in %, each variant's per-task rate averaged over its seeds; every result ran the same "
        "layout seeds (paired).",
        "",
        "| variant | seeds | "
        + " | ".join(_short(t) + ("" if s["seen"][t] else " (unseen)") for t in order)
        + "".join(f" | {sp}" for sp in splits)
        + " |",
        "|---" * (len(order) + 2 + len(splits)) + "|",
    ]
    for name, v in s["variants"].items():
        cells = [f"{100 * v['per_task'][t]:.0f}" for t in order]
        lines.append(
            f"| {name} | {v['seeds']} | " + " | ".join(cells) + "".join(f" | {_mean(v[sp])}" for sp in splits) + " |"
        )
    lines += ["", *head_lines(s)]
    for key, values in (s.get("across") or {}).items():
        field = f"settings.{key}" if key in COMPARED_SETTINGS else key
        lines += [
            "",
            f"Compared across {field} ({', '.join(values)}): the results were evaluated with "
            "different values of it on purpose, so each difference includes that change.",
        ]
    eps = sorted({e for v in s["variants"].values() for e in v["episodes_per_task"]})
    lines += [
        "",
        f"Episodes per task: {', '.join(map(str, eps))}. {' / '.join(splits).capitalize()}: mean over "
        "seeds with its Student-t 95% interval (none with one seed; cut at 0 and 100).",
        "",
    ]
    if s["pairs"]:
        lines += [
            "## Paired differences",
            "",
            "Points, a − b, with a 95% interval: over training seeds, Student t on the per-seed means with "
            "the seed variance pooled over every variant above that has two seeds or more (each seed's "
            "evaluation noise inside its term; df = Σ (seeds − 1) over those variants, the same for every "
            "row; equal seed variance across the variants assumed), or, when no variant has two seeds, the "
            f"paired bootstrap over episodes ({s['n_boot']:,} replicates).",
            "",
            f"{interval_coverage(s['pairs'])}",
            "",
            "| a − b | split | seeds | difference |",
            "|---|---|---|---|",
        ]
        for p in s["pairs"]:
            lo, hi = p["ci95"]
            text = f"{100 * p['diff']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]" + (
                "" if p["differs"] else ", no difference"
            )
            lines.append(f"| {p['a']} − {p['b']} | {p['split']} | {p['seeds_a']} vs {p['seeds_b']} | {text} |")
        lines.append("")
    sp = s["seed_spread"]
    lines += ["## Seed spread", ""]
    if sp["sigma"] is None:
        lines.append(
            "No variant has two seeds: the seed-to-seed spread is unmeasured, so no difference above can be "
            "read as one between variants."
        )
    else:
        dof = f"{sp['dof']} degree{'s' if sp['dof'] > 1 else ''} of freedom"
        power = (
            f"At {sp['seeds']} seeds per variant a difference of {_pct(sp['mdd'])} points is found 80% of the "
            "time by the t-test above (α 0.05, Student's noncentral t)"
            if sp["mdd"] is not None
            else "With one seed of some variant no detectable difference is given (its pairs still take the pooled σ "
            "above)"
        )
        lines.append(
            f"Pooled std over seeds of the seen mean: {_pct(sp['sigma'])} points ({dof}; the evaluation "
            f"episodes alone give {_pct(sp['sigma_eval'])}). {power}; "
            f"{sp['seeds_for_10_points']} seeds per variant resolve 10 points."
        )
    return "\n".join(lines) + "\n"


def plot_compare(s: dict, path: Path) -> None:
    """Per-task success per variant: bars at the seed mean, a dot per seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    order = [t for t in s["tasks"] if s["seen"][t]] + [t for t in s["tasks"] if not s["seen"][t]]
    names = list(s["variants"])
    width = 0.8 / len(names)
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(order)), 3.2))
    for k, name in enumerate(names):
        v = s["variants"][name]
        xs = np.arange(len(order)) + (k - (len(names) - 1) / 2) * width
        ax.bar(xs, [100 * v["per_task"][t] for t in order], width * 0.9, label=f"{name} ({v['seeds']} seed(s))")
        for seed_rates in v["per_seed"]:
            ax.plot(xs, [100 * seed_rates[t] for t in order], "k.", ms=3)
    n_seen = sum(s["seen"][t] for t in order)
    if 0 < n_seen < len(order):
        ax.axvline(n_seen - 0.5, color="grey", linestyle=":", linewidth=0.8)
    ax.set_xticks(range(len(order)), [_short(t) for t in order], rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.set_title("bars: mean over seeds; dots: each seed", fontsize=9)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)
