"""A websocket policy server speaking openpi's protocol (docs/reference/policy-server.md).

    serve(Policy.from_pretrained("runs/finetune"), port=8000, api_key="secret")    # blocks

    server = PolicyServer(policy, host="127.0.0.1", port=0)                         # tests, benchmarks
    port = server.start()                                                           # background thread
    ...
    server.stop()

On connect the server sends msgpack(metadata) as one binary frame. Each request is msgpack of an
observation dict holding an (H, W, 3) uint8 frame under `image_key` and the instruction under
`prompt_key` (other keys, e.g. `observation/state`, are ignored); the reply is msgpack of
{"actions": (chunk, action_dim) float32, "server_timing": {"infer_ms", "total_ms"}}.
`GET /healthz` answers 200 "OK". A bad request gets its error as a text frame and that connection
is closed with code 1011; a message over `max_message_bytes` is closed with 1009 by websockets.
The other clients are served on. Policy calls run one at a time on a worker thread (the model is
not thread-safe); with `max_batch > 1` requests that are waiting together go through one batched
`act` call.

Safe by default: the server listens on loopback (127.0.0.1) unless given another host, and refuses
to listen on any other address without an API key unless `allow_no_auth=True` (`--allow-no-auth`):
a policy drives a robot, so an open port on the network must be asked for explicitly.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import logging
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from http import HTTPStatus
from typing import TYPE_CHECKING, Any

import numpy as np
from websockets.asyncio.server import serve as ws_serve
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode

from unilact.errors import UnilactError
from unilact.serve.protocol import packb, unpackb

if TYPE_CHECKING:
    from websockets.asyncio.server import ServerConnection
    from websockets.http11 import Request, Response

log = logging.getLogger(__name__)

IMAGE_KEY, PROMPT_KEY = "observation/image", "prompt"
DEFAULT_HOST = "127.0.0.1"
NO_AUTH_FLAG = "--allow-no-auth"
DEFAULT_MAX_MESSAGE_BYTES = 16 * 2**20  # a few 224 px camera frames are < 1 MiB
_ACT_LOCK = threading.Lock()  # one policy call at a time in this process, whichever server makes it


class RequestError(UnilactError):
    """An observation the policy cannot act on: missing key, wrong type, shape or dtype."""


# ---------------------------------------------------------------- who may connect


def is_loopback(host: str) -> bool:
    """True for `localhost` and loopback addresses (127.0.0.0/8, ::1). A name that is not an address
    counts as exposed: what it resolves to is not known here. "" and 0.0.0.0 / :: are every interface."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_exposure(host: str, api_key: str | None, allow_no_auth: bool = False) -> None:
    """Refuse to listen beyond this machine without an API key, unless that is asked for explicitly."""
    if api_key is None and not allow_no_auth and not is_loopback(host):
        raise UnilactError(
            f"serve: --host {host or repr(host)} is reachable from other machines and no --api-key is set, so "
            f"anyone on the network could drive the robot; pass --api-key KEY (clients send "
            f"`Authorization: Api-Key KEY`), or {NO_AUTH_FLAG} to serve without a key "
            f"(Python: api_key= / allow_no_auth=True)"
        )


# ---------------------------------------------------------------- requests and metadata


def parse_request(obs: Any, image_key: str = IMAGE_KEY, prompt_key: str = PROMPT_KEY) -> tuple[np.ndarray, str]:
    """An unpacked observation -> (rgb (H, W, 3) uint8, prompt); RequestError names the key and the problem."""
    if not isinstance(obs, dict):
        raise RequestError(f"the observation must be a map of key -> value, got {type(obs).__name__}")
    for key in (image_key, prompt_key):
        if key not in obs:
            sent = ", ".join(repr(k) for k in list(obs)[:8]) or "none"
            raise RequestError(f"{key!r}: missing from the observation (keys sent: {sent})")
    rgb, prompt = obs[image_key], obs[prompt_key]
    if not isinstance(rgb, np.ndarray):
        raise RequestError(f"{image_key!r}: expected an (H, W, 3) uint8 array, got {type(rgb).__name__}")
    if rgb.dtype != np.uint8:
        raise RequestError(f"{image_key!r}: expected dtype uint8, got {rgb.dtype} (shape {rgb.shape})")
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] < 1 or rgb.shape[1] < 1:
        raise RequestError(f"{image_key!r}: expected shape (H, W, 3) (RGB, channels last), got {rgb.shape}")
    if not isinstance(prompt, str) or not prompt.strip():
        raise RequestError(f"{prompt_key!r}: expected a non-empty instruction string, got {prompt!r:.60}")
    return rgb, prompt


def policy_metadata(policy, image_key: str, prompt_key: str, max_message_bytes: int | None) -> dict:
    """What a robot client needs to know about the served policy (sent on connect)."""
    meta = getattr(policy, "meta", None) or {}
    cfg, latent = meta.get("policy") or {}, meta.get("latent") or {}
    return {
        "server": "unilact",
        "action_dim": getattr(policy, "action_dim", meta.get("action_dim")),
        "chunk": getattr(policy, "chunk", meta.get("chunk")),  # the action horizon of each reply
        "image_key": image_key,
        "image_format": "HxWx3 uint8 RGB (any size; resized to `resolution`)",
        "prompt_key": prompt_key,
        "resolution": meta.get("resolution"),
        # the camera its training frames came from ({"name", "resolution"}, None: not recorded): a robot
        # client renders or crops to match, as examples/robot_loop.py does by default
        "camera": getattr(policy, "camera", None),
        "lam_mode": latent.get("mode"),
        "latent_queries": latent.get("queries"),
        "decode_latents": getattr(policy, "decode", None),
        "text_encoder": cfg.get("text_encoder"),
        "stage": meta.get("stage"),
        "step": meta.get("step"),
        "max_message_bytes": max_message_bytes,
    }


# ---------------------------------------------------------------- the server


@dataclass
class _Job:
    rgb: np.ndarray
    prompt: str
    done: asyncio.Future


class PolicyServer:
    """The websocket server around one policy (anything with `.act(rgb, instruction)`)."""

    def __init__(
        self,
        policy,
        host: str = DEFAULT_HOST,
        port: int = 8000,
        api_key: str | None = None,
        image_key: str = IMAGE_KEY,
        prompt_key: str = PROMPT_KEY,
        max_message_bytes: int | None = DEFAULT_MAX_MESSAGE_BYTES,
        metadata: dict | None = None,
        max_batch: int = 1,
        allow_no_auth: bool = False,
    ):
        if max_batch < 1:
            raise UnilactError(f"serve: max_batch must be >= 1, got {max_batch}")
        check_exposure(host, api_key, allow_no_auth)
        self.policy, self.host, self.port, self.api_key = policy, host, port, api_key
        self.image_key, self.prompt_key, self.max_batch = image_key, prompt_key, max_batch
        self.max_message_bytes = max_message_bytes
        self.metadata = {**policy_metadata(policy, image_key, prompt_key, max_message_bytes), **(metadata or {})}
        self._metadata_frame = packb(self.metadata)  # fails here, not per client, if it cannot travel
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopping: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._queue: asyncio.Queue | None = None

    # ---- running

    async def serve_async(self, ready: threading.Event | None = None) -> None:
        """Serve until `stop()`; sets `self.port` to the bound port (port 0: an ephemeral one)."""
        self._loop, self._stopping = asyncio.get_running_loop(), asyncio.Event()
        queue: asyncio.Queue[_Job] = asyncio.Queue()
        executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy")
        worker = asyncio.create_task(self._batch_worker(queue, executor))
        self._queue = queue
        try:
            async with ws_serve(
                self._handle,
                self.host,
                self.port,
                process_request=self._process_request,
                compression=None,
                max_size=self.max_message_bytes,
            ) as server:
                self.port = server.sockets[0].getsockname()[1]
                log.info("serving the policy on ws://%s:%d (GET /healthz)", self.host, self.port)
                if ready is not None:
                    ready.set()
                await self._stopping.wait()
        finally:
            worker.cancel()
            executor.shutdown(wait=True)

    def run(self) -> None:
        """Serve in this thread until Ctrl-C."""
        try:
            asyncio.run(self.serve_async())
        except KeyboardInterrupt:
            log.info("policy server stopped")

    def start(self, timeout_s: float = 30.0) -> int:
        """Serve from a background thread -> the bound port."""
        ready, failed = threading.Event(), []

        def target() -> None:
            try:
                asyncio.run(self.serve_async(ready))
            except BaseException as e:  # before `ready`: surfaced by start(), e.g. the port is taken
                if ready.is_set():
                    log.exception("the policy server stopped on an error")
                failed.append(e)
                ready.set()

        self._thread = threading.Thread(target=target, name="policy-server", daemon=True)
        self._thread.start()
        if not ready.wait(timeout_s):
            raise UnilactError(f"serve: the server did not start within {timeout_s} s")
        if failed:
            raise UnilactError(f"serve: could not listen on {self.host}:{self.port}: {failed[0]}") from failed[0]
        return self.port

    def stop(self) -> None:
        """Close every connection (code 1001) and end the background thread."""
        if self._loop is not None and self._stopping is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._stopping.set)
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def __enter__(self) -> PolicyServer:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # ---- HTTP: health check and API key

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        if request.path.split("?", 1)[0] == "/healthz":
            return connection.respond(HTTPStatus.OK, "OK\n")
        if self.api_key is not None:
            sent = request.headers.get_all("Authorization")
            expected = f"Api-Key {self.api_key}".encode()
            if len(sent) != 1 or not hmac.compare_digest(sent[0].encode(), expected):
                log.warning("%s: refused, missing or wrong API key", connection.remote_address)
                hint = "missing or wrong API key: send the header 'Authorization: Api-Key <key>'\n"
                return connection.respond(HTTPStatus.UNAUTHORIZED, hint)
        return None

    # ---- websocket: one coroutine per client

    async def _handle(self, ws: ServerConnection) -> None:
        try:
            await ws.send(self._metadata_frame)
            async for message in ws:
                received = time.perf_counter()
                try:
                    if isinstance(message, str):
                        raise RequestError("requests must be binary msgpack frames, got a text frame")
                    rgb, prompt = parse_request(unpackb(message), self.image_key, self.prompt_key)
                except UnilactError as e:
                    await self._fail(ws, f"bad request: {e}", "bad request")
                    return
                try:
                    actions, infer_ms = await self._submit(rgb, prompt)
                except Exception:
                    await self._fail(ws, f"inference failed:\n{traceback.format_exc()}", "inference failed")
                    return
                timing = {"infer_ms": infer_ms, "total_ms": (time.perf_counter() - received) * 1e3}
                await ws.send(packb({"actions": actions, "server_timing": timing}))
        except ConnectionClosed as e:  # the client went away, or sent more than max_message_bytes (1009)
            log.info("%s: connection closed (%s)", ws.remote_address, e)

    async def _fail(self, ws: ServerConnection, text: str, reason: str) -> None:
        """The error as a text frame, then close 1011: the openpi convention."""
        log.warning("%s: %s", ws.remote_address, text.splitlines()[0])
        try:
            await ws.send(text)
            await ws.close(CloseCode.INTERNAL_ERROR, reason)
        except ConnectionClosed:
            pass

    # ---- inference: a queue, one worker thread, optional batching

    async def _submit(self, rgb: np.ndarray, prompt: str) -> tuple[np.ndarray, float]:
        job = _Job(rgb, prompt, asyncio.get_running_loop().create_future())
        await self._queue.put(job)
        return await job.done

    async def _batch_worker(self, queue: asyncio.Queue, executor: ThreadPoolExecutor) -> None:
        """Takes what is waiting (up to max_batch), runs same-sized frames together, answers each job."""
        loop = asyncio.get_running_loop()
        while True:
            jobs = [await queue.get()]
            while len(jobs) < self.max_batch and not queue.empty():
                jobs.append(queue.get_nowait())
            groups: dict[tuple, list[_Job]] = {}
            for job in jobs:
                groups.setdefault(job.rgb.shape, []).append(job)
            for group in groups.values():
                try:
                    actions, ms = await loop.run_in_executor(executor, self._act, group)
                except Exception as e:
                    results = [e] * len(group)
                else:
                    results = [(a, ms) for a in actions]
                for job, result in zip(group, results, strict=True):
                    if job.done.done():  # the client went away meanwhile
                        continue
                    if isinstance(result, Exception):
                        job.done.set_exception(result)
                    else:
                        job.done.set_result(result)

    def _act(self, jobs: list[_Job]) -> tuple[list[np.ndarray], float]:
        """On the worker thread: one policy call for `jobs` -> ([(k, A) float32 per job], ms)."""
        start = time.perf_counter()
        with _ACT_LOCK:
            if len(jobs) == 1:  # exactly the call an in-process caller makes
                out = np.asarray(self.policy.act(jobs[0].rgb, jobs[0].prompt), dtype=np.float32)[None]
            else:
                out = np.asarray(
                    self.policy.act(np.stack([j.rgb for j in jobs]), [j.prompt for j in jobs]), dtype=np.float32
                )
        ms = (time.perf_counter() - start) * 1e3
        if out.ndim != 3 or len(out) != len(jobs):
            raise UnilactError(
                f"policy.act returned shape {out.shape[1:] if len(jobs) == 1 else out.shape}; "
                f"expected (chunk, action_dim) per frame"
            )
        return list(out), ms


def serve(
    policy,
    host: str = DEFAULT_HOST,
    port: int = 8000,
    api_key: str | None = None,
    image_key: str = IMAGE_KEY,
    prompt_key: str = PROMPT_KEY,
    max_message_bytes: int | None = DEFAULT_MAX_MESSAGE_BYTES,
    metadata: dict | None = None,
    max_batch: int = 1,
    allow_no_auth: bool = False,
) -> None:
    """Serve `policy` on ws://host:port until Ctrl-C (see the module docstring for the protocol)."""
    PolicyServer(
        policy, host, port, api_key, image_key, prompt_key, max_message_bytes, metadata, max_batch, allow_no_auth
    ).run()
