"""Latency and throughput of the websocket policy server over loopback vs in-process `act()`.

The policy is the cpu preset with random weights (sizes are what matter for latency), wrapped as a
`Policy` acting on 64 x 64 frames; the instruction's text features are memoised as at inference.
Rows, all measured in this run: in-process `policy.act` (batch 1), then 1 and 4 robot clients
(separate processes, one request in flight each) against a server that runs one policy call at a
time, and 4 clients against a server batching up to 4 waiting requests per call. Latency is the
client's round trip (send observation -> actions decoded); the ratios compare with in-process.

    .venv/bin/python benchmarks/bench_serve.py [--requests 200] [--threads 1] [--skip-latents]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time

import numpy as np
import torch
from bench_inference import INSTRUCTION, build

from unilact.policy import Policy
from unilact.serve.server import PolicyServer

SIZE = 64
KEYS = ("observation/image", "prompt")


def frame(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)


def summarise(latencies_ms: list[float], wall_s: float) -> dict:
    lat = np.asarray(latencies_ms)
    return {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)), "rps": len(lat) / wall_s}


def bench_in_process(policy: Policy, n: int) -> dict:
    rgb = frame(0)
    for _ in range(5):
        policy.act(rgb, INSTRUCTION)
    lat, start = [], time.perf_counter()
    for _ in range(n):
        t0 = time.perf_counter()
        policy.act(rgb, INSTRUCTION)
        lat.append((time.perf_counter() - t0) * 1e3)
    return summarise(lat, time.perf_counter() - start)


def client_process(port: int, n: int, seed: int, ready, go, out) -> None:
    """One robot: connect, warm up, say `ready`, wait for `go`, send `n` requests back to back."""
    from unilact.serve.client import PolicyClient

    rgb = frame(seed)
    obs = {KEYS[0]: rgb, KEYS[1]: INSTRUCTION}
    with PolicyClient("127.0.0.1", port) as client:
        for _ in range(3):
            client.infer(obs)
        ready.put(seed)
        go.wait()
        lat, start = [], time.monotonic()
        for _ in range(n):
            t0 = time.perf_counter()
            client.infer(obs)
            lat.append((time.perf_counter() - t0) * 1e3)
        out.put((lat, start, time.monotonic()))


def bench_server(policy: Policy, clients: int, n: int, max_batch: int) -> dict:
    server = PolicyServer(policy, "127.0.0.1", 0, max_batch=max_batch)
    port = server.start()
    ctx = mp.get_context("spawn")
    ready, go, out = ctx.Queue(), ctx.Event(), ctx.Queue()
    procs = [ctx.Process(target=client_process, args=(port, n // clients, i, ready, go, out)) for i in range(clients)]
    try:
        for p in procs:
            p.start()
        for _ in procs:  # every client connected and warmed up
            ready.get(timeout=120)
        go.set()
        results = [out.get(timeout=600) for _ in procs]
    finally:
        for p in procs:
            p.join(timeout=60)
        server.stop()
    lat = [x for r in results for x in r[0]]
    return summarise(lat, max(r[2] for r in results) - min(r[1] for r in results))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--requests", type=int, default=200, help="requests per row (split across the clients)")
    p.add_argument("--threads", type=int, default=1, help="torch threads of the policy (batch-1 steps: 1 is fastest)")
    p.add_argument("--skip-latents", action="store_true", help="act without decoding the latent tokens")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    policy = Policy(build("cpu"), {"resolution": SIZE}, decode=False if args.skip_latents else None)
    rows = [("in-process act()", 1, 1, bench_in_process(policy, args.requests))]
    for clients, max_batch in ((1, 1), (4, 1), (4, 4)):
        rows.append(
            (
                f"loopback server, max_batch={max_batch}",
                clients,
                max_batch,
                bench_server(policy, clients, args.requests, max_batch),
            )
        )
    base = rows[0][3]
    print(
        f"cpu preset, random weights, {SIZE}x{SIZE} frames, decode={policy.decode}, {torch.get_num_threads()} "
        f"torch thread(s), {args.requests} requests per row"
    )
    print(
        f"{'':32s} {'clients':>7s} {'p50 ms':>8s} {'p99 ms':>8s} {'req/s':>8s} {'p50 / in-proc':>14s} "
        f"{'req/s / in-proc':>16s}"
    )
    for name, clients, _, r in rows:
        print(
            f"{name:32s} {clients:7d} {r['p50']:8.2f} {r['p99']:8.2f} {r['rps']:8.1f} "
            f"{r['p50'] / base['p50']:13.2f}x {r['rps'] / base['rps']:15.2f}x"
        )


if __name__ == "__main__":
    main()
