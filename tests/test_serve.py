"""The websocket policy server (openpi protocol), its client, the chunk broker and model packages."""

import importlib.util
import ipaddress
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from fixtures.tiny_models import save_tiny_text_model
from test_lerobot import make_episode, write_dataset
from test_policy import stage_cfg
from test_rollout import RecordingEnv
from test_stage1 import tiny_cfg
from unilact.cli import main
from unilact.errors import UnilactError
from unilact.eval import rollout
from unilact.eval.rollout import evaluate
from unilact.policy import Policy
from unilact.serve.client import ActionChunkBroker, PolicyClient, RemotePolicy, ServerError
from unilact.serve.protocol import ProtocolError, packb, unpackb
from unilact.serve.server import PolicyServer, RequestError, parse_request
from unilact.train.stage1 import train_lam
from unilact.train.stage3 import finetune

KEY = "test-key"
LIMIT = 64 * 1024  # max_message_bytes of the test server
IMG, PROMPT = "observation/image", "prompt"
ROOT = Path(__file__).resolve().parents[1]


def frames(n, seed=0, shape=(40, 48, 3)):
    return np.random.default_rng(seed).integers(0, 256, (n, *shape), dtype=np.uint8)


def load_example():
    spec = importlib.util.spec_from_file_location("robot_loop", ROOT / "examples" / "robot_loop.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ---------------------------------------------------------------- fixtures: a tiny trained policy, served


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny LAM + fine-tuned policy (a few steps: the weights only need to be a real policy's)."""
    root = tmp_path_factory.mktemp("serve")
    text = save_tiny_text_model(root / "bert")
    rng = np.random.default_rng(0)
    dataset = write_dataset(root / "ds", [make_episode(rng, t=18, index=i) for i in range(2)])
    lam = train_lam(dataset, root / "lam", tiny_cfg(steps=2, holdout=0.0), progress=False)
    run = finetune(dataset, root / "ft", stage_cfg(text, steps=2), lam_run=lam, progress=False)
    return {"text": text, "lam": lam, "run": run, "root": root}


@pytest.fixture(scope="module")
def policy(trained):
    return Policy.from_pretrained(trained["run"])


@pytest.fixture(scope="module")
def port(policy):
    server = PolicyServer(policy, "127.0.0.1", 0, api_key=KEY, max_message_bytes=LIMIT)
    yield server.start()
    server.stop()


def serving(policy, **kw):
    """A fresh server for one test (stopped by the caller)."""
    server = PolicyServer(policy, "127.0.0.1", 0, **kw)
    return server, server.start()


class MeanPolicy:
    """A deterministic double: every action is the frame's mean intensity / 255 (+ 1 for 'shift')."""

    chunk, action_dim = 3, 4

    def __init__(self, delay_s=0.0):
        self.delay_s, self.batches = delay_s, []

    def reset(self):
        pass

    def act(self, rgb, instruction):
        if instruction == "boom" or (isinstance(instruction, list) and "boom" in instruction):
            raise RuntimeError("the model exploded")
        time.sleep(self.delay_s)
        batch = rgb[None] if rgb.ndim == 3 else rgb
        texts = [instruction] * len(batch) if isinstance(instruction, str) else instruction
        self.batches.append(len(batch))
        v = batch.reshape(len(batch), -1).mean(1) / 255 + np.array([t == "shift" for t in texts])
        out = np.broadcast_to(v[:, None, None], (len(batch), self.chunk, self.action_dim)).astype(np.float32)
        return out[0] if rgb.ndim == 3 else out


# ---------------------------------------------------------------- the wire format


def test_protocol_round_trip_of_arrays_scalars_and_nested_maps():
    obj = {
        "u8": frames(1)[0],
        "f4": np.linspace(0, 1, 7, dtype=np.float32),
        "f8be": np.arange(4, dtype=">f8"),
        "bool": np.array([True, False]),
        "i64": np.arange(-3, 3).reshape(2, 3),
        "empty": np.zeros((0, 5), np.int16),
        "zero_d": np.array(2.5),
        "strided": np.arange(20, dtype=np.int32).reshape(4, 5)[:, ::2],
        "scalars": [np.float32(1.25), np.int64(-7), np.bool_(True), np.uint8(255)],
        "nested": {"a": [1, "two", None, {"b": np.float16(0.5)}], "bytes": b"\x00\x01"},
        "text": "open the drawer",
    }
    back = unpackb(packb(obj))
    assert back.keys() == obj.keys()
    for key in ("u8", "f4", "f8be", "bool", "i64", "empty", "zero_d", "strided"):
        assert back[key].dtype == obj[key].dtype and back[key].shape == obj[key].shape, key
        assert np.array_equal(back[key], obj[key]), key
        assert back[key].flags.writeable
    for got, sent in zip(back["scalars"], obj["scalars"], strict=True):
        assert type(got) is type(sent) and got == sent
    assert back["nested"]["a"][:3] == [1, "two", None] and back["nested"]["a"][3]["b"] == np.float16(0.5)
    assert back["nested"]["bytes"] == b"\x00\x01" and back["text"] == "open the drawer"


def _ext(**fields):
    return msgpack.packb({b"__ndarray__": True, **{k.encode(): v for k, v in fields.items()}}, use_bin_type=True)


@pytest.mark.parametrize(
    "data, match",
    [
        (b"\xc1\x00junk", "not a msgpack message"),
        (b"", "not a msgpack message"),
        (msgpack.packb(1) + b"trailing", "not a msgpack message"),
        (_ext(data=b"\x80\x04N.", dtype="|O", shape=[1]), "'|O'.*refused"),  # a pickle, never loaded
        (_ext(data=b"\x00" * 8, dtype="|V8", shape=[1]), "refused"),
        (_ext(data=b"\x00" * 8, dtype="<c8", shape=[1]), "refused"),
        (_ext(data=b"\x00" * 8, dtype="<i4,<i4", shape=[1]), "refused"),
        (_ext(data=b"\x00" * 8, dtype="nonsense", shape=[1]), "not a numpy dtype"),
        (_ext(data=b"\x00" * 8, dtype="<f4", shape=[3]), "needs 12 bytes"),
        (_ext(data=b"\x00" * 8, dtype="<f4", shape=[-2, -1]), "non-negative"),
        (_ext(data=b"\x00" * 8, dtype="<f4"), "b'shape' is missing"),
        (_ext(data="text", dtype="<f4", shape=[1]), "must be bytes"),
        (msgpack.packb({b"__npgeneric__": True, b"data": 300, b"dtype": "|u1"}), "does not fit"),
        (msgpack.packb(msgpack.ExtType(1, b"x")), "extension type 1"),
    ],
)
def test_protocol_refuses_malformed_and_unsafe_messages(data, match):
    with pytest.raises(ProtocolError, match=match):
        unpackb(data)


def test_packing_refuses_object_and_complex_arrays():
    for bad in (np.array([{"x": 1}], dtype=object), np.array([1j]), np.zeros(2, dtype="i4,f4")):
        with pytest.raises(ProtocolError, match="refused"):
            packb(bad)


@pytest.mark.parametrize(
    "obs, match",
    [
        ([1, 2], "must be a map"),
        ({PROMPT: "x"}, "'observation/image': missing"),
        ({IMG: np.zeros((8, 8, 3), np.uint8)}, "'prompt': missing"),
        ({IMG: np.zeros((8, 8, 3), np.float32), PROMPT: "x"}, "'observation/image': expected dtype uint8, got float32"),
        ({IMG: np.zeros((3, 8, 8), np.uint8), PROMPT: "x"}, r"'observation/image': expected shape \(H, W, 3\)"),
        ({IMG: np.zeros((0, 8, 3), np.uint8), PROMPT: "x"}, "expected shape"),
        ({IMG: [[1, 2, 3]], PROMPT: "x"}, "got list"),
        ({IMG: np.zeros((8, 8, 3), np.uint8), PROMPT: 3}, "'prompt': expected a non-empty instruction string"),
        ({IMG: np.zeros((8, 8, 3), np.uint8), PROMPT: " "}, "'prompt'"),
    ],
)
def test_requests_are_validated_with_errors_naming_the_key(obs, match):
    with pytest.raises(RequestError, match=match):
        parse_request(obs)


def test_chunk_broker_returns_one_action_per_step_and_requeries():
    class Fake:
        calls = 0

        def infer(self, obs):
            Fake.calls += 1
            return {"actions": np.arange(5 * 4, dtype=np.float32).reshape(5, 4) + 100 * Fake.calls}

    broker = ActionChunkBroker(Fake(), actions_per_query=2)
    got = [broker.action({})[0] for _ in range(5)]
    assert got == [100, 104, 200, 204, 300] and broker.queries == 3
    broker.reset()  # a new episode drops the rest of the chunk
    assert broker.action({})[0] == 400
    whole = ActionChunkBroker(Fake())
    assert [whole.action({})[0] for _ in range(6)] == [500, 504, 508, 512, 516, 600]


# ---------------------------------------------------------------- the server with a tiny trained policy


def test_metadata_frame_on_connect_and_health_check(port, policy):
    with PolicyClient("127.0.0.1", port, api_key=KEY) as client:
        meta = client.metadata
    assert meta["action_dim"] == policy.action_dim == 4 and meta["chunk"] == policy.chunk == 5
    assert meta["image_key"] == IMG and meta["prompt_key"] == PROMPT and meta["resolution"] == 32
    assert meta["lam_mode"] == "unilarn" and meta["max_message_bytes"] == LIMIT
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5) as r:  # no API key needed
        assert r.status == 200 and r.read() == b"OK\n"


def test_wrong_or_missing_api_key_is_refused(port):
    for key in ("wrong", None):
        with pytest.raises(ServerError, match="HTTP 401.*Api-Key"):
            PolicyClient("127.0.0.1", port, api_key=key)
    with pytest.raises(urllib.error.HTTPError, match="401"):
        urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=5)


def test_remote_actions_equal_in_process_act(port, policy):
    rgb = frames(1, seed=3)[0]
    with PolicyClient("127.0.0.1", port, api_key=KEY) as client:
        reply = client.infer({IMG: rgb, PROMPT: "open the drawer", "observation/state": np.zeros(39, np.float32)})
        again = client.infer({IMG: rgb, PROMPT: "push the button"})  # the connection stays open
    here = policy.act(rgb, "open the drawer")
    assert reply["actions"].dtype == np.float32 and reply["actions"].shape == (5, 4)
    assert np.array_equal(reply["actions"], here)
    assert np.array_equal(again["actions"], policy.act(rgb, "push the button"))
    timing = reply["server_timing"]
    assert 0 < timing["infer_ms"] <= timing["total_ms"]


def raw_request(port, payload):
    """Send one raw frame -> ("reply", dict) or ("error", text frame, close code) or ("closed", None, code)."""
    with connect(
        f"ws://127.0.0.1:{port}",
        additional_headers={"Authorization": f"Api-Key {KEY}"},
        compression=None,
        max_size=None,
        proxy=None,
        open_timeout=30,
    ) as ws:
        unpackb(ws.recv(timeout=30))  # the metadata frame
        try:
            ws.send(payload)
            message = ws.recv(timeout=30)
        except ConnectionClosed as e:
            return "closed", None, e.rcvd.code if e.rcvd else None
        if not isinstance(message, str):
            return "reply", unpackb(message), None
        try:
            ws.recv(timeout=30)
        except ConnectionClosed as e:
            return "error", message, e.rcvd.code if e.rcvd else None
        return "error", message, "still open"


MALFORMED = [
    (packb({IMG: np.zeros((32, 32), np.uint8), PROMPT: "x"}), "expected shape"),
    (packb({IMG: np.zeros((32, 32, 4), np.uint8), PROMPT: "x"}), "expected shape"),
    (packb({IMG: np.zeros((32, 32, 3), np.float32), PROMPT: "x"}), "expected dtype uint8"),
    (packb({IMG: np.zeros((32, 32, 3), np.int64), PROMPT: "x"}), "expected dtype uint8"),
    (packb({PROMPT: "x"}), "'observation/image': missing"),
    (packb({IMG: np.zeros((32, 32, 3), np.uint8)}), "'prompt': missing"),
    (packb({IMG: np.zeros((32, 32, 3), np.uint8), PROMPT: b"bytes"}), "'prompt'"),
    (packb([1, 2, 3]), "must be a map"),
    (b"\xc1not msgpack at all", "not a msgpack message"),
    (_ext(data=b"\x80\x04N.", dtype="|O", shape=[1]), "refused"),
    ("a text frame", "binary msgpack"),
    (packb({IMG: np.zeros((160, 160, 3), np.uint8), PROMPT: "x"}), None),  # 76 KB > LIMIT: closed with 1009
]


def test_burst_of_malformed_requests_then_a_valid_one(port, policy):
    """100 malformed requests from 5 concurrent clients while a well-behaved client keeps acting."""
    rgb = frames(1, seed=5)[0]
    expected = policy.act(rgb, "reach the button")
    stop, good = threading.Event(), []

    def well_behaved():
        with PolicyClient("127.0.0.1", port, api_key=KEY) as client:
            while not stop.is_set():
                good.append(np.array_equal(client.infer({IMG: rgb, PROMPT: "reach the button"})["actions"], expected))

    def attacker(worker):
        out = []
        for i in range(20):
            payload, match = MALFORMED[(worker * 20 + i) % len(MALFORMED)]
            out.append((raw_request(port, payload), match))
        return out

    bystander = threading.Thread(target=well_behaved)
    bystander.start()
    with ThreadPoolExecutor(5) as pool:
        results = [r for rs in pool.map(attacker, range(5)) for r in rs]
    stop.set()
    bystander.join()
    assert len(results) == 100
    for (kind, text, code), match in results:
        if match is None:  # oversized: websockets closes with "message too big"
            assert kind == "closed" and code == 1009, (kind, text, code)
        else:
            assert kind == "error" and code == 1011, (kind, text, code)
            assert text.startswith("bad request:") and match in text, (text, match)
    assert good and all(good)
    kind, reply, _ = raw_request(port, packb({IMG: rgb, PROMPT: "reach the button"}))
    assert kind == "reply" and np.array_equal(reply["actions"], expected)


def test_several_clients_at_once_get_their_own_answers(port, policy):
    prompts = ["open the drawer", "push", "reach the button", "close the window"]
    rgbs = frames(4 * 3, seed=7).reshape(4, 3, 40, 48, 3)
    expected = [[policy.act(rgbs[c, i], prompts[c]) for i in range(3)] for c in range(4)]

    def client_run(c):
        with PolicyClient("127.0.0.1", port, api_key=KEY) as client:
            return [client.infer({IMG: rgbs[c, i], PROMPT: prompts[c]})["actions"] for i in range(3)]

    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(client_run, range(4)))
    for c in range(4):
        for i in range(3):
            assert np.array_equal(got[c][i], expected[c][i]), (c, i)


def test_batching_queue_answers_each_client_with_its_own_frame():
    double = MeanPolicy(delay_s=0.05)
    server, port = serving(double, max_batch=8)
    try:

        def client_run(c):
            with PolicyClient("127.0.0.1", port) as client:
                return [
                    client.infer({IMG: np.full((8, 8, 3), 10 * c + i, np.uint8), PROMPT: "shift" if c % 2 else "stay"})[
                        "actions"
                    ]
                    for i in range(4)
                ]

        with ThreadPoolExecutor(6) as pool:
            got = list(pool.map(client_run, range(6)))
    finally:
        server.stop()
    for c in range(6):
        for i in range(4):
            assert np.allclose(got[c][i], (10 * c + i) / 255 + c % 2), (c, i)
    assert max(double.batches) > 1  # requests that waited together went through one call


def test_an_inference_error_goes_to_that_client_only():
    server, port = serving(MeanPolicy())
    try:
        with PolicyClient("127.0.0.1", port) as ok_client:
            with PolicyClient("127.0.0.1", port) as bad, pytest.raises(ServerError, match="RuntimeError: the model"):
                bad.infer({IMG: np.zeros((4, 4, 3), np.uint8), PROMPT: "boom"})
            assert ok_client.infer({IMG: np.zeros((4, 4, 3), np.uint8), PROMPT: "x"})["actions"].shape == (3, 4)
    finally:
        server.stop()


def test_a_taken_port_is_a_clear_error(port):
    with pytest.raises(UnilactError, match=f"could not listen on 127.0.0.1:{port}"):
        PolicyServer(MeanPolicy(), "127.0.0.1", port).start()


# ---------------------------------------------------------------- safe by default


def listening_addresses(port: int) -> set[str]:
    """Local addresses of the TCP sockets listening on `port`, from Linux's /proc/net/tcp and tcp6."""
    found = set()
    for name in ("tcp", "tcp6"):
        path = Path("/proc/net") / name
        for line in path.read_text().splitlines()[1:] if path.exists() else []:
            local, state = line.split()[1], line.split()[3]
            addr, hex_port = local.split(":")
            if state != "0A" or int(hex_port, 16) != port:  # 0A = LISTEN
                continue
            raw = bytes.fromhex(addr)  # 32-bit words in host (little-endian) order
            raw = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
            found.add(str(ipaddress.ip_address(raw)))
    return found


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="reads Linux's socket table")
def test_serve_without_host_listens_on_loopback_only(trained):
    port = free_port()
    cmd = [sys.executable, "-m", "unilact.cli", "serve", "--policy", str(trained["run"]), "--port", str(port)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 120
        while True:
            assert proc.poll() is None, proc.stdout.read()
            try:
                assert urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5).status == 200
                break
            except OSError:
                assert time.monotonic() < deadline, "server did not come up"
                time.sleep(0.5)
        assert listening_addresses(port) == {"127.0.0.1"}  # not 0.0.0.0 / :: (every interface)
        with PolicyClient("127.0.0.1", port) as client:  # no key needed on loopback
            assert client.infer({IMG: frames(1)[0], PROMPT: "reach"})["actions"].shape == (5, 4)
    finally:
        proc.terminate()
        proc.wait(timeout=30)


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.0.2.7", "gpu-box.example"])
def test_serve_on_the_network_without_a_key_is_refused(host, capsys):
    # refused before the policy loads: the run directory need not exist
    assert main(["serve", "--policy", "no-such-run", "--host", host]) == 2
    err = capsys.readouterr().err
    assert f"--host {host} is reachable from other machines and no --api-key is set" in err
    assert "--allow-no-auth" in err and "pass --api-key KEY" in err


def test_refusal_is_a_nonzero_exit_of_the_real_command():
    cmd = [sys.executable, "-m", "unilact.cli", "serve", "--policy", "no-such-run", "--host", "0.0.0.0"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "--allow-no-auth" in done.stderr, done.stderr


def test_policy_server_exposure_rules():
    assert PolicyServer(MeanPolicy(), port=0).host == "127.0.0.1"
    for host in ("127.0.0.1", "127.0.0.2", "localhost", "::1"):
        PolicyServer(MeanPolicy(), host, 0)  # loopback: no key needed
    with pytest.raises(UnilactError, match="--allow-no-auth"):
        PolicyServer(MeanPolicy(), "0.0.0.0", 0)
    with pytest.raises(UnilactError, match="--allow-no-auth"):
        PolicyServer(MeanPolicy(), "", 0)  # "" is every interface to asyncio
    assert PolicyServer(MeanPolicy(), "0.0.0.0", 0, api_key=KEY).api_key == KEY
    assert PolicyServer(MeanPolicy(), "0.0.0.0", 0, allow_no_auth=True).host == "0.0.0.0"


def test_allow_no_auth_is_accepted_by_the_command(monkeypatch):
    seen = {}
    monkeypatch.setattr("unilact.policy.Policy.from_pretrained", lambda run, device: MeanPolicy())
    monkeypatch.setattr("unilact.serve.server.serve", lambda policy, **kw: seen.update(kw))
    assert main(["serve", "--policy", "run", "--host", "0.0.0.0", "--allow-no-auth"]) == 0
    assert (seen["host"], seen["api_key"], seen["allow_no_auth"]) == ("0.0.0.0", None, True)


def test_model_package_loads_in_a_fresh_process_without_its_data(trained, tmp_path):
    """Train on a throwaway dataset + LAM copy, copy the run elsewhere, delete everything else."""
    rng = np.random.default_rng(1)
    dataset = write_dataset(tmp_path / "ds", [make_episode(rng, t=16, index=0)])
    lam = shutil.copytree(trained["lam"], tmp_path / "lam")
    run = finetune(dataset, tmp_path / "ft", stage_cfg(trained["text"], steps=2), lam_run=lam, progress=False)
    rgb = frames(2, seed=9, shape=(32, 32, 3))
    here = Policy.from_pretrained(run).act(rgb, ["open the drawer", "push"])
    package = Path(shutil.copytree(run, tmp_path / "package"))
    for path in (dataset, lam, run):
        shutil.rmtree(path)
    np.save(tmp_path / "rgb.npy", rgb)
    code = (
        "import numpy as np, sys; from unilact.policy import Policy; p = Policy.from_pretrained(sys.argv[1]); "
        "np.save(sys.argv[3], p.act(np.load(sys.argv[2]), ['open the drawer', 'push']))"
    )
    subprocess.run(
        [sys.executable, "-c", code, str(package), str(tmp_path / "rgb.npy"), str(tmp_path / "out.npy")],
        check=True,
        cwd=tmp_path,
    )
    assert np.array_equal(np.load(tmp_path / "out.npy"), here)


# ---------------------------------------------------------------- the robot loop over loopback


class StateExpert:
    """A deterministic policy double: the scripted expert's action for the one running env, repeated."""

    chunk, action_dim = 3, 4

    def reset(self):
        pass

    def act(self, rgb, instruction):
        (env,) = [e for e in RecordingEnv.live if e.running]
        chunk = np.repeat(env.expert_action(env.state)[None], self.chunk, axis=0)
        return chunk if rgb.ndim == 3 else chunk[None]


def per_episode(result, task="reach-v3"):
    return [(e["success"], e["steps"]) for e in result["tasks"][task]["per_episode"]]


EVAL = dict(episodes=2, max_steps=45, seed=0, videos_per_task=0, resolution=32, progress=False)


def test_loopback_robot_loop_matches_in_process_eval(monkeypatch, tmp_path):
    monkeypatch.setattr(rollout, "TaskEnv", RecordingEnv)
    monkeypatch.setattr(RecordingEnv, "max_steps", EVAL["max_steps"])
    double = StateExpert()
    here = per_episode(evaluate(double, ["reach-v3"], tmp_path / "here", **EVAL))
    server, port = serving(double)
    try:
        with PolicyClient("127.0.0.1", port) as client:
            remote = per_episode(evaluate(RemotePolicy(client), ["reach-v3"], tmp_path / "remote", **EVAL))
            loop = load_example().run(
                client, "reach-v3", 2, 45, 0, camera="workspace", resolution=32, env_cls=RecordingEnv
            )  # the double records no camera: named here
    finally:
        server.stop()
    assert remote == here and [(r["success"], r["steps"]) for r in loop] == here
    assert {ok for ok, _ in here} == {True, False}, here  # one success, one time-out: both paths are compared


def test_loopback_eval_with_the_tiny_policy_matches_in_process(port, policy, tmp_path):
    cfg = {**EVAL, "max_steps": 12}
    here = evaluate(policy, ["reach-v3"], tmp_path / "here", **cfg)
    with PolicyClient("127.0.0.1", port, api_key=KEY) as client:
        remote = evaluate(RemotePolicy(client), ["reach-v3"], tmp_path / "remote", **cfg)
    assert per_episode(remote) == per_episode(here) and remote["settings"]["execute"] == 5


def test_robot_loop_example_help():
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "robot_loop.py"), "--help"], capture_output=True, text=True, check=True
    )
    assert "--policy" in out.stdout and "--actions-per-query" in out.stdout
