"""unilact.lanes: several lanes share a pipeline's units, each unit run once, after what it needs,
and a unit whose claim is held waits for it to be released (a lane that died)."""

import threading
import time

import pytest

from unilact.config import load_config
from unilact.errors import UnilactError
from unilact.lanes import Unit, run_lane, try_claim
from unilact.pipeline import Pipeline


def make_pipeline(out, status, log, lock, fns=None):
    """data -> a, b (each needs data) -> c (needs a); every stage logs (stage, lane, start, end)."""
    p = Pipeline(out, load_config("smoke"), progress=False, status=status)
    fns = fns or {}

    def stage(name):
        def fn():
            t0 = time.perf_counter()
            fns.get(name, lambda: time.sleep(0.05))()
            with lock:
                log.append((name, status, t0, time.perf_counter()))

        return fn

    for name in ("collect", "a1", "a2", "b1", "c1"):
        p.add(name, stage(name))
    p.units = [
        Unit("data", ["collect"]),
        Unit("a", ["a1", "a2"], ["data"]),
        Unit("b", ["b1"], ["data"]),
        Unit("c", ["c1"], ["a"]),
    ]
    return p


def run_lanes(tmp_path, n, fns=None):
    log, lock, ran = [], threading.Lock(), {}

    def lane(k):
        p = make_pipeline(tmp_path, f"lane{k}.json", log, lock, fns)
        with p.running():
            ran[k] = run_lane(p, p.units, k, poll_s=0.01)

    threads = [threading.Thread(target=lane, args=(k,)) for k in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    return log, ran


def test_two_lanes_run_each_unit_once_after_its_needs(tmp_path):
    started_b = threading.Event()
    # a1 runs until b1 has started: only a second lane can start b1 meanwhile
    log, ran = run_lanes(tmp_path, 2, {"a1": lambda: started_b.wait(10), "b1": started_b.set})
    assert started_b.is_set()
    stages = [name for name, *_ in log]
    assert sorted(stages) == ["a1", "a2", "b1", "c1", "collect"]  # each exactly once
    assert sorted(ran[0] + ran[1]) == ["a", "b", "c", "data"] and ran[0] and ran[1]
    t = {name: (t0, t1) for name, _, t0, t1 in log}
    assert t["collect"][1] <= min(t["a1"][0], t["b1"][0])  # after what they need
    assert t["a2"][1] <= t["c1"][0]
    lane_of = {name: lane for name, lane, *_ in log}
    assert lane_of["a1"] == lane_of["a2"]  # a unit's stages in one lane
    # again: everything is done, nothing runs
    log2, ran2 = run_lanes(tmp_path, 2)
    assert log2 == [] and ran2 == {0: [], 1: []}


def test_a_held_claim_waits_until_released(tmp_path):
    claim = try_claim(tmp_path / ".locks" / "b.lock")  # a lane that runs b, then dies
    assert claim is not None and try_claim(tmp_path / ".locks" / "b.lock") is None
    released = {}

    def release():  # while c runs: b was skipped, not waited for
        released["at"] = time.perf_counter()
        claim.close()

    log, ran = run_lanes(tmp_path, 1, {"c1": release})
    assert ran[0] == ["data", "a", "c", "b"]  # the rest first, then b once its claim is gone
    t = {name: t0 for name, _, t0, _ in log}
    assert t["b1"] >= released["at"]


def test_units_must_name_earlier_units(tmp_path):
    p = make_pipeline(tmp_path, "s.json", [], threading.Lock())
    p.units = [Unit("c", ["c1"], ["a"]), Unit("a", ["a1", "a2"])]
    with p.running(), pytest.raises(UnilactError, match="needs"):
        run_lane(p, p.units)
    p.units = [Unit("a", ["a1", "nope"])]
    with p.running(), pytest.raises(UnilactError, match="nope"):
        run_lane(p, p.units)


def test_lane_zero_says_at_once_when_another_lane_fails(tmp_path, capsys):
    import subprocess
    import sys

    from unilact.study import _say_when_a_lane_fails

    ok = subprocess.Popen([sys.executable, "-c", "pass"])
    bad = subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"])
    _say_when_a_lane_fails([(ok, tmp_path / "lane-1.log"), (bad, tmp_path / "lane-2.log")], poll_s=0.05)
    out = capsys.readouterr().out
    assert "lane 2: failed (exit 3" in out and "lane-2.log" in out and "lane 1" not in out
