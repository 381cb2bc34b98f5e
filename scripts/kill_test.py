#!/usr/bin/env python
"""The kill test: the smoke pipeline killed with SIGKILL at random moments, resumed after each kill,
must end with the weights and evaluations of an uninterrupted run and no temporary left behind.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/kill_test.py [--runs 3] [--kills 8] [--seed 0] [--out DIR]

1. `unilact pipeline --preset smoke --out DIR/reference --quiet` runs once uninterrupted; its time
   T from its first stage line to its end is the expected run time.
2. For each run r: `DIR/killed-r` is started, and its whole process group (the pipeline and its
   background baselines process) is killed with SIGKILL at `--kills` moments drawn uniformly from
   (0, T) by a seeded RNG (`--seed`, run r). The moments are on the run's work clock: each attempt's
   time from its first stage line (its imports and config checks, a few seconds, are not counted,
   so the kills fall on the stages, not mostly on start-ups), added up over attempts. After each
   kill the same command resumes the run; the last resume runs to the end. Which stage each kill
   hit is read from the attempt's output (`[i/n] stage ...` lines) and, for the background stage,
   from `logs/baselines.log`.
3. Compared with the reference: the sha256 of every weights file (`*.safetensors`) and of every
   `eval.json` after normalising it (`normalise_eval`: the fields it ignores, and why, are named
   there). Listed: every temporary left anywhere under the killed run's folder and its frame cache
   (`DIR/killed-r/data.cache`, `default_cache_dir` of the dataset `DIR/killed-r/data`; the smoke
   pipeline keeps it inside its folder): the names `atomic.py`, `data/cache.py` and the
   dataset writer use while they work (`LEFTOVER`).

It prints one table row per run and exits 1 on any difference, leftover, failed attempt, or kill
that did not happen (the run finished before its moment). By default the pipelines run from a copy
of this checkout's `src/unilact` and `configs/` taken at the start (`--no-snapshot`: the checkout
itself), so an edit made in the checkout while the test runs cannot make the runs differ.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# eval.json fields that differ between two runs of the same policies on the same layouts
IGNORED = {
    "wall_s": "the evaluation's wall time",
    "env_steps_per_s": "env_steps / wall_s, a speed",
    "policy_s": "wall time spent in policy calls",
}
# Absolute paths inside the run folder (policy.path, policy.init, policy.lam.path) are compared
# relative to it: the two runs live in different folders. Every other field is compared as written
# (the per-episode outcomes and layout seeds, the policy's and its LAM's sha256, code, torch, cpu,
# torch_threads, settings).

# What a writer leaves while it works (and removes or renames when it has finished):
LEFTOVER = [
    (re.compile(r"\.tmp-"), "atomic_path's <name>.tmp-<pid>-<thread>, a cache build's <cache>.tmp-<pid>/"),
    (re.compile(r"\.old-"), "a cache swap's <cache>.old-<pid>/ (data/cache.py _swap_into_place)"),
    (re.compile(r"^\.staging$"), "the dataset writer's staged episodes (data/lerobot_writer.py)"),
    (re.compile(r"^\.unilact-partial\.json$"), "the dataset writer's 'incomplete' marker"),
]

STAGE_LINE = re.compile(r"^\[\d+/\d+\] (\S+?)(:| \.\.\.)(.*)$")
RESUMED = re.compile(r"resuming \S+ at step \d+")  # train/loop.py's log line
CLEANED = re.compile(r"removed \d+ temporary")  # atomic.remove_stale_temporaries' log line


def normalise_eval(doc, run: Path):
    """eval.json without the IGNORED fields (at any depth), the run folder in paths written `<run>`."""
    prefix = str(run.resolve())
    if isinstance(doc, dict):
        return {k: normalise_eval(v, run) for k, v in doc.items() if k not in IGNORED}
    if isinstance(doc, list):
        return [normalise_eval(v, run) for v in doc]
    if isinstance(doc, str) and (doc == prefix or doc.startswith(prefix + os.sep)):
        return "<run>" + doc[len(prefix) :]
    return doc


def digests(run: Path) -> dict[str, str]:
    """{relative path: sha256} of every *.safetensors (its bytes) and eval.json (normalised) under `run`."""
    out = {}
    for path in sorted(run.rglob("*.safetensors")):
        out[path.relative_to(run).as_posix()] = hashlib.sha256(path.read_bytes()).hexdigest()
    for path in sorted(run.rglob("eval.json")):
        doc = normalise_eval(json.loads(path.read_text()), run)
        out[path.relative_to(run).as_posix()] = hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()
    return out


def eval_differences(a: Path, b: Path, path: str) -> list[str]:
    """The fields in which eval.json `path` of run `a` and of run `b` differ (normalised)."""
    found = []

    def walk(x, y, where):
        if isinstance(x, dict) and isinstance(y, dict):
            for k in sorted(set(x) | set(y)):
                walk(x.get(k, "<missing>"), y.get(k, "<missing>"), f"{where}.{k}" if where else k)
        elif isinstance(x, list) and isinstance(y, list) and len(x) == len(y):
            for i, (u, v) in enumerate(zip(x, y, strict=True)):
                walk(u, v, f"{where}[{i}]")
        elif x != y:
            found.append(f"{where}: {x!r} vs {y!r}")

    walk(*(normalise_eval(json.loads((r / path).read_text()), r) for r in (a, b)), "")
    return found


def cache_dir(run: Path) -> Path:
    """Where the pipeline's frame cache lives (unilact.data.cache.default_cache_dir of run/data)."""
    data = (run / "data").resolve()
    return data.with_name(data.name + ".cache")


def leftovers(run: Path) -> list[str]:
    """Every temporary (LEFTOVER) under `run` and its cache, as paths relative to the run's parent."""
    roots = [run] + ([cache_dir(run)] if not cache_dir(run).is_relative_to(run.resolve()) else [])
    found = []
    for root in roots:
        for folder, dirs, files in os.walk(root):
            for name in dirs + files:
                if any(p.search(name) for p, _ in LEFTOVER):
                    found.append((Path(folder) / name).relative_to(run.parent).as_posix())
    return sorted(found)


# ---------------------------------------------------------------- running and killing


def group_alive(pgid: int) -> bool:
    """Whether a process of group `pgid` still runs (a zombie does not count: it writes nothing)."""
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rpartition(")")[2].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] not in ("Z", "X"):
            return True
    return False


def kill_group(proc: subprocess.Popen) -> None:
    """SIGKILL to the pipeline's whole process group; return once none of it runs."""
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 30
    while group_alive(proc.pid):
        if time.monotonic() > deadline:
            raise RuntimeError(f"process group {proc.pid} still runs 30 s after SIGKILL")
        time.sleep(0.05)


def stages_of(out: str) -> tuple[list[str], set[str], bool]:
    """(stages started, stages done or skipped, whether the background stage was launched) in a pipeline's output."""
    started, done, background = [], set(), False
    for line in out.splitlines():
        m = STAGE_LINE.match(line.strip())
        if not m:
            continue
        name, sep, rest = m.groups()
        if sep == " ...":
            started.append(name)
            background |= "in the background" in rest
        else:
            done.add(name)
    return started, done, background


def stage_at_kill(out: str, run: Path) -> str:
    """The stage an attempt was in when it was killed, from its output (and the background stage's log)."""
    started, done, background = stages_of(out)
    running = [s for s in started if s not in done and not (background and s == "baselines")]
    where = running[-1] if running else ("between stages" if started or done else "startup")
    if background and "baselines" not in done:
        log = run / "logs" / "baselines.log"
        text = log.read_text(errors="replace") if log.is_file() else ""
        where += f" + bg {stage_at_kill(text, run)}"
    return where


class Pipeline:
    """`unilact pipeline --preset PRESET --out RUN --quiet`, one attempt at a time, in its own process session (setsid)."""

    def __init__(self, run: Path, preset: str, env: dict, logs: Path):
        self.run, self.preset, self.env, self.logs = run, preset, env, logs
        self.attempts = 0

    def start(self) -> tuple[subprocess.Popen, Path]:
        self.attempts += 1
        log = self.logs / f"{self.run.name}.attempt{self.attempts}.log"
        cmd = [
            sys.executable,
            "-m",
            "unilact.cli",
            "pipeline",
            "--preset",
            self.preset,
            "--out",
            str(self.run),
            "--quiet",
        ]
        with open(log, "wb") as f:
            proc = subprocess.Popen(
                cmd, stdout=f, stderr=subprocess.STDOUT, env=self.env, cwd=self.run.parent, start_new_session=True
            )
        return proc, log

    def ready(self, proc: subprocess.Popen, log: Path) -> float:
        """When the attempt printed its first stage line (its imports and checks done), or ended."""
        while proc.poll() is None and not any(
            STAGE_LINE.match(ln) for ln in log.read_text(errors="replace").splitlines()
        ):
            time.sleep(0.02)
        return time.monotonic()

    def finish(self, proc: subprocess.Popen, log: Path) -> None:
        if proc.wait() != 0:
            tail = "\n  ".join(log.read_text(errors="replace").splitlines()[-10:])
            raise RuntimeError(
                f"{self.run}: attempt {self.attempts} failed (exit {proc.returncode}); {log} ends:\n  {tail}"
            )


def killed_run(p: Pipeline, moments: list[float]) -> tuple[list[str], str]:
    """Run `p`, killing it at each of `moments` (seconds on its work clock: each attempt's time from
    its first stage line, added up), resuming after each; the last attempt runs to the end.
    -> ("moment stage" of each kill, or a note where none happened; the output of every attempt and
    background process)."""
    hits, clock, outputs = [], 0.0, []
    for t in moments:
        proc, log = p.start()
        t0 = p.ready(proc, log)
        try:
            proc.wait(timeout=max(0.0, t - clock))
        except subprocess.TimeoutExpired:
            kill_group(proc)
            text = log.read_text(errors="replace")
            hits.append(f"{t:.1f} s {stage_at_kill(text, p.run)}")
            outputs.append(text + (_lane_log(p.run) if stages_of(text)[2] else ""))
        else:
            p.finish(proc, log)
            hits.append(f"{t:.1f} s not killed: the run had finished at {clock + time.monotonic() - t0:.1f} s")
            return hits, "".join(outputs) + log.read_text(errors="replace") + _lane_log(p.run)
        clock += time.monotonic() - t0
    proc, log = p.start()
    p.finish(proc, log)
    text = log.read_text(errors="replace")
    return hits, "".join(outputs) + text + (_lane_log(p.run) if stages_of(text)[2] else "")


def _lane_log(run: Path) -> str:
    log = run / "logs" / "baselines.log"  # the background process's output, rewritten at each launch
    return log.read_text(errors="replace") if log.is_file() else ""


def snapshot(into: Path) -> tuple[Path, str]:
    """A copy of the checkout's src/unilact and configs/ -> (its src folder, which code it is)."""
    shutil.copytree(REPO / "src" / "unilact", into / "src" / "unilact", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(REPO / "configs", into / "configs")

    def git(*args):
        r = subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True)
        return r.stdout.strip() if r.returncode == 0 else None

    commit, dirty = git("rev-parse", "--short", "HEAD"), git("status", "--porcelain", "--", "src/unilact", "configs")
    changed = [ln[3:] for ln in (dirty or "").splitlines()]
    what = f"commit {commit}" + (f" with uncommitted changes to {', '.join(changed)}" if changed else "")
    return into / "src", what


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--runs", type=int, default=1, help="killed runs, each against the one reference (default 1)")
    ap.add_argument("--kills", type=int, default=8, help="SIGKILLs per run (default 8)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the kill moments (run r draws from (seed, r))")
    ap.add_argument("--out", type=Path, help="folder for the runs (default: a new folder in the temp dir; kept)")
    ap.add_argument("--preset", default="smoke")
    ap.add_argument("--no-snapshot", action="store_true", help="run the checkout's code, not a copy of it")
    args = ap.parse_args(argv)
    out = (args.out or Path(tempfile.mkdtemp(prefix="kill-test-"))).resolve()
    out.mkdir(parents=True, exist_ok=True)
    if any(out.iterdir()):
        ap.error(f"{out}: not empty")
    logs = out / "logs"
    logs.mkdir()
    env = dict(os.environ)
    code = "this checkout"
    if not args.no_snapshot:
        src, code = snapshot(out / "code")
        env["PYTHONPATH"] = os.pathsep.join([str(src), *filter(None, [env.get("PYTHONPATH")])])
    print(
        f"kill test in {out}: preset {args.preset}, {args.runs} run(s) x {args.kills} SIGKILLs, seed {args.seed}, "
        f"code {code}, OMP_NUM_THREADS={env.get('OMP_NUM_THREADS', '(unset)')}",
        flush=True,
    )

    ref = Pipeline(out / "reference", args.preset, env, logs)
    proc, log = ref.start()
    t0 = ref.ready(proc, log)
    ref.finish(proc, log)
    expected = time.monotonic() - t0
    want = digests(ref.run)
    print(
        f"reference: {expected:.1f} s uninterrupted (from its first stage line), {len(want)} files compared "
        f"({', '.join(want)})",
        flush=True,
    )

    rows, failed = [], False
    ref_left = leftovers(ref.run)
    rows.append(("reference", "none", f"{len(want)}/{len(want)} (itself)", _left(ref_left)))
    failed |= bool(ref_left)
    for r in range(args.runs):
        rng = random.Random(f"{args.seed}-{r}")
        moments = sorted(rng.uniform(0, expected) for _ in range(args.kills))
        p = Pipeline(out / f"killed-{r}", args.preset, env, logs)
        try:
            hits, text = killed_run(p, moments)
        except RuntimeError as e:
            print(f"killed-{r}: {e}", flush=True)
            rows.append((f"killed-{r}", "failed", "-", "-"))
            failed = True
            continue
        got = digests(p.run)
        names = sorted(set(want) | set(got))
        same = [n for n in names if want.get(n) == got.get(n)]
        left = leftovers(p.run)
        missed = sum("not killed" in h for h in hits) + args.kills - len(hits)
        failed |= len(same) != len(names) or bool(left) or missed > 0
        rows.append((f"killed-{r}", "; ".join(hits), f"{len(same)}/{len(names)}", _left(left)))
        for n in names:
            if n not in same:
                why = (
                    "missing"
                    if n not in got
                    else "absent from the reference"
                    if n not in want
                    else "; ".join(eval_differences(ref.run, p.run, n)[:5])
                    if n.endswith(".json")
                    else "bytes differ"
                )
                print(f"killed-{r}: {n} differs from the reference: {why}", flush=True)
        resumed, cleaned = len(RESUMED.findall(text)), len(CLEANED.findall(text))
        print(
            f"killed-{r}: {len(hits) - missed} kills, {len(same)}/{len(names)} identical, {len(left)} leftovers; "
            f"{p.attempts} attempts: {resumed} resumed a training run from its checkpoint, {cleaned} cleaned "
            "temporaries a kill had left",
            flush=True,
        )

    print()
    print("| run | kills (moment on the work clock: stage hit) | identical hashes | leftovers |")
    print("|---|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    print()
    print("FAIL" if failed else "PASS", f"(runs kept in {out})")
    return 1 if failed else 0


def _left(names: list[str]) -> str:
    return f"{len(names)}" + (f": {', '.join(names)}" if names else "")


if __name__ == "__main__":
    sys.exit(main())
