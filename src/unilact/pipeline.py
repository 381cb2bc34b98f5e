"""`unilact pipeline --out DIR`: every stage on the embedded Meta-World benchmark, resumable.

    collect -> cache -> train-lam -> label -> pretrain -> finetune -> eval -> report.md

plus the baselines of `eval.baselines` on the same data and seeds (`rgb`: a Moto-style RGB-only
LAM through the same stages 2-3; `none`: fine-tuned from scratch without latents). Each stage
writes `DIR/.done/<stage>.json` when it has finished; a stage with that marker is skipped, and a
stage that was interrupted resumes from its own checkpoint. `DIR/pipeline.json` says which stage
runs now and how long each took.

With `eval.pipeline_parallel` every LAM is trained first, one after the other at every thread
(and the baselines' labelled), then the baselines' policy stages are one background stage,
`baselines`: a second `unilact pipeline --lane baselines` process (one torch thread, log in
DIR/logs/) that runs them with their own markers beside UniLACT's policy stages, its status in
`DIR/pipeline-baselines.json`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import yaml

from unilact.atomic import remove_stale_temporaries, write_json_atomic, write_text_atomic
from unilact.config import Config, dump_yaml, policy_head_line, settings_dict, with_defaults
from unilact.errors import ConfigError, DatasetError, UnilactError
from unilact.eval.provenance import cpu_name
from unilact.lanes import Unit

log = logging.getLogger(__name__)


@dataclass
class _Job:
    """A background stage's running process."""

    name: str
    head: str
    proc: subprocess.Popen
    log: Path
    t0: float
    resumed: bool = False  # an earlier run started this stage and stopped before it finished
    ended: float | None = None  # perf_counter and wall clock when the process exited, set by a watcher
    ended_wall: float | None = None  # thread: the stage's time is its own, not until the run next looks
    watcher: threading.Thread | None = None

    def watch(self) -> None:
        self.proc.wait()
        self.ended, self.ended_wall = time.perf_counter(), time.time()


def _raise_exit(signum, frame):
    raise SystemExit(128 + signum)


class Pipeline:
    def __init__(
        self,
        out: str | Path,
        cfg: Config,
        progress: bool = True,
        status: str = "pipeline.json",
        unchecked: tuple[str, ...] = (),
    ):
        """`unchecked`: "section.key" settings that may differ from the run found in `out`
        (how it is run, not what it computes)."""
        self.out, self.cfg, self.progress, self.unchecked = Path(out), cfg, progress, unchecked
        self.status_path = self.out / status
        self.status = json.loads(self.status_path.read_text()) if self.status_path.is_file() else {"stages": {}}
        self.stages: list[tuple[str, Callable[[], object]]] = []
        self.background: dict[str, Callable[[], object] | None] = {}  # stage -> what runs once its process succeeded
        self.barriers: set[str] = set()
        self.needs: dict[str, str] = {}  # stage -> the background process's stage it needs done first
        self.units: list[Unit] = []  # how several lane processes may share the stages (unilact.lanes)
        self._job: _Job | None = None
        self._threads: int | None = None  # this process's torch threads before a background stage started

    def add(self, name: str, fn: Callable[[], object], wait: bool = False, needs: str | None = None) -> None:
        """A stage; `wait`: it starts only once every background stage before it has finished;
        `needs`: only once the background process has finished its own stage of that name."""
        self.stages.append((name, fn))
        if wait:
            self.barriers.add(name)
        if needs:
            self.needs[name] = needs

    def add_background(
        self, name: str, argv: Callable[[], list[str]], then: Callable[[], object] | None = None
    ) -> None:
        """A stage run as a subprocess (`argv()` prepares its inputs and gives its command line)
        beside the stages after it, one at a time, each with one torch thread; `then()` runs in
        this process when it has succeeded, before its marker is written. Its output goes to
        `DIR/logs/<stage>.log`; a failure stops the run at the next stage boundary."""
        self.stages.append((name, argv))
        self.background[name] = then

    def check_config(self) -> None:
        """A directory holding a run with other settings is an error (a key added to the config
        since that run was made counts at its default)."""
        config = self.out / "config.yaml"
        old = with_defaults(Config, yaml.safe_load(config.read_text())) if config.is_file() else None
        if old is not None and self._checked(old) != self._checked(self.cfg):
            raise ConfigError(f"{self.out}: holds a pipeline run with other settings; choose another --out")

    def _checked(self, cfg: Config) -> dict:
        settings = settings_dict(cfg)
        for key in self.unchecked:
            section, name = key.split(".")
            settings[section].pop(name, None)
        return settings

    def done(self, name: str) -> bool:
        return (self.out / ".done" / f"{name}.json").is_file()

    def run(self) -> dict:
        with self.running():
            for i, (name, fn) in enumerate(self.stages, 1):
                self.run_stage(f"[{i}/{len(self.stages)}] {name}", name, fn)
            self.reap(wait=True)
        return self.status

    @contextlib.contextmanager
    def running(self):
        """Around a run of stages: the config checked and recorded, SIGTERM raised as an exit, and
        on the way out (interrupted too) the background stage stopped and the cores given back. What
        a killed run left anywhere in `out` (partial files and folders, a cache swap cut off) is
        cleaned first; another process's, while it still runs, is left alone (`remove_stale_temporaries`)."""
        self.check_config()
        remove_stale_temporaries(self.out)
        self.out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(self.out / "config.yaml", dump_yaml(self.cfg))
        main = threading.current_thread() is threading.main_thread()  # signal handlers live there only
        previous = signal.signal(signal.SIGTERM, _raise_exit) if main else None  # `kill` ends a background stage too
        try:
            yield self
        finally:
            if self._job is not None:  # interrupted: stop the background stage; it reruns next time
                self._job.proc.terminate()
                self._job.proc.wait()
                self._job = None
            self._share_cores(False)
            if main:
                signal.signal(signal.SIGTERM, previous)

    def run_stage(self, head: str, name: str, fn: Callable[[], object]) -> None:
        """One stage (inside `running`): skipped when marked done, launched when a background
        stage, else run here and marked done."""
        wait = name in self.background or name in self.barriers
        self.reap(wait)
        if wait:
            self._share_cores(False)
        if self.done(name):
            print(f"{head}: done earlier, skipped", flush=True)
            if name in self.background:  # the stages beside it run as they would with it running
                self._share_cores(True)
            return
        if name in self.background:
            self._launch(name, head, fn)
            return
        if name in self.needs:
            self._wait_for(name, self.needs[name])
        print(f"{head} ...", flush=True)
        resumed = self.started_before(name)
        self._set(name, {"state": "running", "started": time.time()})
        t0 = time.perf_counter()
        fn()
        self._finish(name, head, round(time.perf_counter() - t0, 1), resumed=resumed)

    def statuses(self) -> dict[str, dict]:
        """{status file name: its stages} of every process that ran stages in `out` (this one, the
        study's other lanes, the pipeline's baselines)."""
        return {
            path.name: json.loads(path.read_text()).get("stages", {})
            for path in sorted(self.out.glob("pipeline*.json"))
        }

    def started_before(self, name: str) -> bool:
        """Whether a run (of this process's lane or another's) started stage `name` and stopped
        before finishing it: this run resumes it, and its time is this run's part only."""
        return any(st.get(name, {}).get("state") in ("running", "failed") for st in self.statuses().values())

    def _finish(
        self, name: str, head: str, seconds: float, finished: float | None = None, resumed: bool = False
    ) -> None:
        finished = time.time() if finished is None else finished
        mark = {"seconds": seconds, "finished": finished, "cpu": cpu_name()} | ({"resumed": True} if resumed else {})
        write_json_atomic(self.out / ".done" / f"{name}.json", mark)
        self._set(name, {"state": "done", "seconds": seconds})
        print(f"{head}: done in {seconds / 60:.1f} min", flush=True)

    def _launch(self, name: str, head: str, argv: Callable[[], list[str]]) -> None:
        log_path = self.out / "logs" / f"{name}.log"
        log_path.parent.mkdir(parents=True, exist_ok=True)
        cmd = argv()
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        with open(log_path, "w") as log_file:
            proc = subprocess.Popen(cmd, stdout=log_file, stderr=subprocess.STDOUT, env=env)
        self._job = _Job(name, head, proc, log_path, time.perf_counter(), self.started_before(name))
        self._job.watcher = threading.Thread(target=self._job.watch, daemon=True)
        self._job.watcher.start()
        self._share_cores(True)
        self._set(name, {"state": "running", "started": time.time(), "background": True, "log": str(log_path)})
        print(f"{head} ... (in the background, log {log_path})", flush=True)

    def _wait_for(self, name: str, need: str) -> None:
        """Block until the background process has marked its stage `need` done."""
        while not self.done(need):
            if self._job is None or self._job.proc.poll() is not None:
                self.reap(wait=True)  # raises if the background stage failed
                if not self.done(need):
                    raise UnilactError(f"stage {name} needs {need}, which no background stage of this run made")
                return
            time.sleep(1.0)

    def reap(self, wait: bool = False) -> None:
        """Finish the background stage if its process has ended (or wait for it, with `wait`)."""
        job = self._job
        if job is None or (not wait and job.proc.poll() is None):
            return
        rc = job.proc.wait()
        job.watcher.join()
        self._job = None
        if rc != 0:
            self._set(job.name, {"state": "failed", "returncode": rc, "log": str(job.log)})
            tail = job.log.read_text(errors="replace").strip().splitlines()[-5:]
            raise UnilactError(
                f"background stage {job.name} failed (exit {rc}); its log {job.log} ends:\n  " + "\n  ".join(tail)
            )
        seconds = round(job.ended - job.t0, 1)
        # `then` (e.g. the study's export of a cell) sees the stage's own time before it is marked done
        self._set(job.name, {"state": "finishing", "seconds": seconds, "finished": job.ended_wall})
        then = self.background[job.name]
        if then is not None:
            then()
        self._finish(job.name, job.head, seconds, job.ended_wall, job.resumed)

    def _share_cores(self, background: bool) -> None:
        """From a background stage (one torch thread) to the next stage that waits for it, this
        process leaves it a core; the stages before and after use them all. The cores come back at
        that stage, not when the background process happens to end, and a resumed run whose
        background stage was done earlier gives the stages after it the same threads: a stage's
        thread count, and so its floating-point results, follows from the stage list alone, not
        from how fast the two processes ran. An OMP_NUM_THREADS the user set is kept."""
        if background and self._threads is not None:
            return
        if "OMP_NUM_THREADS" in os.environ:
            return
        import torch

        if background:
            self._threads = torch.get_num_threads()
            torch.set_num_threads(max(1, min(self._threads, (os.cpu_count() or 2) - 1)))
        elif self._threads is not None:
            torch.set_num_threads(self._threads)
            self._threads = None

    def _set(self, name: str, value: dict) -> None:
        self.status["stages"][name] = value
        write_json_atomic(self.status_path, self.status)


def dataset_protocol(dataset: str | Path) -> tuple[list[str], str, int]:
    """Seen tasks, camera and resolution of a `unilact collect` dataset (its meta/unilact.json)."""
    meta = Path(dataset) / "meta" / "unilact.json"
    if not meta.is_file():
        raise DatasetError(
            f"{dataset}: no meta/unilact.json; Meta-World evaluation takes its camera, resolution "
            "and seen tasks from a dataset written by `unilact collect`"
        )
    info = json.loads(meta.read_text())
    collect = info.get("collect", {})
    for key, value in (
        ("seen_tasks", info.get("seen_tasks")),
        ("collect.camera", collect.get("camera")),
        ("collect.resolution", collect.get("resolution")),
    ):
        if value is None:
            raise DatasetError(f"{meta}: field {key!r} is missing (not written by `unilact collect`?)")
    return info["seen_tasks"], collect["camera"], int(collect["resolution"])


def policy_dataset(policy_dir: str | Path, meta: dict, dataset: str | Path | None = None) -> Path:
    """The dataset a policy was fine-tuned on: `dataset` when given, else the path its config.json
    stores (resolved at fine-tuning; older runs stored it as given, relative to the folder they
    were started in). A missing dataset is an error, never a fallback to the preset's
    protocol, which would render other frames and mislabel seen and unseen tasks."""
    config = Path(policy_dir) / "config.json"
    if dataset is None:
        if not meta.get("dataset"):
            raise ConfigError(
                f"{config}: names no dataset; pass --dataset PATH, the dataset the policy was fine-tuned on"
            )
        dataset = meta["dataset"]
    path = Path(dataset)
    if not path.is_dir():
        where = "" if path.is_absolute() else f" (a relative path, resolved from {Path.cwd()})"
        raise DatasetError(
            f"{config}: the policy's dataset {str(path)!r}{where} is not there (moved or deleted?); "
            "pass --dataset PATH, the dataset it was fine-tuned on, to take the evaluation protocol "
            "(camera, resolution, seen tasks) from it"
        )
    return path.resolve()


def evaluate_stage(
    policy_dir: Path,
    out: Path,
    cfg: Config,
    progress: bool = True,
    dataset: str | Path | None = None,
    episodes: int | None = None,
) -> dict:
    """Closed-loop evaluation of a fine-tuned policy with `cfg.eval` (`episodes` per task instead
    of eval.episodes, if given), on the protocol of its dataset (`policy_dataset`; `dataset`
    overrides the path its config.json stores). Layouts come from eval.seed alone, so every
    policy evaluated with one config runs the same ones (paired)."""
    import torch

    from unilact.eval.rollout import evaluate
    from unilact.policy import Policy

    ev = cfg.eval
    device = (
        "cuda" if torch.cuda.is_available() else "cpu"
    )  # on a GPU box its GPU: ViT-L takes seconds per call on a CPU
    policy = Policy.from_pretrained(policy_dir, device=device, decode=ev.decode)
    seen, camera, resolution = dataset_protocol(policy_dataset(policy_dir, policy.meta, dataset))
    episodes = ev.episodes if episodes is None else episodes
    return evaluate(
        policy,
        ev.tasks,
        out,
        episodes=episodes,
        seen_tasks=seen,
        max_steps=ev.max_steps,
        execute=ev.execute,
        seed=ev.seed,
        num_envs=ev.num_envs,
        videos_per_task=ev.videos_per_task,
        camera=camera,
        resolution=resolution,
        instructions=ev.instructions,
        progress=progress,
    )


def with_lam_mode(cfg: Config, mode: str) -> Config:
    """`cfg` with stage 1 in `mode` (the config of that mode's LAM)."""
    return dataclasses.replace(cfg, lam=dataclasses.replace(cfg.lam, mode=mode))


def with_policy_seed(cfg: Config, seed: int, **policy) -> Config:
    """`cfg` for policy seed `seed` (the stage-2 and stage-3 seeds), PolicyConfig fields `policy` changed."""
    return dataclasses.replace(
        cfg,
        policy=dataclasses.replace(cfg.policy, **policy),
        pretrain=dataclasses.replace(cfg.pretrain, seed=seed),
        finetune=dataclasses.replace(cfg.finetune, seed=seed),
    )


def add_lam_stages(
    p: Pipeline, data: Path, cfg: Config, modes, given: dict[str, Path] | None = None
) -> dict[str, Path]:
    """Stages `train-lam-MODE` (into p.out/lam-MODE, unless `given` holds a trained LAM of that
    mode) and `label-MODE` for every mode -> {mode: LAM run}: one LAM per mode, shared by every
    policy that uses it."""
    given, runs = given or {}, {}
    for mode in dict.fromkeys(modes):
        runs[mode] = given.get(mode, p.out / f"lam-{mode}")
        if mode not in given:
            add_train_lam(p, mode, data, runs[mode], with_lam_mode(cfg, mode))
        add_label(p, mode, data, runs[mode])
    return runs


def add_train_lam(p: Pipeline, name: str, data: Path, run: Path, lam_cfg: Config) -> None:
    """Stage `train-lam-NAME`: stage 1 with `lam_cfg` on `data`, into `run`."""
    from unilact.train.stage1 import train_lam

    p.add(f"train-lam-{name}", lambda: train_lam(data, run, lam_cfg, progress=p.progress))


def add_label(p: Pipeline, name: str, data: Path, run: Path) -> None:
    """Stage `label-NAME`: the LAM `run`'s labels of every frame in `data`'s cache."""
    from unilact.train.stage1 import ensure_labels

    p.add(f"label-{name}", lambda: ensure_labels(run, data, progress=p.progress))


def no_latent_cfg(cfg: Config) -> Config:
    """The `none` baseline's config: fine-tuned for pretrain.steps + finetune.steps, the optimiser
    steps a pretrained variant gets in all, so the comparison is at an equal budget (docs/stage23.md)."""
    steps = cfg.pretrain.steps + cfg.finetune.steps
    return dataclasses.replace(cfg, finetune=dataclasses.replace(cfg.finetune, steps=steps))


LANE = "baselines"  # the second process of a parallel pipeline: the baselines' stages


def build_pipeline(out: str | Path, cfg: Config, progress: bool = True, lane: str | None = None) -> Pipeline:
    """The stages of `unilact pipeline`; lane=LANE: only the baselines' (the background process)."""
    from unilact.data.cache import build_cache
    from unilact.sim.collect import collect

    out = Path(out)
    if lane not in (None, LANE):
        raise ConfigError(f"pipeline lane {lane!r}: the only lane is {LANE!r}")
    latent_baselines = [b for b in cfg.eval.baselines if b == "rgb"]
    if lane == LANE:  # the no-latent fine-tunings first: the main process evaluates them at its end
        p = Pipeline(out, cfg, progress, status=f"pipeline-{LANE}.json")
        add_none_stages(p, out, cfg, evaluate=False)
        add_variant_stages(p, out, cfg, latent_baselines)
        return p
    p = Pipeline(out, cfg, progress)
    parallel = cfg.eval.pipeline_parallel and bool(cfg.eval.baselines)
    p.add("collect", lambda: collect(cfg.collect, out / "data", resume=True, progress=progress))
    if parallel:  # the cache first: both processes read it (each writes only its own label set)
        p.add("cache", lambda: build_cache(out / "data", None, cfg.data, progress=progress))
        # The LAMs one after the other at every thread: side by side at one thread each they took
        # 2.0-2.4x as long, the policy stages only ~1.4x (docs/results/README.md). The baselines'
        # labels too, and the no-latent rows' evaluations in this process, to balance the two.
        for name in ["unilact", *latent_baselines]:
            add_train_lam(p, name, out / "data", out / f"lam-{name}", variant_lam_cfg(cfg, name))
        for name in latent_baselines:
            add_label(p, name, out / "data", out / f"lam-{name}")
        p.add_background(LANE, lambda: lane_command(out))
    add_variant_stages(p, out, cfg, ["unilact"], train_lam=not parallel)
    if parallel:
        add_none_stages(p, out, cfg, train=False, needs=True)
    else:
        add_variant_stages(p, out, cfg, latent_baselines)
        add_none_stages(p, out, cfg)
    p.add("report", lambda: write_pipeline_report(out, cfg), wait=True)
    return p


def variant_lam_cfg(cfg: Config, name: str) -> Config:
    """The config of a pipeline variant's LAM (`unilact`: the preset's lam.mode, `rgb`: RGB-only)."""
    return with_lam_mode(cfg, cfg.lam.mode if name == "unilact" else name)


def add_eval(p: Pipeline, out: Path, cfg: Config, name: str, needs: str | None = None) -> None:
    """Stage `eval-NAME`: out/finetune-NAME in closed loop, eval.comparison_episodes per task."""
    p.add(
        f"eval-{name}",
        lambda: evaluate_stage(
            out / f"finetune-{name}", out / f"eval-{name}", cfg, p.progress, episodes=cfg.eval.comparison_episodes
        ),
        needs=needs,
    )


def add_variant_stages(p: Pipeline, out: Path, cfg: Config, latent_variants: list[str], train_lam: bool = True) -> None:
    """train-lam / label / pretrain / finetune / eval for each of `latent_variants` (`unilact`: the
    preset's lam.mode, `rgb`: RGB-only); without `train_lam` its LAM is trained by an earlier stage."""
    from unilact.train.stage2 import pretrain
    from unilact.train.stage3 import finetune

    data = out / "data"
    for name in latent_variants:
        lam, pre, ft = out / f"lam-{name}", out / f"pretrain-{name}", out / f"finetune-{name}"
        if train_lam:
            add_train_lam(p, name, data, lam, variant_lam_cfg(cfg, name))
        add_label(p, name, data, lam)
        p.add(f"pretrain-{name}", lambda r=lam, o=pre: pretrain(r, data, o, cfg, progress=p.progress))
        p.add(f"finetune-{name}", lambda i=pre, o=ft: finetune(data, o, cfg, init=i, progress=p.progress))
        add_eval(p, out, cfg, name)


def add_none_stages(
    p: Pipeline, out: Path, cfg: Config, train: bool = True, evaluate: bool = True, needs: bool = False
) -> None:
    """finetune-/eval-NAME for the no-latent rows of eval.baselines (`none`: pretrain + finetune
    steps, `none-ft`: finetune steps, the pretrained variants' action-supervised ones); `needs`: each
    evaluation waits for its fine-tuning in the background process."""
    from unilact.train.stage3 import finetune

    for name, c in (("none", no_latent_cfg(cfg)), ("none-ft", cfg)):
        if name not in cfg.eval.baselines:
            continue
        if train:
            p.add(
                f"finetune-{name}",
                lambda c=c, n=name: finetune(out / "data", out / f"finetune-{n}", c, progress=p.progress),
            )
        if evaluate:
            add_eval(p, out, cfg, name, needs=f"finetune-{name}" if needs else None)


def lane_command(out: Path) -> list[str]:
    """The background process of a parallel pipeline: the same run's config, the baselines' lane."""
    return [
        sys.executable,
        "-m",
        "unilact.cli",
        "pipeline",
        "--out",
        str(out),
        "--preset",
        str(out / "config.yaml"),
        "--lane",
        LANE,
        "--quiet",
    ]


def wall_minutes(out: Path) -> float:
    """Minutes from the first finished stage's start to the last one's end (DIR/.done markers)."""
    marks = [json.loads(m.read_text()) for m in (out / ".done").glob("*.json")]
    return (max(m["finished"] for m in marks) - min(m["finished"] - m["seconds"] for m in marks)) / 60 if marks else 0.0


def stage_seconds(out: Path) -> dict[str, dict[str, float]]:
    """{process: {stage: seconds}} of a pipeline run: `main`, and `baselines` when it ran in parallel."""
    found = {}
    for proc, name in (("main", "pipeline.json"), (LANE, f"pipeline-{LANE}.json")):
        path = out / name
        if path.is_file():
            stages = json.loads(path.read_text())["stages"]
            found[proc] = {k: v.get("seconds", 0) for k, v in stages.items() if k not in ("report", LANE)}
    return found


def write_pipeline_report(out: Path, cfg: Config) -> Path:
    """report.md: the protocol, stage-1 latent quality, stage-2/3 held-out metrics, and success."""
    from unilact.eval.rollout import write_eval_markdown
    from unilact.sim.metaworld import resolve_tasks

    tasks = resolve_tasks(cfg.collect.tasks)
    seen = [t for t in tasks if t in cfg.collect.seen_tasks]
    unseen = [t for t in tasks if t not in seen]
    procs = stage_seconds(out)
    if LANE in procs:
        main, lane = (sum(procs[k].values()) / 60 for k in ("main", LANE))
        timing = (
            f"{wall_minutes(out):.1f} min from the first stage's start to the last one's end; the stages took "
            f"{main:.1f} min in the main process and {lane:.1f} min in the baselines' process beside it "
            "(`eval.pipeline_parallel`, one torch thread)."
        )
    else:
        timing = f"{sum(procs.get('main', {}).values()) / 60:.1f} min in total."
    lines = [
        "# UniLACT pipeline report",
        "",
        f"Preset values: see `config.yaml`. Wall time of the stages on this machine: {timing}",
        "",
        f"{policy_head_line(dataclasses.asdict(cfg.policy))}",
        "",
        "## Protocol",
        "",
        f"- Seen tasks (action-labelled demos for fine-tuning): {', '.join(seen) or 'none'}.",
        f"- Unseen tasks (action-free video only): {', '.join(unseen) or 'none'}.",
        f"- Stages 1-2 use every episode (video and demo); stage 3 uses the `demo` episodes of the seen "
        f"tasks ({cfg.collect.demo_fraction:.0%} of their episodes). One split per dataset: "
        f"{cfg.data.holdout:.0%} of each task's demo and video episodes are held out of every stage.",
        f"- Optimiser steps: {cfg.pretrain.steps} of latent pretraining + {cfg.finetune.steps} of fine-tuning "
        f"for the pretrained variants; {cfg.pretrain.steps + cfg.finetune.steps} of fine-tuning for the "
        "no-latent baseline (the same total)"
        + (
            f" and, as `none-ft`, {cfg.finetune.steps} (the same action steps)"
            if "none-ft" in cfg.eval.baselines
            else ""
        )
        + "; every variant fine-tunes on the same frames.",
        f"- Evaluation: {_episodes_note(cfg)} on layout seeds disjoint from collection, the same layouts "
        f"for every policy (paired), {cfg.eval.max_steps}-step limit, success = the env's success flag; "
        f"instructions: {cfg.eval.instructions}.",
        "",
    ]
    results = {}
    for name in ["unilact", *cfg.eval.baselines]:
        path = out / f"eval-{name}" / "eval.json"
        if path.is_file():
            results[name] = json.loads(path.read_text())
    if results:
        lines += ["## Success rates (%)", "", "| policy | seen | unseen | overall |", "|---|---|---|---|"]
        total, ft = cfg.pretrain.steps + cfg.finetune.steps, cfg.finetune.steps
        label = {
            "unilact": f"UniLACT ({cfg.lam.mode} latents)",
            "rgb": "RGB-only latents (Moto-style)",
            "none": f"no latent pretraining ({total:,} steps)",
            "none-ft": f"no latent pretraining ({ft:,} steps)",
        }
        for name, r in results.items():
            lines.append(f"| {label[name]} | {_pct(r['seen'])} | {_pct(r['unseen'])} | {_pct(r['overall'])} |")
        lines.append("")
        lines += paired_table(results, label)
        for name, r in results.items():
            lines += [f"### {label[name]}", "", write_eval_markdown(r), "", f"![success](eval-{name}/success.png)", ""]
    for name in ["unilact", *[b for b in cfg.eval.baselines if b == "rgb"]]:
        for stage in (f"lam-{name}/lam_report.md", f"pretrain-{name}/report.md", f"finetune-{name}/report.md"):
            if (out / stage).is_file():
                lines.append(f"- [{stage}]({stage})")
    for name in ("none", "none-ft"):
        if (out / f"finetune-{name}/report.md").is_file():
            lines.append(f"- [finetune-{name}/report.md](finetune-{name}/report.md)")
    lines += ["", "## Stage times (min)", "", "| stage | process | minutes |", "|---|---|---|"]
    lines += [f"| {k} | {proc} | {v / 60:.1f} |" for proc, stages in procs.items() for k, v in stages.items()]
    path = out / "report.md"
    write_text_atomic(path, "\n".join(lines) + "\n")
    return path


PAIRS = (("unilact", "rgb"), ("unilact", "none"), ("rgb", "none"), ("unilact", "none-ft"), ("rgb", "none-ft"))


def paired_table(results: dict[str, dict], label: dict[str, str]) -> list[str]:
    """Markdown rows: paired differences of success (percentage points) with 95% intervals, seen
    and unseen, for every pair of PAIRS whose results exist (`unilact.eval.paired`)."""
    from unilact.eval.paired import format_difference, paired_difference
    from unilact.eval.study_stats import COVERS

    pairs = [(a, b) for a, b in PAIRS if a in results and b in results]
    if not pairs:
        return []
    lines = [
        "### Paired differences (percentage points, 95% paired-bootstrap interval)",
        "",
        "Mean over tasks of the per-task difference in success rate; episode indices are resampled within "
        "each task, the same for both policies (they ran the same layouts). An interval that contains 0 is "
        "no difference.",
        "",
        f"Coverage: {COVERS['episodes']} (one trained policy per variant: another training seed could give "
        "another difference; `unilact study` or `unilact compare` over several seeds measures that).",
        "",
        "| difference | seen | unseen |",
        "|---|---|---|",
    ]
    for a, b in pairs:
        cells = [format_difference(paired_difference(results[a], results[b], seen=s)) for s in (True, False)]
        lines.append(f"| {label[a]} − {label[b]} | {cells[0]} | {cells[1]} |")
    return [*lines, ""]


def _episodes_note(cfg: Config) -> str:
    ev = cfg.eval
    if ev.comparison_episodes == ev.episodes:
        return f"{ev.episodes} episodes per task"
    return (
        f"{ev.comparison_episodes} episodes per task (`eval.pipeline_episodes`; `unilact eval` reports use "
        f"eval.episodes = {ev.episodes})"
    )


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.1f}"
