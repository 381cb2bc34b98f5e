"""The numbers of the result pages, written from the committed result files (`unilact results-pages`).

`docs/results/README.md` and the "Results" section of `README.md` keep their prose; every table and
number of theirs sits between `<!-- generated: NAME -->` and `<!-- end generated -->`, and this module
rewrites what is between the two from the files it names: each policy's `eval.json`, a study's
`study.json` / `stages.json` / `config.yaml`, a pipeline's `pipeline.json` and `report.md`, and the
`compare.json` of `unilact compare`, under `docs/results/` and `experiments/`. A block whose body
starts on a new line is a multi-line block (a table, a list); otherwise it is inline, inside a
sentence. `unilact results-pages --check` rewrites nothing and exits 1 naming each page and block
whose committed text differs from what its files give (tests/test_results_pages.py runs it).

Links are relative to the page. Percentages are of success fractions, one decimal; differences are
percentage points with their 95% interval, as the reports they come from print them.
"""

from __future__ import annotations

import datetime
import json
import math
import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from unilact.errors import UnilactError

ROOT = Path(__file__).resolve().parents[2]
MARK = re.compile(r"<!-- generated: ([\w.-]+) -->(.*?)<!-- end generated -->", re.S)
MINUS = "\N{MINUS SIGN}"

# ---------------------------------------------------------------- reading the files


@dataclass(frozen=True)
class Page:
    """What a block's function reads: the repository root and the page's path inside it."""

    root: Path
    page: str

    def path(self, rel: str) -> Path:
        p = self.root / rel
        if not p.exists():
            raise UnilactError(f"{self.page}: the file {rel} its numbers come from does not exist")
        return p

    def json(self, rel: str) -> dict:
        return json.loads(self.path(rel).read_text())

    def yaml(self, rel: str) -> dict:
        import yaml

        return yaml.safe_load(self.path(rel).read_text())

    def link(self, rel: str) -> str:
        """`rel` (from the root) as a link target from the page's folder; the file must exist."""
        self.path(rel)
        return os.path.relpath(self.root / rel, (self.root / self.page).parent).replace(os.sep, "/")


def pct(x: float) -> str:
    return f"{100 * x:.1f}"


def signed(x: float) -> str:
    return f"{100 * x:+.1f}".replace("-", MINUS)


def interval(diff: float, ci: list[float]) -> str:
    return f"{signed(diff)} [{signed(ci[0])}, {signed(ci[1])}]"


def span(values: list[float], fmt: Callable[[float], str] = lambda v: f"{v:.1f}") -> str:
    lo, hi = fmt(min(values)), fmt(max(values))
    return lo if lo == hi else f"{lo}–{hi}"


def minutes(seconds: float) -> str:
    return f"{seconds / 60:.1f}"


def _and(items: list[str]) -> str:
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def short_task(task: str) -> str:
    return task.removesuffix("-v3")


def pair(pairs: list[dict], a: str, b: str, split: str = "seen") -> tuple[float, list[float], dict]:
    """a − b from a compare.json's pairs, whichever way round the file holds it."""
    for r in pairs:
        if r["split"] == split and (r["a"], r["b"]) in ((a, b), (b, a)):
            if r["a"] == a:
                return r["diff"], r["ci95"], r
            return -r["diff"], [-r["ci95"][1], -r["ci95"][0]], r
    raise UnilactError(f"no paired difference {a} − {b} ({split}) in the compare file")


def resolved(row: dict) -> str:
    """The word the study report gives a comparison (`study._difference`)."""
    if row["differs"]:
        return "above 0" if row["diff"] > 0 else "below 0"
    from unilact.study import _resolved

    return "no difference" if _resolved(row) else "not resolved"


# ---------------------------------------------------------------- a study's files

LONG = "docs/results/study-cpu-long"
CPU_STUDY = "docs/results/study-cpu"


def cell_name(variant: str, budget: str, seed: int | str) -> str:
    return f"{variant}-{'all' if budget == 'all' else budget}demos-s{seed}"


def budgets_in_order(study: dict) -> list[str]:
    """The study's demo budgets, fewest demos first (`all` last)."""
    return sorted(study["protocol"]["budgets"], key=lambda b: math.inf if b == "all" else int(b))


def budget_label(study: dict, budget: str) -> str:
    if budget == "all":
        return f"all ({study['protocol']['training_demos_per_seen_task']})"
    return f"{budget} demos per task"


def comparison(study: dict, a: str, b: str, budget: str, split: str = "seen") -> dict:
    for r in study["comparisons"]:
        if (r["a"], r["b"], r["budget"], r["split"]) == (a, b, budget, split):
            return r
    raise UnilactError(f"study.json has no comparison {a} − {b} at {budget} demos ({split})")


def seed_means(study: dict, variant: str, budget: str) -> list[tuple[int, float]]:
    return [(r["seed"], r["seen"]) for r in study["variants"][variant]["budgets"][budget]["seeds"]]


def unseen_counts(study: dict, variant: str, budget: str) -> dict[str, dict[str, list[int]]]:
    """{seed: {task: [successes, episodes]}} on the unseen tasks."""
    return study["unseen_successes"].get(variant, {}).get(budget, {})


def success_table(pg: Page, folder: str, first_column: str) -> str:
    """Seen-task mean per variant and budget with each seed's (linked to its eval.json) and σ over seeds;
    the unseen tasks' successes in one row when every policy is at 0, else per variant."""
    s = pg.json(f"{folder}/study.json")
    budgets = budgets_in_order(s)
    lines = [
        f"| {first_column} | " + " | ".join(budget_label(s, b) for b in budgets) + " |",
        "|---|" + "---|" * len(budgets),
    ]
    for v, entry in s["variants"].items():
        cells = []
        for b in budgets:
            seeds = seed_means(s, v, b)
            links = ", ".join(
                f"[{pct(x)}]({pg.link(f'{folder}/cells/{cell_name(v, b, seed)}/eval.json')})" for seed, x in seeds
            )
            sigma = s["seed_sigma"]["variants"][v][b]["sigma"]
            cells.append(f"{pct(entry['budgets'][b]['mean']['seen']['mean'])} ({links}); σ {pct(sigma)}")
        lines.append(f"| {entry['label']} | " + " | ".join(cells) + " |")
    total = {
        (v, b): [sum(r[0] for r in row.values()) for row in unseen_counts(s, v, b).values()]
        for v in s["variants"]
        for b in budgets
    }
    episodes = {
        b: sum(r[1] for r in next(iter(unseen_counts(s, next(iter(s["variants"])), b).values())).values())
        for b in budgets
    }
    if not any(x for xs in total.values() for x in xs):
        lines.append(
            "| unseen tasks (video only), every policy | "
            + " | ".join(f"0.0 (0 of {episodes[b]} episodes at each seed)" for b in budgets)
            + " |"
        )
    else:
        for v, entry in s["variants"].items():
            lines.append(
                f"| unseen tasks, {entry['label']} | "
                + " | ".join(
                    f"{pct(entry['budgets'][b]['mean']['unseen']['mean'])} (successes per seed: "
                    f"{', '.join(str(x) for x in total[(v, b)])} of {episodes[b]})"
                    for b in budgets
                )
                + " |"
            )
    return "\n".join(lines)


def difference_table(pg: Page, folder: str) -> str:
    """Seen-task paired differences of every pair of the study per budget, with df and MDD."""
    s = pg.json(f"{folder}/study.json")
    budgets = budgets_in_order(s)
    labels = {v: e["label"] for v, e in s["variants"].items()}
    lines = ["| a − b | " + " | ".join(budget_label(s, b) for b in budgets) + " |", "|---|" + "---|" * len(budgets)]
    pairs = list(dict.fromkeys((r["a"], r["b"]) for r in s["comparisons"]))
    for a, b in pairs:
        cells = []
        for budget in budgets:
            r = comparison(s, a, b, budget)
            extra = [f"df {r['df']:.1f}"] if r.get("df") is not None else []
            extra += [f"MDD {pct(r['mdd'])}"] if r.get("mdd") is not None else []
            cells.append(f"{interval(r['diff'], r['ci95'])} ({', '.join(extra)}): {resolved(r)}")
        lines.append(f"| {labels[a]} − {labels[b]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def seen_task_table(pg: Page, folder: str) -> str:
    """Successes per seen task of every cell (the study's `seen_successes`)."""
    s = pg.json(f"{folder}/study.json")
    table = s["seen_successes"]
    tasks = s["protocol"]["seen_tasks"]
    lines = [
        "| variant | demos per task | seed | " + " | ".join(short_task(t) for t in tasks) + " |",
        "|---|---|---|" + "---|" * len(tasks),
    ]
    for v, entry in s["variants"].items():
        for b in budgets_in_order(s):
            for seed, row in sorted(table.get(v, {}).get(b, {}).items()):
                link = pg.link(f"{folder}/cells/{cell_name(v, b, seed)}/eval.json")
                lines.append(
                    f"| {entry['label']} | {budget_label(s, b)} | [{seed}]({link}) | "
                    + " | ".join(f"{row[t][0]}/{row[t][1]}" for t in tasks)
                    + " |"
                )
    return "\n".join(lines)


# ---------------------------------------------------------------- docs/results/README.md

RESULTS = "docs/results/README.md"
README = "README.md"
BLOCKS: dict[str, dict[str, Callable[[Page], str]]] = {RESULTS: {}, README: {}}


def block(page: str, name: str):
    def register(fn: Callable[[Page], str]) -> Callable[[Page], str]:
        BLOCKS[page][name] = fn
        return fn

    return register


def _task_split(pg: Page) -> tuple[list[str], list[str], set[int]]:
    """Seen and unseen tasks of every headline evaluation (`make demo`'s and the strong study's), which
    must agree, and their episodes per task."""
    evals = [pg.json(f"{DEMO}/{v}/eval.json") for v in DEMO_EVALS.values()]
    pr = pg.json(f"{LONG}/study.json")["protocol"]
    seen = [short_task(t) for t, r in evals[0]["tasks"].items() if r["seen"]]
    unseen = [short_task(t) for t, r in evals[0]["tasks"].items() if not r["seen"]]
    if sorted(seen) != sorted(map(short_task, pr["seen_tasks"])) or sorted(unseen) != sorted(
        map(short_task, pr["unseen_tasks"])
    ):
        raise UnilactError(f"{DEMO} and {LONG} evaluate other seen / unseen tasks")
    return seen, unseen, {e["settings"]["episodes"] for e in evals} | {pr["eval_episodes_per_task"]}


@block(RESULTS, "tasks")
def tasks(pg: Page) -> str:
    seen, unseen, _ = _task_split(pg)
    return (
        f"{len(seen)} tasks with demonstrations, *unseen* over the {len(unseen)} tasks seen only in action-free "
        f"video ({', '.join(unseen)})"
    )


@block(README, "headline-scope")
def headline_scope(pg: Page) -> str:
    seen, unseen, eps = _task_split(pg)
    return (
        f"{'/'.join(map(str, sorted(eps)))} episodes per task, every policy of a row on the same evaluation "
        f"layouts. *Seen*: {len(seen)} tasks with demonstrations; *unseen*: {len(unseen)} tasks "
        f"({', '.join(unseen)}) that only appear in the action-free video"
    )


@block(RESULTS, "long-protocol")
def long_protocol(pg: Page) -> str:
    s = pg.json(f"{LONG}/study.json")
    pr = s["protocol"]
    steps = pr["steps"]["pretrain"] + pr["steps"]["finetune"]
    budgets = budgets_in_order(s)
    return (
        f"(fine-tuned from scratch for the latent variants' {steps:,} total steps) at "
        + " and ".join("all (" + str(pr["training_demos_per_seen_task"]) + ")" if b == "all" else b for b in budgets)
        + f" demos per seen task, policy seeds 0–{pr['seeds'] - 1}, {pr['eval_episodes_per_task']} episodes on each "
        f"of the {len(pr['tasks'])} tasks; the dataset is the study's own, {pr['pool_episodes_per_task']} "
        "scripted-expert episodes per task"
    )


@block(RESULTS, "long-success")
def long_success(pg: Page) -> str:
    return success_table(pg, LONG, "seen-task mean, % (each seed's); σ over seeds")


@block(RESULTS, "long-differences")
def long_differences(pg: Page) -> str:
    return difference_table(pg, LONG)


@block(RESULTS, "long-seeds-for-10")
def long_seeds_for_10(pg: Page) -> str:
    s = pg.json(f"{LONG}/study.json")
    rows = [r for r in s["comparisons"] if r["a"] == "unilact" and r["split"] == "seen" and r["budget"] == "all"]
    return span([r["seeds_for_10_points"] for r in rows], lambda v: f"{v:.0f}")


@block(RESULTS, "long-seen-tasks")
def long_seen_tasks(pg: Page) -> str:
    return seen_task_table(pg, LONG)


@block(RESULTS, "long-transfer")
def long_transfer(pg: Page) -> str:
    s = pg.json(f"{LONG}/study.json")
    labels = {v: e["label"] for v, e in s["variants"].items()}
    lines = [
        "| stage-2 GPT | seed | generated tokens right, held-out seen-task video | video-only tasks' video | "
        "per-slot majority code (seen / video-only) |",
        "|---|---|---|---|---|",
    ]
    for name, t in sorted(s["latent_transfer"].items()):
        variant, seed = name.rsplit("-s", 1)
        link = pg.link(f"{LONG}/transfer/{name}.json")
        lines.append(
            f"| {labels.get(variant, variant)} | [{seed}]({link}) | {pct(t['seen']['generated'])}% | "
            f"{pct(t['unseen']['generated'])}% | {pct(t['seen']['majority'])} / {pct(t['unseen']['majority'])}% |"
        )
    return "\n".join(lines)


@block(RESULTS, "long-oracle")
def long_oracle(pg: Page) -> str:
    s = pg.json(f"{LONG}/study.json")
    lines = [
        "| policy | seen tasks: generated / oracle / blocked | video-only tasks: generated / oracle / blocked | "
        "training-mean action (seen / video-only) |",
        "|---|---|---|---|",
    ]
    for name, p in sorted(s["oracle_plan"].items()):
        link = pg.link(f"{LONG}/oracle-plan/{name}.json")
        arm = {
            sp: " / ".join(f"{p[sp][m]['l1_arm']:.3f}" for m in ("generated", "oracle", "blocked"))
            for sp in ("seen", "unseen")
        }
        lines.append(
            f"| [{name}]({link}) | {arm['seen']} | {arm['unseen']} | "
            f"{p['seen']['mean_action']['l1_arm']:.3f} / {p['unseen']['mean_action']['l1_arm']:.3f} |"
        )
    return "\n".join(lines)


@block(RESULTS, "long-oracle-summary")
def long_oracle_summary(pg: Page) -> str:
    plans = pg.json(f"{LONG}/study.json")["oracle_plan"]
    gap = max(abs(p["unseen"]["oracle"]["l1_arm"] - p["unseen"]["blocked"]["l1_arm"]) for p in plans.values())
    above = all(p["unseen"]["oracle"]["l1_arm"] > p["unseen"]["mean_action"]["l1_arm"] for p in plans.values())
    seen = [p["seen"]["oracle"]["l1_arm"] for p in plans.values()]
    return (
        f"each of the {len(plans)} fine-tuned latent policies' arm error there is within {gap:.3f} of its error "
        f"with the latents blocked, {'and every one is above' if above else 'against'} the training-mean "
        f"action's, while on the seen tasks it is {span(seen, lambda v: f'{v:.3f}')}"
    )


def _stage_cost(stages: dict, pattern: str, steps: int | None = None) -> tuple[list[float], list[float]]:
    """Minutes of the stages whose name matches `pattern` that ran uninterrupted, and their steps/s."""
    secs = [v["seconds"] for k, v in stages.items() if re.fullmatch(pattern, k) and not v.get("resumed")]
    return [x / 60 for x in secs], [steps / x for x in secs] if steps else []


@block(RESULTS, "long-cost")
def long_cost(pg: Page) -> str:
    stages = pg.json(f"{LONG}/stages.json")
    s = pg.json(f"{LONG}/study.json")
    cfg = pg.yaml(f"{LONG}/config.yaml")
    pr = s["protocol"]
    cpus = sorted({v.get("cpu") or "a CPU not recorded" for v in stages.values()})
    days = sorted(
        {datetime.datetime.fromtimestamp(v["finished"], datetime.UTC).date().isoformat() for v in stages.values()}
    )
    one = {k: v["seconds"] / 60 for k, v in stages.items()}
    pre, _ = _stage_cost(stages, r"pretrain-.+-s\d+")
    lat, lat_rate = _stage_cost(stages, r"finetune-(unilact|rgb)-\w+demos-s\d+", pr["steps"]["finetune"])
    total_steps = pr["steps"]["pretrain"] + pr["steps"]["finetune"]
    none, none_rate = _stage_cost(stages, r"finetune-none-\w+demos-s\d+", total_steps)
    ev, _ = _stage_cost(stages, r"eval-.+")
    resumed = sum(bool(v.get("resumed")) for v in stages.values())
    per_task = pr["eval_episodes_per_task"] * len(pr["tasks"])
    lanes = cfg["study"]["lanes"]

    def rate(xs: list[float]) -> str:
        return span(xs, lambda v: f"{v:.2f}")

    pool = pr["pool_episodes_per_task"] * len(pr["tasks"])
    when = " to ".join([days[0], days[-1]] if len(days) > 1 else days)
    lams = f"{one['train-lam-unilarn']:.1f} / {one['train-lam-rgb']:.1f}"
    labels = f"{one['label-unilarn']:.1f} / {one['label-rgb']:.1f}"
    summed = sum(v["seconds"] for v in stages.values()) / 3600
    lines = [
        f"- Where: {_and(cpus)}, {lanes} lane{'s' if lanes > 1 else ''} (`study.lanes`, one torch thread each), "
        f"stages finished on {when} (UTC).",
        f"- Collecting the pool ({pool:,} episodes): {one['collect']:.1f} min; caching it {one['cache']:.1f} min.",
        f"- The UniLARN / RGB-only LAMs' {pr['steps']['lam']:,} steps: {lams} min; their labels of the pool "
        f"{labels} min.",
        f"- Each stage 2 ({pr['steps']['pretrain']:,} steps): {span(pre)} min.",
        f"- A latent cell's {pr['steps']['finetune']:,} fine-tuning steps: {span(lat)} min ({rate(lat_rate)} "
        f"steps/s); a no-latent cell's {total_steps:,}: {span(none)} min ({rate(none_rate)} steps/s).",
        f"- An evaluation of {per_task} episodes: {span(ev)} min in its lane.",
        f"- In all, the stages ran {summed:.1f} h in the lanes and {s['busy_wall_seconds'] / 3600:.1f} h on the "
        f"clock; the {resumed} stopped and resumed stages count only their last part and are left out of the "
        "ranges above.",
    ]
    return "\n".join(lines)


# the `cpu` pipeline, `make demo`

DEMO = "docs/results/pipeline-cpu"
DEMO_EVALS = {"UniLACT": "eval-unilact-50ep", "RGB-only latents": "eval-rgb-50ep", "no latents": "eval-none-50ep"}
ZEN3 = "experiments/cross-cpu-reproduction/zen3"


def wall_minutes(pg: Page, report: str) -> float:
    """The pipeline report's wall time ("… min from the first stage's start to the last one's end")."""
    m = re.search(r"([\d.]+) min from the first stage's start", pg.path(report).read_text())
    if not m:
        raise UnilactError(f"{report}: no wall time found")
    return float(m[1])


@block(RESULTS, "demo-protocol")
def demo_protocol(pg: Page) -> str:
    cfg = pg.yaml(f"{DEMO}/config.yaml")
    ft = pg.json(f"{DEMO}/finetune-unilact/config.json")
    none = pg.yaml(f"{DEMO}/finetune-none/config.yaml")
    e = pg.json(f"{DEMO}/eval-unilact/eval.json")
    c = cfg["collect"]
    demos = round(c["episodes_per_task"] * c["demo_fraction"])
    after = sorted(set(ft["demos_per_task"].values()))
    return (
        f"{c['episodes_per_task'] * len(e['tasks']):,} scripted-expert episodes at {c['resolution']} px RGB-D (cached "
        f"at {cfg['data']['resolution']} px), {demos} demos per seen task ({'–'.join(map(str, after))} after the "
        f"{cfg['data']['holdout']:.0%} hold-out), LAMs of {cfg['lam_train']['steps']:,} steps, "
        f"{cfg['pretrain']['steps']:,} steps of latent pretraining + {cfg['finetune']['steps']:,} of fine-tuning (no "
        f"latents: {none['finetune']['steps']:,} steps of fine-tuning), one training seed. The pipeline evaluates "
        f"{e['settings']['episodes']} episodes per task"
    )


@block(RESULTS, "demo-table")
def demo_table(pg: Page) -> str:
    evals = {k: pg.json(f"{DEMO}/{v}/eval.json") for k, v in DEMO_EVALS.items()}
    first = next(iter(evals.values()))
    seen = [t for t, r in first["tasks"].items() if r["seen"]]
    lines = [
        "| policy | " + " | ".join(short_task(t).split("-")[0] for t in seen) + " | seen | unseen |",
        "|---|" + "---|" * (len(seen) + 2),
    ]
    for name, e in evals.items():
        if [t for t, r in e["tasks"].items() if r["seen"]] != seen:
            raise UnilactError(f"{DEMO_EVALS[name]}/eval.json: other seen tasks than {DEMO_EVALS['UniLACT']}")
        link = pg.link(f"{DEMO}/{DEMO_EVALS[name]}/eval.json")
        lines.append(
            f"| {name} ([eval.json]({link})) | "
            + " | ".join(f"{100 * e['tasks'][t]['rate']:.0f}" for t in seen)
            + f" | **{pct(e['seen'])}%** | {pct(e['unseen'])}% |"
        )
    return "\n".join(lines)


@block(RESULTS, "demo-episodes")
def demo_episodes(pg: Page) -> str:
    eps = {pg.json(f"{DEMO}/{v}/eval.json")["settings"]["episodes"] for v in DEMO_EVALS.values()}
    if len(eps) != 1:
        raise UnilactError(f"{DEMO}: the 50-episode evaluations ran {sorted(eps)} episodes per task")
    return f"{eps.pop()}"


@block(RESULTS, "demo-differences")
def demo_differences(pg: Page) -> str:
    pairs = pg.json(f"{ZEN3}/compare-cpus.json")["pairs"]
    out = []
    for a, b, text in (
        ("unilact", "rgb-only", "UniLACT − RGB-only"),
        ("unilact", "none", "UniLACT − no latents"),
        ("rgb-only", "none", "RGB-only − no latents"),
    ):
        d, ci, _ = pair(pairs, f"{a}-avx512", f"{b}-avx512")
        out.append(f"{text} {interval(d, ci)}")
    return ", ".join(out)


def _cpu_gaps(pg: Page) -> list[float]:
    pairs = pg.json(f"{ZEN3}/compare-cpus.json")["pairs"]
    return [abs(pair(pairs, f"{v}-avx512", f"{v}-zen3")[0]) for v in ("unilact", "rgb-only", "none")]


@block(RESULTS, "demo-cost")
def demo_cost(pg: Page) -> str:
    return (
        f"[{wall_minutes(pg, f'{DEMO}/report.md'):.1f} min]({pg.link(f'{DEMO}/report.md')}) on a 2-core AVX-512 EPYC, "
        f"[{wall_minutes(pg, f'{ZEN3}/report.md'):.1f} min]({pg.link(f'{ZEN3}/report.md')}) on a 2-core Zen 3 "
        "(from the first stage's start to the last one's end)"
    )


@block(RESULTS, "demo-cpus")
def demo_cpus(pg: Page) -> str:
    return f"within {100 * max(_cpu_gaps(pg)):.1f} points"


# `make demo` after the stage-1 change (FSQ, play-like video, the changed-pixel weight)

DEMO_FSQ = "docs/results/pipeline-cpu-fsq"
DEMO_FSQ_RUNS = {"UniLACT": "unilact", "RGB-only latents": "rgb", "no latents": "none"}


def _control(q: dict) -> str:
    """Changed-pixel MSE with another pair's latents over the MSE with its own, per modality."""
    return ", ".join(f"{m} {q['mse_changed_other_latent'][m] / q['mse_changed'][m]:.2f}" for m in q["mse_changed"])


@block(RESULTS, "demo-fsq")
def demo_fsq(pg: Page) -> str:
    lines = [
        "| policy | seen | unseen | LAM: changed pixels, another pair's latents / own | LAM probe R² all / seen / "
        "video-only | stage 2 generated tokens, held-out seen / unseen video (chance) |",
        "|---|---|---|---|---|---|",
    ]
    for name, v in DEMO_FSQ_RUNS.items():
        e = pg.json(f"{DEMO_FSQ}/eval-{v}/eval.json")
        cells = [f"[{pct(e['seen'])}%]({pg.link(f'{DEMO_FSQ}/eval-{v}/eval.json')})", f"{pct(e['unseen'])}%"]
        if v == "none":
            cells += ["–", "–", "–"]
        else:
            lam = f"{DEMO_FSQ}/lam-{v}/lam_quality.json"
            q = pg.json(lam)
            probe = q["probe"].get("unified") or q["probe"]["rgb"]
            t = pg.json(f"{DEMO_FSQ}/transfer/{v}.json")
            cells += [
                f"[{_control(q)}]({pg.link(lam)})",
                " / ".join(f"{probe[k]:.2f}" for k in ("r2", "r2_seen", "r2_video_only")),
                f"[{t['seen']['generated']:.2f} / {t['unseen']['generated']:.2f}]"
                f"({pg.link(f'{DEMO_FSQ}/transfer/{v}.json')}) ({t['seen']['majority']:.2f} / "
                f"{t['unseen']['majority']:.2f})",
            ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


@block(RESULTS, "demo-fsq-cost")
def demo_fsq_cost(pg: Page) -> str:
    e = pg.json(f"{DEMO_FSQ}/eval-unilact/eval.json")
    return (
        f"{e['settings']['episodes']} episodes per task, [{wall_minutes(pg, f'{DEMO_FSQ}/report.md'):.1f} min]"
        f"({pg.link(f'{DEMO_FSQ}/report.md')}) on a 2-core AMD EPYC"
    )


# the two hand-run cpu_long chains

CHAINS = "experiments/second-latent-chain"
CHAIN_FILES = {
    "seed 0": [
        "experiments/latent-weight/ulw01-s0",
        "experiments/latent-weight/rlw01-s0",
        "experiments/latent-weight/nft100-s0",
        [
            "experiments/demos-and-budget/bf-s0",
            "experiments/demos-and-budget/bf-s1",
            "experiments/demos-and-budget/bf-s2",
        ],
    ],
    "seed 1": [f"{CHAINS}/lw01-unilact", f"{CHAINS}/lw01-rgb", f"{CHAINS}/nft-s1", []],
}


@block(RESULTS, "chains-table")
def chains_table(pg: Page) -> str:
    lines = [
        "| chain | UniLACT | RGB-only latents | no latents, same action steps | no latents, same total steps |",
        "|---|---|---|---|---|",
    ]
    for chain, files in CHAIN_FILES.items():
        cells = []
        for f in files:
            group = f if isinstance(f, list) else [f]
            if not group:
                cells.append("–")
                continue
            vals = [f"[{pct(pg.json(g + '/eval.json')['seen'])}]({pg.link(g + '/eval.json')})" for g in group]
            cells.append(" / ".join(vals) + "%" + (f" (seeds 0–{len(group) - 1})" if len(group) > 1 else ""))
        lines.append(f"| {chain} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


@block(RESULTS, "chains-differences")
def chains_differences(pg: Page) -> str:
    from unilact.eval.study_stats import detectable_difference

    d = pg.json(f"{CHAINS}/compare.json")
    sp = d["seed_spread"]
    rows = []
    for a, b, text in (
        ("unilact-lw0.1", "rgb-only-lw0.1", "UniLACT − RGB-only latents"),
        ("unilact-lw0.1", "none-ft", "UniLACT − no latents (same action steps)"),
        ("none", "unilact-lw0.1", "no latents (same total steps) − UniLACT"),
    ):
        diff, ci, r = pair(d["pairs"], a, b)
        rows.append((f"{text} {interval(diff, ci)}", r))
    dfs = sorted({r["df"] for _, r in rows})
    return (
        f"{'/'.join(str(x) for x in dfs)} degrees of freedom, seed σ {pct(sp['sigma'])} points): "
        f"**{', '.join(t for t, _ in rows)}"
        f"{': no difference' if not any(r['differs'] for _, r in rows) else ''}.** At two seeds per variant the "
        f"smallest difference this resolves reliably (80% power) is {pct(detectable_difference(sp['sigma'], 2))} "
        f"points; {sp['seeds_for_10_points']} seeds resolve 10"
    )


def latent_weight_text(pg: Page) -> str:
    d = pg.json(f"{CHAINS}/compare.json")
    u = interval(*pair(d["pairs"], "unilact-lw0.1", "unilact-lw1.0")[:2])
    r = interval(*pair(d["pairs"], "rgb-only-lw0.1", "rgb-only-lw1.0")[:2])
    return f"{u} for UniLACT and {r} for RGB-only latents ([compare.md]({pg.link(f'{CHAINS}/compare.md')}))"


@block(RESULTS, "chains-latent-weight")
def chains_latent_weight(pg: Page) -> str:
    return latent_weight_text(pg)


# the study at the cpu preset


@block(RESULTS, "cpu-study-protocol")
def cpu_study_protocol(pg: Page) -> str:
    s = pg.json(f"{CPU_STUDY}/study.json")
    pr = s["protocol"]
    labels = [e["label"] for e in s["variants"].values()]
    budgets = [
        ("all (≈ " + str(pr["training_demos_per_seen_task"]) + ")") if b == "all" else b for b in budgets_in_order(s)
    ]
    return (
        f"{s['cells_expected']} cells: {_and(labels)} × {' and '.join(budgets)} demos per seen task × policy seeds "
        f"0–{pr['seeds'] - 1}, {pr['eval_episodes_per_task']} episodes per task"
    )


@block(RESULTS, "cpu-study-seen")
def cpu_study_seen(pg: Page) -> str:
    s = pg.json(f"{CPU_STUDY}/study.json")
    budgets = budgets_in_order(s)
    rows = {b: [comparison(s, "unilact", "none", b), comparison(s, "unilact", "rgb", b)] for b in budgets}
    flat = [r for rs in rows.values() for r in rs]
    words = sorted({resolved(r) for r in flat})
    mdds = span([r["mdd"] for r in flat], pct)
    dfs = span([r["df"] for r in flat])
    return (
        f"({dfs} degrees of freedom here): UniLACT − no "
        "latents (same total steps) on the seen tasks is "
        + " and ".join(f"{interval(rows[b][0]['diff'], rows[b][0]['ci95'])} at {_demo_words(b)}" for b in budgets)
        + "; against RGB-only latents "
        + " and ".join(interval(rows[b][1]["diff"], rows[b][1]["ci95"]) for b in budgets)
        + f": {'; '.join(words)} (detectable differences {mdds} points)"
    )


def _demo_words(budget: str) -> str:
    return "all demos" if budget == "all" else f"{budget} demos"


@block(RESULTS, "cpu-study-unseen")
def cpu_study_unseen(pg: Page) -> str:
    """Every unseen-task success per variant, budget and seed, and UniLACT's unseen intervals."""
    s = pg.json(f"{CPU_STUDY}/study.json")
    budgets = budgets_in_order(s)
    labels = {v: e["label"] for v, e in s["variants"].items()}
    parts, nothing = [], []
    for v in s["variants"]:
        hits = []
        for b in budgets:
            rows = dict(sorted(unseen_counts(s, v, b).items()))
            for task in next(iter(rows.values())):
                ks = [row[task][0] for row in rows.values()]
                if any(ks):
                    n = {row[task][1] for row in rows.values()}
                    hits.append(
                        f"{short_task(task)} {', '.join(map(str, ks))} of {'/'.join(map(str, sorted(n)))} at "
                        f"{_demo_words(b)}"
                    )
        if hits:
            parts.append(f"{labels[v]} {'; '.join(hits)}")
        else:
            nothing.append(labels[v])
    seeds = f"seeds 0–{s['protocol']['seeds'] - 1}"
    text = (f"successes ({seeds}): " + "; ".join(parts) if parts else "no policy has any success") + (
        f"; {_and(nothing)} none" if nothing and parts else ""
    )
    diffs = []
    for b in budgets:
        groups: dict[tuple[str, str], list[str]] = {}
        for other in (v for v in s["variants"] if v != "unilact"):
            r = comparison(s, "unilact", other, b, "unseen")
            key = interval(r["diff"], r["ci95"]), f"{'σ pooled, ' if r.get('pooled') else ''}{resolved(r)}"
            groups.setdefault(key, []).append(labels[other])
        diffs += [f"{d} against {_and(who)} at {_demo_words(b)} ({how})" for (d, how), who in groups.items()]
    return f"{text}. UniLACT's unseen differences: {'; '.join(diffs)}"


# the ablation tables

ABLATION = "docs/results/ablation-cpu"


@block(RESULTS, "ablation")
def ablation(pg: Page) -> str:
    stages = pg.json(f"{ABLATION}/pipeline.json")["stages"]
    cfg = pg.yaml(f"{ABLATION}/config.yaml")
    runs = sorted(k.removeprefix("finetune-") for k in stages if k.startswith("finetune-"))
    evals = {r: pg.json(f"{ABLATION}/runs/{r}/eval/eval.json") for r in runs}
    eps = {e["settings"]["episodes"] for e in evals.values()}
    if len(eps) != 1:
        raise UnilactError(f"{ABLATION}: the runs' evaluations ran {sorted(eps)} episodes per task")
    n = eps.pop()
    seen = sum(r["seen"] for r in next(iter(evals.values()))["tasks"].values())
    unseen_tasks = sorted(
        {short_task(t) for e in evals.values() for t, r in e["tasks"].items() if not r["seen"] and r["successes"]}
    )
    seeds = sorted({r.rsplit("-s", 1)[1] for r in runs})
    return (
        f"{cfg['pretrain']['steps']:,} + {cfg['finetune']['steps']:,} steps and {n} episodes per task, "
        f"{len(seeds)} seed{'s' if len(seeds) > 1 else ''} ({sum(v['seconds'] for v in stages.values()) / 60:.1f} min "
        f"for {len(runs)} distinct policies, [pipeline.json]({pg.link(f'{ABLATION}/pipeline.json')})). The orderings "
        f"look like the paper's (UniLARN highest overall, {100 * evals['unilarn-s0']['overall']:.1f}% against "
        f"{100 * evals['none-s0']['overall']:.1f}% without latents), but at {n} episodes per task one episode moves "
        f"a seen rate by {100 / (seen * n):.1f} points, every unseen success is on {_and(unseen_tasks)}"
    )


# ---------------------------------------------------------------- README.md's Results section


@block(README, "headline")
def headline(pg: Page) -> str:
    evals = {k: pg.json(f"{DEMO}/{v}/eval.json") for k, v in DEMO_EVALS.items()}
    demos = sorted(set(pg.json(f"{DEMO}/finetune-unilact/config.json")["demos_per_task"].values()))
    lines = ["| protocol | UniLACT | RGB-only latents | no latents |", "|---|---|---|---|"]
    lines.append(
        f"| `make demo` (`cpu`, {'–'.join(map(str, demos))} demos per task), seen / unseen | "
        + " | ".join(
            f"[{pct(e['seen'])} / {pct(e['unseen'])}%]({pg.link(f'{DEMO}/{DEMO_EVALS[k]}/eval.json')})"
            for k, e in evals.items()
        )
        + " |"
    )
    s = pg.json(f"{LONG}/study.json")
    seeds = " / ".join(str(x) for x in range(s["protocol"]["seeds"]))
    for b in reversed(budgets_in_order(s)):
        head = (
            f"`unilact study --preset cpu_long`, {s['protocol']['training_demos_per_seen_task']} demos per task, seen, "
            f"seeds {seeds}"
            if b == "all"
            else f"the same, {b} demos per task, seen, seeds {seeds}"
        )
        cells = []
        for v in ("unilact", "rgb", "none"):
            cells.append(
                " / ".join(
                    f"[{pct(x)}]({pg.link(f'{LONG}/cells/{cell_name(v, b, seed)}/eval.json')})"
                    for seed, x in seed_means(s, v, b)
                )
                + "%"
            )
        lines.append(f"| {head} | " + " | ".join(cells) + " |")
    unseen = [
        [pct(r["unseen"]) for b in budgets_in_order(s) for r in s["variants"][v]["budgets"][b]["seeds"]]
        for v in ("unilact", "rgb", "none")
    ]
    lines.append(
        "| the same, unseen, both budgets and seeds | "
        + " | ".join(f"{u[0]}%" if len(set(u)) == 1 else ", ".join(u) + "%" for u in unseen)
        + " |"
    )
    return "\n".join(lines)


@block(README, "headline-intervals")
def headline_intervals(pg: Page) -> str:
    s = pg.json(f"{LONG}/study.json")
    out = []
    for b in reversed(budgets_in_order(s)):
        rs = [comparison(s, "unilact", "rgb", b), comparison(s, "unilact", "none", b)]
        demos = s["protocol"]["training_demos_per_seen_task"] if b == "all" else b
        out.append(
            f"at {demos} demos UniLACT − RGB-only latents is {interval(rs[0]['diff'], rs[0]['ci95'])} points and "
            f"UniLACT − no latents {interval(rs[1]['diff'], rs[1]['ci95'])} (df {rs[0]['df']:.1f} and "
            f"{rs[1]['df']:.1f}, detectable differences {pct(rs[0]['mdd'])} and {pct(rs[1]['mdd'])} points): "
            f"{' and '.join(sorted({resolved(r) for r in rs}))}"
        )
    return "; ".join(out)


@block(README, "headline-spread")
def headline_spread(pg: Page) -> str:
    s = pg.json(f"{LONG}/study.json")
    sg = s["seed_sigma"]["variants"]
    u = [pct(x) for _, x in seed_means(s, "unilact", "all")]
    return (
        f"UniLACT's seeds at all demos are {' and '.join(u)}% (σ {pct(sg['unilact']['all']['sigma'])} points, "
        f"against {pct(sg['rgb']['all']['sigma'])} for RGB-only latents and {pct(sg['none']['all']['sigma'])} for "
        "no latents)"
    )


@block(README, "headline-unseen")
def headline_unseen(pg: Page) -> str:
    s = pg.json(f"{LONG}/study.json")
    k = n = 0
    for v in s["variants"]:
        for b in budgets_in_order(s):
            for row in unseen_counts(s, v, b).values():
                k += sum(r[0] for r in row.values())
                n += sum(r[1] for r in row.values())
    return f"{k} successes in {n:,} episodes of the {len(s['protocol']['unseen_tasks'])} video-only tasks"


@block(README, "headline-latent-weight")
def headline_latent_weight(pg: Page) -> str:
    return latent_weight_text(pg)


@block(README, "demo-time")
def demo_time(pg: Page) -> str:
    return (
        f"[{wall_minutes(pg, f'{DEMO_FSQ}/report.md'):.1f} min]({pg.link(f'{DEMO_FSQ}/report.md')}) on an AMD EPYC; "
        f"before its stage 1 changed, [{wall_minutes(pg, f'{DEMO}/report.md'):.1f} min]({pg.link(f'{DEMO}/report.md')}) "
        f"on an AVX-512 EPYC, [{wall_minutes(pg, f'{ZEN3}/report.md'):.1f} min]({pg.link(f'{ZEN3}/report.md')}) on a Zen 3"
    )


# ---------------------------------------------------------------- rewriting and checking


def render(text: str, blocks: dict[str, Callable[[Page], str]], pg: Page) -> str:
    """`text` with every generated block's body rewritten; a marker without a function, or a function
    whose block the page lacks, is an error."""
    found = MARK.findall(text)
    names = [n for n, _ in found]
    unknown = sorted(set(names) - set(blocks))
    missing = sorted(set(blocks) - set(names))
    twice = sorted({n for n in names if names.count(n) > 1})
    if unknown or missing or twice:
        raise UnilactError(
            f"{pg.page}: "
            + "; ".join(
                ([f"blocks without a generator: {', '.join(unknown)}"] if unknown else [])
                + ([f"generated blocks missing from the page: {', '.join(missing)}"] if missing else [])
                + ([f"blocks given twice: {', '.join(twice)}"] if twice else [])
            )
        )

    def fill(m: re.Match) -> str:
        body = blocks[m[1]](pg)
        if m[2].startswith("\n"):
            body = f"\n{body.strip(chr(10))}\n"
        elif "\n" in body:
            raise UnilactError(f"{pg.page}: block {m[1]} is inline but its text has several lines")
        return f"<!-- generated: {m[1]} -->{body}<!-- end generated -->"

    return MARK.sub(fill, text)


def differing_blocks(old: str, new: str) -> list[str]:
    before = dict(MARK.findall(old))
    return [name for name, body in MARK.findall(new) if before.get(name) != body]


def results_pages(
    root: Path | str | None = None,
    check: bool = False,
    pages: dict[str, dict[str, Callable[[Page], str]]] | None = None,
) -> list[tuple[str, str]]:
    """Rewrite the generated blocks of every page (`check`: write nothing). Returns the (page, block)
    pairs whose committed text differed."""
    root = ROOT if root is None else Path(root)
    differ = []
    for page, blocks in (BLOCKS if pages is None else pages).items():
        path = root / page
        old = path.read_text()
        new = render(old, blocks, Page(root, page))
        differ += [(page, name) for name in differing_blocks(old, new)]
        if new != old and not check:
            from unilact.atomic import write_text_atomic

            write_text_atomic(path, new)
    return differ
