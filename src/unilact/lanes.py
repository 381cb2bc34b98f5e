"""Several processes running one study's stages side by side (`study.lanes`).

The stages are grouped into units (the data; a LAM and its labels; a variant's stage 2 at one seed;
a cell's fine-tuning, diagnostics and evaluation), each needing the units before it. Every lane
process walks the same list and runs the first unit that is not done, not claimed by another lane,
and whose needs are done; with none such it waits. A claim is an flock on DIR/.locks/UNIT.lock,
held until the unit's stages are all marked done (its evaluation may still run in the background)
and dropped by the kernel when the process ends, so a killed lane never leaves a unit claimed: the
next lane to look picks it up and resumes it from its checkpoints.
"""

from __future__ import annotations

import contextlib
import fcntl
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Protocol

from unilact.errors import UnilactError


class Stages(Protocol):
    """What a lane needs of a pipeline (unilact.pipeline.Pipeline, inside its `running()`)."""

    out: Path
    stages: list[tuple[str, Callable[[], object]]]

    def done(self, name: str) -> bool: ...

    def run_stage(self, head: str, name: str, fn: Callable[[], object]) -> None: ...

    def reap(self, wait: bool = False) -> None: ...


@dataclass
class Unit:
    """Stages run together by one lane, once every unit named in `needs` is done."""

    name: str
    stages: list[str] = field(default_factory=list)
    needs: list[str] = field(default_factory=list)


def unit_done(p: Stages, u: Unit) -> bool:
    return all(p.done(s) for s in u.stages)


def try_claim(path: Path) -> IO | None:
    """An exclusive flock on `path` (the open file, to keep), or None when another process holds it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    f = open(path, "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        return None
    return f


def held_elsewhere(path: Path) -> bool:
    """Whether another process holds the claim `path` now (False when nothing ever claimed it)."""
    if not path.is_file():
        return False
    claim = try_claim(path)
    if claim is None:
        return True
    claim.close()
    return False


@contextlib.contextmanager
def exclusive(path: Path):
    """Hold an exclusive flock on `path` for the block, waiting for another process's (a
    read-modify-write that two lanes may do at once)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        yield


def check_units(p: Stages, units: list[Unit]) -> None:
    """Every unit's stages are stages of `p`, none in two units; every need is a unit listed
    before the one needing it."""
    names, seen_stages, seen_units = {name for name, _ in p.stages}, set(), set()
    for u in units:
        missing = [n for n in u.needs if n not in seen_units]
        if missing:
            raise UnilactError(f"lane unit {u.name} needs {missing}, not a unit before it")
        bad = [s for s in u.stages if s not in names or s in seen_stages]
        if bad:
            raise UnilactError(f"lane unit {u.name}: stages {bad} are not the pipeline's or are in another unit")
        seen_units.add(u.name)
        seen_stages.update(u.stages)


def run_lane(
    p: Stages, units: list[Unit], lane: int = 0, poll_s: float = 5.0, watch: Callable[[], None] | None = None
) -> list[str]:
    """Run units of `p` (inside `p.running()`) until every unit is done by this lane or another;
    returns the units this lane ran. `watch()` is called between units and while waiting (it
    raises to stop, e.g. when another lane's process failed)."""
    check_units(p, units)
    fns, number = dict(p.stages), {name: i for i, (name, _) in enumerate(p.stages, 1)}
    by_name = {u.name: u for u in units}
    locks = p.out / ".locks"
    held: dict[str, IO] = {}  # unit -> its claim, kept until its stages are all done
    ran: list[str] = []

    for u in units:  # what an earlier run finished, as a single process would say it
        if unit_done(p, u):
            for s in u.stages:
                print(f"[{number[s]}/{len(p.stages)}] {s}: done earlier, skipped", flush=True)
    said_waiting = False
    while True:
        if watch is not None:
            watch()
        p.reap(wait=False)  # a background evaluation that ended is finished (and its unit marked done)
        for name in [n for n in held if unit_done(p, by_name[n])]:
            held.pop(name).close()
        todo = [u for u in units if not unit_done(p, u)]
        if not todo:
            break
        unit, claim = None, None
        for u in todo:
            if u.name in held or not all(unit_done(p, by_name[n]) for n in u.needs):
                continue
            claim = try_claim(locks / f"{u.name}.lock")
            if claim is not None:
                unit = u
                break
        if unit is None:
            if not said_waiting:
                left = ", ".join(u.name for u in todo[:3]) + (", ..." if len(todo) > 3 else "")
                print(
                    f"lane {lane}: waiting: the units left ({left}) are running in another lane or need one that is",
                    flush=True,
                )
                said_waiting = True
            time.sleep(poll_s)
            continue
        said_waiting = False
        held[unit.name] = claim
        if unit_done(p, unit):  # finished by another lane between our look and our claim
            continue
        ran.append(unit.name)
        for s in unit.stages:
            p.run_stage(f"[{number[s]}/{len(p.stages)}] {s}", s, fns[s])
    p.reap(wait=True)
    for claim in held.values():
        claim.close()
    return ran
