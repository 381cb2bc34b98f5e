"""Meta-World v3 tasks with seeded random layouts, scripted experts and a fast RGB-D camera.

Measured facts this module relies on are in `docs/reference/metaworld.md`; the camera choice is
explained in `docs/camera.md`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

# MuJoCo picks its GL backend at import time; EGL was the fastest offscreen backend measured.
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402

from unilact.errors import ConfigError, UnilactError, did_you_mean  # noqa: E402

MT10 = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
)

# Meta-World's own control rate: timestep 2.5 ms x frame_skip 5 (`metadata["render_fps"]`).
FPS = 80


@dataclass(frozen=True)
class CameraView:
    """A free camera: looks at `lookat` from `distance` metres, azimuth/elevation in degrees."""

    lookat: tuple[float, float, float]
    distance: float
    azimuth: float
    elevation: float


# Our own view (see docs/camera.md): from the robot's front-right, above the table, framing the
# whole reachable workspace, including the goal markers of reach / push / pick-place. It is the
# pose (0.85, 0.35, 0.6) -> (0, 0.7, 0.1) measured in docs/reference/metaworld.md, pulled back and
# widened to keep the window and door handles in frame. Free cameras use the model's global fovy
# (45 degrees).
VIEWS = {
    "workspace": CameraView(lookat=(0.0, 0.68, 0.12), distance=1.25, azimuth=150.0, elevation=-32.0),
    # That measured pose itself (0.85, 0.35, 0.6) -> (0, 0.7, 0.1): 0.2 m closer, objects ~1.4x larger.
    "near": CameraView(lookat=(0.0, 0.7, 0.1), distance=1.046, azimuth=157.6, elevation=-28.6),
}
# Built-in fixed cameras that render upside-down and need a 180 degree turn.
_FLIPPED = {"corner", "corner2", "corner3", "corner4"}
BUILTIN_CAMERAS = ("corner", "corner2", "corner3", "corner4", "topview", "behindGripper", "gripperPOV")
# The view LeRobot's Meta-World env renders (lerobot/envs/metaworld.py, docs/lerobot.md): the built-in
# corner2 camera moved to this position, frames turned upright.
LEROBOT_CAMERA = "corner2_lerobot"
LEROBOT_CORNER2_POS = (0.75, 0.075, 0.7)
CAMERAS = tuple(VIEWS) + BUILTIN_CAMERAS + (LEROBOT_CAMERA,)


def resolve_tasks(spec: str | list[str] | tuple[str, ...]) -> list[str]:
    """`mt10`, a comma-separated string or a list of task names -> validated v3 task names."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    names = spec.split(",") if isinstance(spec, str) else list(spec)
    tasks: list[str] = []
    for raw in (n.strip() for n in names):
        if raw.lower() == "mt10":
            tasks.extend(MT10)
            continue
        name = raw if raw.endswith("-v3") else raw + "-v3"
        if name not in ALL_V3_ENVIRONMENTS:
            raise ConfigError(f"unknown Meta-World task {raw!r}{did_you_mean(name, ALL_V3_ENVIRONMENTS)}")
        tasks.append(name)
    if not tasks:
        raise ConfigError("no tasks given")
    return list(dict.fromkeys(tasks))  # dedupe, keep order


def check_camera(name: str) -> str:
    if name not in CAMERAS:
        raise ConfigError(f"unknown camera {name!r}{did_you_mean(name, CAMERAS)}; choose one of {', '.join(CAMERAS)}")
    return name


class RGBDCamera:
    """One-pass RGB + metric depth of one camera: renders RGB, then reads the same frame's z-buffer.

    Multisampling is switched off before the context is created (with it on, same-frame depth was
    wrong by tens of metres), and shadows / reflections are off (3x faster, no visible loss at 128 px)
    except in LeRobot's view, which renders them.
    """

    def __init__(self, model: mujoco.MjModel, camera: str, size: int):
        check_camera(camera)
        model.vis.quality.offsamples = 0
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, size)
        self.model, self.size, self.camera_name = model, size, camera
        try:
            self.renderer = mujoco.Renderer(model, size, size)
        except mujoco.FatalError as e:
            raise UnilactError(
                f"cannot open an offscreen OpenGL context ({e}); MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}. "
                "Import unilact before mujoco (or set MUJOCO_GL=egl / osmesa), and install the GL "
                "packages with scripts/setup.sh"
            ) from None
        self.flip = camera in _FLIPPED or camera == LEROBOT_CAMERA
        # LeRobot's renderer keeps MuJoCo's shadows and reflections: so does its view here
        self.effects = camera == LEROBOT_CAMERA
        self.camera = mujoco.MjvCamera()
        if camera in VIEWS:
            view = VIEWS[camera]
            self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
            self.camera.lookat[:] = view.lookat
            self.camera.distance = view.distance
            self.camera.azimuth = view.azimuth
            self.camera.elevation = view.elevation
        else:
            fixed = "corner2" if camera == LEROBOT_CAMERA else camera
            self.camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
            self.camera.fixedcamid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, fixed)
            if camera == LEROBOT_CAMERA:  # only rendering reads a camera's pose: the dynamics are unchanged
                model.cam_pos[self.camera.fixedcamid] = LEROBOT_CORNER2_POS
        extent = model.stat.extent
        self.near = np.float32(model.vis.map.znear * extent)
        self.far = np.float32(model.vis.map.zfar * extent)
        self._rgb_buf = np.empty((size, size, 3), np.uint8)
        self._depth_buf = np.empty((size, size), np.float32)

    def render(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """-> rgb (H, W, 3) uint8, depth (H, W) float32 metres, both of the same rendered frame."""
        r = self.renderer
        r.update_scene(data, camera=self.camera)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(self.effects)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(self.effects)
        # One render, one read of both buffers (what `mujoco.Renderer.render` does for one of them).
        if r._gl_context:
            r._gl_context.make_current()
        mujoco.mjr_render(r._rect, r.scene, r._mjr_context)
        mujoco.mjr_readPixels(self._rgb_buf, self._depth_buf, r._rect, r._mjr_context)
        rgb = self._rgb_buf[::-1]  # OpenGL rows run bottom-up
        depth = self._zbuffer_to_metres(self._depth_buf)[::-1]
        if self.flip:
            rgb, depth = rgb[::-1, ::-1], depth[::-1, ::-1]
        return np.ascontiguousarray(rgb), np.ascontiguousarray(depth)

    def _zbuffer_to_metres(self, z: np.ndarray) -> np.ndarray:
        # The reverse-Z inversion `mujoco.Renderer` applies in its own depth mode.
        c = -(self.far + self.near) / (self.far - self.near)
        d = -(np.float32(2) * self.far * self.near) / (self.far - self.near)
        c, d = np.float32(-0.5) * c - np.float32(0.5), np.float32(-0.5) * d
        return (d / (z.astype(np.float64) + c)).astype(np.float32)

    def close(self) -> None:
        self.renderer.close()


class TaskEnv:
    """A goal-observable Meta-World v3 task with fresh layouts per seed, its expert and camera."""

    def __init__(self, task: str, camera: str = "workspace", size: int = 128):
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
        from metaworld.policies import ENV_POLICY_MAP

        (self.task,) = resolve_tasks([task])
        self.env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[self.task + "-goal-observable"](seed=0)
        # Unfrozen, seeded layouts: each reset draws a new object/goal layout from env.np_random.
        self.env._freeze_rand_vec = False
        self.env.seeded_rand_vec = True
        self.expert = ENV_POLICY_MAP[self.task]()
        self.camera = RGBDCamera(self.env.model, camera, size)

    def reset(self, layout_seed: int) -> np.ndarray:
        """New layout drawn from `layout_seed` -> 39-dim state."""
        self.env.seed(int(layout_seed))  # env.reset(seed=...) would not make layouts repeatable
        state, _ = self.env.reset()
        # The goal site is only moved inside step(); without this, frame 0 shows the previous goal.
        for site in self.env._target_site_config:
            self.env._set_pos_site(*site)
        return state

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        state, _, _, _, info = self.env.step(action)
        return state, bool(info["success"])

    def expert_action(self, state: np.ndarray) -> np.ndarray:
        """The scripted expert's action clipped to the action space [-1, 1]: the experts' gains
        produce values up to ~10, which the env clips anyway, so this is what actually executes."""
        return np.clip(np.asarray(self.expert.get_action(state), dtype=np.float32), -1.0, 1.0)

    def render(self) -> tuple[np.ndarray, np.ndarray]:
        return self.camera.render(self.env.data)

    def close(self) -> None:
        self.camera.close()
        self.env.close()
