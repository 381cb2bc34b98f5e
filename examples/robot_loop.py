"""A robot control loop driving a served policy, with the Meta-World env standing in for the robot.

Every control step grabs a camera frame and executes one action; the chunk broker asks the policy
server for a new action chunk only when the current one is used up. Episodes use the evaluation
layout seeds and instructions of `unilact eval`, so the success rate is comparable with it.

    unilact serve --policy runs/finetune --host 0.0.0.0 --port 8000 --api-key KEY &     # on the GPU box
    python examples/robot_loop.py --host gpu-box --port 8000 --api-key KEY --task reach-v3 --episodes 10

    python examples/robot_loop.py --policy runs/finetune --compare      # loopback server + in-process eval
"""

from __future__ import annotations

import argparse
import os
import tempfile
import warnings

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
warnings.filterwarnings("ignore", message="Constant", category=UserWarning)  # the Meta-World experts' gains


def run_episode(
    broker,
    env,
    seed: int,
    instruction: str,
    max_steps: int,
    image_key: str = "observation/image",
    prompt_key: str = "prompt",
) -> tuple[bool, int]:
    """One episode on `env` from layout `seed` -> (success, steps executed)."""
    broker.reset()
    env.reset(seed)
    for step in range(1, max_steps + 1):
        rgb = env.render()[0]  # the camera frame of this control step
        action = np.clip(broker.action({image_key: rgb, prompt_key: instruction}), -1.0, 1.0)
        _, success = env.step(action)
        if success:
            return True, step
    return False, max_steps


def run(
    client,
    task: str,
    episodes: int,
    max_steps: int = 250,
    seed: int = 0,
    camera: str | None = None,
    resolution: int | None = None,
    actions_per_query: int | None = None,
    instructions: str = "train",
    env_cls=None,
) -> list[dict]:
    """`episodes` episodes of `task` through `client` -> [{"episode", "seed", "success", "steps"}, ...].
    `camera` / `resolution` None: the camera the served policy was trained on (its metadata's `camera`)."""
    from unilact.eval.rollout import episode_instruction, eval_seed
    from unilact.serve.client import ActionChunkBroker
    from unilact.sim.metaworld import TaskEnv

    broker = ActionChunkBroker(client, actions_per_query)
    image_key = client.metadata.get("image_key", "observation/image")
    prompt_key = client.metadata.get("prompt_key", "prompt")
    camera, resolution = frames_camera(client.metadata, camera, resolution)
    env = (env_cls or TaskEnv)(task, camera, resolution)
    results = []
    try:
        for i in range(episodes):
            s = eval_seed(seed, task, i)
            ok, steps = run_episode(
                broker, env, s, episode_instruction(task, instructions, i), max_steps, image_key, prompt_key
            )
            results.append({"episode": i, "seed": s, "success": ok, "steps": steps})
    finally:
        env.close()
    return results


def frames_camera(metadata: dict, camera: str | None, resolution: int | None) -> tuple[str, int]:
    """(camera, resolution) to render: those asked for, else the served policy's training camera.
    A camera other than the policy's is named; a policy that records none needs them given."""
    trained = metadata.get("camera")
    if trained is None and (camera is None or resolution is None):
        raise SystemExit(
            "the served policy records no camera (trained before it was recorded, or not by "
            "`unilact collect` data); pass --camera and --resolution"
        )
    camera, resolution = camera or trained["name"], resolution or trained["resolution"]
    if trained and (camera, resolution) != (trained["name"], trained["resolution"]):
        print(
            f"note: the policy was trained on {trained['name']} frames at {trained['resolution']} px; this loop "
            f"renders {camera} at {resolution} px"
        )
    return camera, resolution


def main(argv: list[str] | None = None) -> None:
    head, _, usage = __doc__.partition("\n\n")
    p = argparse.ArgumentParser(description=head, formatter_class=argparse.RawDescriptionHelpFormatter, epilog=usage)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--api-key", default=None)
    p.add_argument("--policy", default=None, help="a trained policy directory: serve it on a loopback port first")
    p.add_argument("--task", default="reach-v3")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--max-steps", type=int, default=250)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--camera", default=None, help="Meta-World camera (default: the policy's training camera)")
    p.add_argument(
        "--resolution",
        type=int,
        default=None,
        help="camera frame size (default: the policy's training camera's; the server resizes)",
    )
    p.add_argument("--actions-per-query", type=int, default=None, help="actions executed per chunk (default: all)")
    p.add_argument("--compare", action="store_true", help="with --policy: also run in-process `evaluate`")
    args = p.parse_args(argv)

    from unilact.serve.client import PolicyClient

    server = policy = None
    if args.policy:
        from unilact.policy import Policy
        from unilact.serve.server import PolicyServer

        policy = Policy.from_pretrained(args.policy)
        server = PolicyServer(policy, "127.0.0.1", 0, api_key=args.api_key)
        args.host, args.port = "127.0.0.1", server.start()
    try:
        with PolicyClient(args.host, args.port, args.api_key, wait_s=30.0) as client:
            print(f"connected to ws://{args.host}:{args.port}: {client.metadata}")
            camera, resolution = frames_camera(client.metadata, args.camera, args.resolution)
            results = run(
                client,
                args.task,
                args.episodes,
                args.max_steps,
                args.seed,
                camera=camera,
                resolution=resolution,
                actions_per_query=args.actions_per_query,
            )
        for r in results:
            print(
                f"episode {r['episode']} (seed {r['seed']}): {'success' if r['success'] else 'failure'} "
                f"after {r['steps']} steps"
            )
        print(f"remote robot loop: {sum(r['success'] for r in results)}/{len(results)} successes on {args.task}")
        if args.compare and policy is not None:
            from unilact.eval.rollout import evaluate

            with tempfile.TemporaryDirectory() as out:
                res = evaluate(
                    policy,
                    [args.task],
                    out,
                    args.episodes,
                    max_steps=args.max_steps,
                    seed=args.seed,
                    execute=args.actions_per_query,
                    videos_per_task=0,
                    camera=camera,
                    resolution=resolution,
                    progress=False,
                )
            task = res["tasks"][args.task]
            same = [(e["success"], e["steps"]) for e in task["per_episode"]] == [
                (r["success"], r["steps"]) for r in results
            ]
            print(
                f"in-process evaluate:  {task['successes']}/{task['episodes']} successes "
                f"(per-episode success and steps identical: {same})"
            )
    finally:
        if server is not None:
            server.stop()


if __name__ == "__main__":
    main()
