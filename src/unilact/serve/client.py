"""The robot side of the websocket policy protocol: a client, a chunk broker and an `act` adapter.

    client = PolicyClient("gpu-box", 8000, api_key="secret")
    print(client.metadata["chunk"], client.metadata["action_dim"])
    broker = ActionChunkBroker(client)                   # one action per control step
    action = broker.action({"observation/image": rgb, "prompt": "open the drawer"})

    evaluate(RemotePolicy(client), ["reach-v3"], "runs/remote-eval")   # Meta-World as the "robot"

The client raises ServerError on a text frame (the server's error message), on a refused
handshake (wrong API key: HTTP 401) and when the server closes the connection.
"""

from __future__ import annotations

import time
from contextlib import ExitStack
from typing import Any

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import ClientConnection, connect

from unilact.errors import UnilactError
from unilact.serve.protocol import packb, unpackb
from unilact.serve.server import IMAGE_KEY, PROMPT_KEY


class ServerError(UnilactError):
    """The policy server answered with an error, refused the connection or closed it."""


def _closed(e: ConnectionClosed) -> str:
    frame = e.rcvd or e.sent
    return f"code {frame.code} {frame.reason!r}" if frame is not None else "no close frame"


class PolicyClient:
    """A blocking websocket client for one policy server; `metadata` is the server's first frame."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8000,
        api_key: str | None = None,
        wait_s: float = 0.0,
        timeout_s: float | None = None,
    ):
        """`wait_s`: keep retrying a refused connection this long (the server may still be loading).
        `timeout_s`: the longest wait for one reply (None: no limit)."""
        self.uri, self.timeout_s = f"ws://{host}:{port}", timeout_s
        self._stack = ExitStack()
        self._ws = self._stack.enter_context(self._connect(api_key, wait_s))
        metadata = self._recv("the metadata frame")
        self.metadata: dict = unpackb(metadata)

    def _connect(self, api_key: str | None, wait_s: float) -> ClientConnection:
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key is not None else None
        deadline = time.monotonic() + wait_s
        while True:
            try:
                return connect(self.uri, additional_headers=headers, compression=None, max_size=None, proxy=None)
            except InvalidStatus as e:
                body = (e.response.body or b"").decode(errors="replace").strip()
                raise ServerError(
                    f"{self.uri}: connection refused with HTTP {e.response.status_code}: {body}"
                ) from None
            except OSError as e:
                if time.monotonic() >= deadline:
                    raise ServerError(f"{self.uri}: cannot connect ({e})") from None
                time.sleep(0.5)

    def _recv(self, what: str) -> bytes:
        try:
            message = self._ws.recv(timeout=self.timeout_s)
        except ConnectionClosed as e:
            raise ServerError(
                f"{self.uri}: the server closed the connection while we waited for {what} ({_closed(e)})"
            ) from None
        except TimeoutError:
            raise ServerError(f"{self.uri}: no reply within {self.timeout_s} s while waiting for {what}") from None
        if isinstance(message, str):
            raise ServerError(f"{self.uri}: error from the policy server:\n{message}")
        return message

    def infer(self, obs: dict) -> dict:
        """One observation -> the server's reply: {"actions": (chunk, action_dim) float32, "server_timing": ...}."""
        try:
            self._ws.send(packb(obs))
        except ConnectionClosed as e:
            raise ServerError(f"{self.uri}: the connection is closed ({_closed(e)})") from None
        return unpackb(self._recv("the reply"))

    def reset(self) -> None:
        """Start of an episode: the served policy is stateless, so nothing to do (openpi's interface)."""

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ActionChunkBroker:
    """One action per control step from a chunked policy: queries `policy.infer(obs)` when the
    current chunk is used up, after `actions_per_query` actions (None: the whole chunk)."""

    def __init__(self, policy: Any, actions_per_query: int | None = None):
        if actions_per_query is not None and actions_per_query < 1:
            raise UnilactError(f"ActionChunkBroker: actions_per_query must be >= 1 or None, got {actions_per_query}")
        self.policy, self.actions_per_query = policy, actions_per_query
        self.queries = 0
        self.reset()

    def reset(self) -> None:
        """Start of an episode: drop the rest of the current chunk."""
        self._reply: dict | None = None
        self._left = 0
        self._next = 0
        if hasattr(self.policy, "reset"):
            self.policy.reset()

    def infer(self, obs: dict) -> dict:
        """openpi's interface: the reply of the last query with `actions` = this step's (action_dim,) action."""
        if self._left == 0:
            self._reply = self.policy.infer(obs)
            chunk = self._reply["actions"]
            if not isinstance(chunk, np.ndarray) or chunk.ndim != 2 or len(chunk) == 0:
                raise ServerError(f"reply 'actions': expected a (chunk, action_dim) array, got {chunk!r:.80}")
            self._left = min(self.actions_per_query or len(chunk), len(chunk))
            self._next = 0
            self.queries += 1
        action = self._reply["actions"][self._next]
        self._next += 1
        self._left -= 1
        return {**self._reply, "actions": action}

    def action(self, obs: dict) -> np.ndarray:
        """This control step's (action_dim,) action."""
        return self.infer(obs)["actions"]


class RemotePolicy:
    """`Policy.act` / `.reset` over a PolicyClient, so `unilact.eval.rollout.evaluate` can drive a
    served policy: one request per frame, replies stacked like a batched `act`."""

    def __init__(self, client: PolicyClient, image_key: str | None = None, prompt_key: str | None = None):
        self.client = client
        self.image_key = image_key or client.metadata.get("image_key") or IMAGE_KEY
        self.prompt_key = prompt_key or client.metadata.get("prompt_key") or PROMPT_KEY
        self.chunk, self.action_dim = client.metadata.get("chunk"), client.metadata.get("action_dim")

    def reset(self) -> None:
        self.client.reset()

    def act(self, rgb: np.ndarray, instruction: str | list[str]) -> np.ndarray:
        """rgb (H, W, 3) or (B, H, W, 3) uint8 -> (k, A) or (B, k, A) float32."""
        single = rgb.ndim == 3
        frames = rgb[None] if single else rgb
        texts = [instruction] * len(frames) if isinstance(instruction, str) else list(instruction)
        if len(texts) != len(frames):
            raise UnilactError(f"act: {len(frames)} frames but {len(texts)} instructions")
        out = [
            self.client.infer({self.image_key: f, self.prompt_key: t})["actions"]
            for f, t in zip(frames, texts, strict=True)
        ]
        return out[0] if single else np.stack(out)
