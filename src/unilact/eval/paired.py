"""Paired comparison of policies evaluated on the same layouts (docs/eval.md).

    a, b = json.load(open("eval-unilact/eval.json")), json.load(open("eval-none/eval.json"))
    d = paired_difference(a, b, seen=True)     # UniLACT - none on the seen tasks
    print(d["diff"], d["lo"], d["hi"])         # mean per-task success-rate difference, 95% interval

Every policy of a comparison runs the same evaluation layouts (`eval_seed`), so episode j of a task
is the same scene for both and the difference can be bootstrapped *paired*: each replicate
resamples episode indices within every task, the same indices for both policies. That removes the
layout-to-layout variance both share, which unpaired intervals (two Wilson intervals side by side)
count twice. A difference whose interval contains 0 is reported as no difference.

`paired_bootstrap` takes plain lists of per-episode outcome arrays (one per group, e.g. per task,
or per task and seed), so a multi-seed study can pool what it likes.
"""

from __future__ import annotations

import numpy as np

from unilact.errors import UnilactError


def percentile_interval(boot: np.ndarray, level: float) -> tuple[float, float, bool]:
    """(lo, hi, differs) of bootstrap replicates of a difference of success rates. The replicates
    are sums of fractions, so one that is exactly 0 can come out as ±1e-18: they are rounded to 12
    decimals first, or a 0 at the interval's end would read as a difference."""
    lo, hi = np.quantile(np.round(boot, 12), [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi), not lo <= 0.0 <= hi


def paired_bootstrap(a: list, b: list, n_boot: int = 10_000, seed: int = 0, level: float = 0.95) -> dict:
    """Mean over groups of the per-group success-rate difference a - b, with a paired-bootstrap
    interval.

    Args:
        a, b: one 1-D array of per-episode outcomes (bool or 0/1) per group (e.g. per task);
            a[i][j] and b[i][j] come from the same layout, so a[i] and b[i] have equal lengths.
        n_boot: bootstrap replicates; seed: their RNG seed (the result is deterministic);
        level: coverage of the percentile interval.
    Returns: {"diff", "lo", "hi", "level", "n_boot", "groups", "episodes", "differs"}; `differs`
    is False when the interval contains 0 (then the policies are not told apart)."""
    if len(a) != len(b) or not a:
        raise UnilactError(f"paired_bootstrap: need the same non-zero number of groups, got {len(a)} and {len(b)}")
    diffs = []
    for i, (x, y) in enumerate(zip(a, b, strict=True)):
        x, y = np.asarray(x, float).ravel(), np.asarray(y, float).ravel()
        if len(x) != len(y) or len(x) == 0:
            raise UnilactError(f"paired_bootstrap: group {i} has {len(x)} and {len(y)} episodes; pairs need equal, > 0")
        diffs.append(x - y)
    rng = np.random.default_rng(seed)
    boot = np.zeros(n_boot)
    for d in diffs:  # the same resampled indices serve both policies: they are applied to a - b
        boot += d[rng.integers(0, len(d), size=(n_boot, len(d)))].mean(axis=1)
    lo, hi, differs = percentile_interval(boot / len(diffs), level)
    diff = float(np.mean([d.mean() for d in diffs]))
    return {
        "diff": diff,
        "lo": lo,
        "hi": hi,
        "level": level,
        "n_boot": n_boot,
        "groups": len(diffs),
        "episodes": int(sum(len(d) for d in diffs)),
        "differs": differs,
    }


def episode_outcomes(result: dict, seen: bool | None = None) -> tuple[list[str], list[np.ndarray], list[list[int]]]:
    """(tasks, per-task success arrays, per-task layout seeds) of an `evaluate` result (eval.json);
    `seen` True / False keeps the seen / unseen tasks only."""
    tasks = [t for t, r in result["tasks"].items() if seen is None or r["seen"] == seen]
    per = [result["tasks"][t]["per_episode"] for t in tasks]
    return (
        tasks,
        [np.array([e["success"] for e in eps], bool) for eps in per],
        [[e["seed"] for e in eps] for eps in per],
    )


# Evaluation settings two results must share to be compared (eval.json `settings`): the layouts'
# base seed and seed stream, episodes per task, step limit, re-planning, envs in lockstep (one
# batched policy call: other numerics), camera, resolution, instructions, decoding.
COMPARED_SETTINGS = (
    "seed",
    "seed_stream",
    "episodes",
    "max_steps",
    "execute",
    "num_envs",
    "camera",
    "resolution",
    "instructions",
    "decode",
)
# What else `unilact compare` checks two results share (`check_comparable`), by the name `across` takes:
# the code that evaluated (commit and uncommitted changes), the torch build, and the LAM of two
# policies of one latent variant (policies of different variants have different LAMs by design).
PROVENANCE = ("code", "torch", "lam")


def check_same_settings(a: dict, b: dict, across: tuple[str, ...] = ()) -> None:
    """A `UnilactError` naming the first of COMPARED_SETTINGS whose values differ between two
    eval.json results, with both values. A key one of them lacks (written before it was recorded)
    is not compared, nor one in `across` (a comparison made across it on purpose, e.g. `camera`)."""
    for key in across:
        if key not in COMPARED_SETTINGS:
            raise UnilactError(f"across={key!r} is not an evaluation setting compared ({', '.join(COMPARED_SETTINGS)})")
    _check_settings(a, b, across)


def _check_settings(a: dict, b: dict, across: tuple[str, ...], strict: bool = False) -> None:
    """`check_same_settings` itself. Re-planning is compared as asked (`execute_setting`; None = every action of
    the chunk, whatever a policy's chunk), where both recorded it, else as executed. `strict`: a
    setting one of them lacks is refused too (`check_comparable`)."""
    sa, sb = a.get("settings") or {}, b.get("settings") or {}
    for key in (k for k in COMPARED_SETTINGS if k not in across):
        if key == "execute" and "execute_setting" in sa and "execute_setting" in sb:
            key = "execute_setting"
        if strict and (key in sa) != (key in sb):
            lacks = _file(b if key in sa else a, "one of them")
            raise UnilactError(
                f"{_pair(a, b)}not paired: {lacks} does not record settings.{key} (written before "
                "evaluations recorded it), so it cannot be checked to match; re-run its evaluation"
            )
        if key in sa and key in sb and sa[key] != sb[key]:
            raise UnilactError(
                f"{_pair(a, b)}not paired: they were evaluated with other settings (settings.{key}: "
                f"{sa[key]!r} vs {sb[key]!r})"
            )


def _file(result: dict, default: str = "") -> str:
    """The eval.json a result was read from (`compare.load_result` records it), else `default`."""
    return result.get("file") or default


def _pair(a: dict, b: dict) -> str:
    """`A and B: ` naming the files two results were read from, "" when neither names one."""
    fa, fb = _file(a), _file(b)
    return f"{fa or 'a result'} and {fb or 'a result'}: " if fa or fb else ""


def provenance_field(result: dict, key: str):
    """The PROVENANCE field `key` of an eval.json result (None: not recorded)."""
    if key == "code":
        code = result.get("code")
        return None if not code else (code.get("commit"), code.get("dirty"))
    if key == "torch":
        return result.get("torch")
    lam = (result.get("policy") or {}).get("lam")
    return lam.get("sha256") if lam else None


def check_comparable(a: dict, b: dict, across: tuple[str, ...] = ()) -> None:
    """Everything `unilact compare` requires of two eval.json results before pairing them, each
    refusal a `UnilactError` naming both files (their `file`) and the field: both record `settings`,
    each of COMPARED_SETTINGS in both and equal (`check_same_settings`); they are not one policy
    (policy.sha256); the same code (commit and uncommitted changes) and torch build evaluated them,
    where either records it; two policies of one latent variant read the same LAM (policy.lam.sha256).
    `across`: settings or PROVENANCE fields the comparison is made across on purpose."""
    for key in across:
        if key not in COMPARED_SETTINGS + PROVENANCE:
            raise UnilactError(f"across={key!r} is not a field compared ({', '.join(COMPARED_SETTINGS + PROVENANCE)})")
    for r, other in ((a, b), (b, a)):
        if not r.get("settings"):
            raise UnilactError(
                f"{_pair(a, b)}not paired: {_file(r, 'one of them')} records no `settings` (written "
                f"before evaluations recorded them), so it cannot be checked to pair with "
                f"{_file(other, 'the other')}; re-run its evaluation"
            )
    _check_settings(a, b, tuple(k for k in across if k in COMPARED_SETTINGS), strict=True)
    pa, pb = a.get("policy") or {}, b.get("policy") or {}
    if pa.get("sha256") and pa.get("sha256") == pb.get("sha256"):
        raise UnilactError(
            f"{_pair(a, b)}the same policy twice (policy.sha256 {pa['sha256'][:12]}…): another "
            "seed of a variant is another trained policy"
        )
    keys = [k for k in PROVENANCE if k not in across and (k != "lam" or pa.get("variant") == pb.get("variant"))]
    for key in keys:
        va, vb = provenance_field(a, key), provenance_field(b, key)
        if va is None and vb is None:
            continue
        field = {"code": "code (commit, uncommitted changes)", "torch": "torch", "lam": "policy.lam.sha256"}[key]
        if va is None or vb is None:
            lacks = _file(a if va is None else b, "one of them")
            raise UnilactError(
                f"{_pair(a, b)}not paired: {lacks} does not record {field}; pass --across {key} to compare them anyway"
            )
        if va != vb:
            raise UnilactError(
                f"{_pair(a, b)}not paired: {field} differs ({va!r} vs {vb!r}); pass --across {key} to "
                "compare across it on purpose"
            )


def aligned_outcomes(
    a: dict, b: dict, seen: bool | None = None, across: tuple[str, ...] = ()
) -> tuple[list[str], list[np.ndarray], list[np.ndarray]]:
    """(tasks, a's per-task success arrays, b's in the same task order) of two eval.json results,
    over their seen / unseen / all tasks. Results evaluated with other settings (`check_same_settings`)
    or that did not run the same tasks on the same layout seeds cannot be paired: a `UnilactError`
    says where they differ. `across`: settings the comparison is made across (`check_same_settings`)."""
    check_same_settings(a, b, across)
    tasks_a, out_a, seeds_a = episode_outcomes(a, seen)
    tasks_b, out_b, seeds_b = episode_outcomes(b, seen)
    if sorted(tasks_a) != sorted(tasks_b):
        raise UnilactError(f"{_pair(a, b)}not paired: tasks {tasks_a} vs {tasks_b}")
    order = [tasks_b.index(t) for t in tasks_a]  # pair by task name, whatever order each run listed them in
    out_b, seeds_b = [out_b[i] for i in order], [seeds_b[i] for i in order]
    for task, sa, sb in zip(tasks_a, seeds_a, seeds_b, strict=True):
        if sa != sb:
            raise UnilactError(
                f"{_pair(a, b)}not paired: {task} ran on other layouts ({len(sa)} episodes, seeds {sa[:3]}... "
                f"vs {len(sb)} episodes, seeds {sb[:3]}...)"
            )
    return tasks_a, out_a, out_b


def paired_difference(
    a: dict, b: dict, seen: bool | None = None, across: tuple[str, ...] = (), **kwargs
) -> dict | None:
    """`paired_bootstrap` of two eval.json results (a - b) over their seen / unseen / all tasks:
    one trained policy a side, so the interval covers the evaluation episodes only
    (`study_stats.COVERS["episodes"]`). None when there is no such task; results not run on the same
    layouts or with other evaluation settings raise (`aligned_outcomes`)."""
    tasks, out_a, out_b = aligned_outcomes(a, b, seen, across)
    if not tasks:
        return None
    return paired_bootstrap(out_a, out_b, **kwargs)


def format_difference(d: dict | None) -> str:
    """`+12.0 [+4.0, +20.0]` in percentage points, or `+2.0 [-6.0, +10.0], no difference`."""
    if d is None:
        return "–"
    text = f"{100 * d['diff']:+.1f} [{100 * d['lo']:+.1f}, {100 * d['hi']:+.1f}]"
    return text if d["differs"] else f"{text}, no difference"
