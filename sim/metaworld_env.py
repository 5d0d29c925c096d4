"""MetaWorld MT1 tasks as a gymnasium environment that gives SpatialVLA what it consumes.

Observation (a dict, one environment step = one control step at 80 Hz):

- ``image``: (H, W, 3) uint8 upright RGB of the first camera (``corner4`` by default). The MetaWorld corner
  cameras render upside-down; their image is rotated by 180 degrees (K is unchanged by a rotation about
  the principal point). The hand cameras (``gripperPOV`` looking down between the fingers,
  ``behindGripper`` 0.5 m behind the hand) are mounted upright and move with the hand.
- ``depth_m``: (H, W) float32 metric z-depth (distance along the optical axis) in metres; background
  (no geometry within ``max_depth_m``) is 0 = invalid, the convention of ``ego3d.backproject_patches``.
- ``intrinsic``: (3, 3) float32 K of *that* image (after the optional crop and resize), square pixels,
  continuous pixel convention (pixel (0, 0) covers [0, 1) x [0, 1)).
- ``cameras``: {camera name: {"image", "depth_m", "intrinsic", "extrinsic"}} for every camera, in the order
  given (one entry with a single camera; its arrays are the ones above). ``extrinsic`` is the (4, 4)
  float32 ``T_world_from_cam`` of that frame, camera axes OpenCV (x right, y down, z forward), metres;
  MetaWorld's world frame is the robot frame. It is read every step: a hand camera moves.
- ``instruction``: the task's instruction (LeRobot's MetaWorld wording).
- ``state``: (4,) float32 robot state ``[hand_x, hand_y, hand_z, gripper_opening]`` (``STATE_NAMES``):
  the hand's position in metres, world frame, and MetaWorld's normalised finger distance (the fingers'
  distance / 0.1 m clipped to [0, 1]; 1 = fully open), i.e. the first four entries of MetaWorld's
  observation. No object or goal positions.
- ``metaworld_obs``: (39,) float32 MetaWorld observation vector (hand xyz, gripper opening, object
  poses, previous step, goal): what the scripted experts read.

Action: our 7-D ``[dx, dy, dz, droll, dpitch, dyaw, gripper]`` (DESIGN.md section 4 convention) mapped to MetaWorld's
4-D ``[dx, dy, dz, grab_effort]`` by :func:`to_metaworld_action` (:mod:`spatialvla.sim.actions`, re-exported here):

- translation in metres per step: MetaWorld moves its mocap target by ``0.01 * a`` metres for an action
  ``a`` in [-1, 1] (values outside saturate inside MetaWorld), so ``a_xyz = d_xyz_m / 0.01``;
- rotation deltas have no MetaWorld counterpart (the Sawyer's orientation is fixed) and are dropped;
  the inverse writes 0;
- gripper in [0, 1] with 1 = open (SpatialVLA / Bridge convention); MetaWorld's effort is +1 close,
  -1 open: ``effort = 1 - 2 * gripper`` and its inverse ``gripper = (1 - effort) / 2``.

:func:`from_metaworld_action` is the exact inverse on MetaWorld's action box and is what
``spatialvla-collect`` stores.

Configurations (object / goal positions): MetaWorld's ``MT1(name, seed)`` samples 50 of them. Training
configurations come from *even* MT1 seeds and held-out configurations from *odd* ones
(:func:`task_configurations`), so an evaluation (``split="heldout"``) never replays a configuration that a
collection (``split="train"``) with any seed used.

Rendering: one OpenGL pass per camera and step reads colour and depth together, with shadows, reflections
and multi-sampling off (~6x faster than MetaWorld's default renderer on a CPU); each camera has its own
renderer (GL context) at its own size. Set ``MUJOCO_GL=egl`` (default here) or ``osmesa``.
"""

from __future__ import annotations

import atexit
import os
import string
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from .actions import ACTION_SCALE_M, from_metaworld_action, to_metaworld_action
from .expert import ExpertPolicy
from .tasks import TASK_INSTRUCTIONS, metaworld_env_name, task_instruction
from .tasks import require_metaworld as _require_metaworld

os.environ.setdefault("MUJOCO_GL", "egl")

__all__ = [
    "TASK_INSTRUCTIONS",
    "MetaWorldEnv",
    "RGBDRenderer",
    "CameraSpec",
    "to_metaworld_action",
    "from_metaworld_action",
    "task_configurations",
    "metaworld_env_name",
    "pinhole_intrinsics",
    "ACTION_SCALE_M",
    "HAND_CAMERAS",
    "STATE_NAMES",
    "make_envs",
    "robot_state",
    "model_camera_names",
    "check_camera_names",
]

CORNER_CAMERAS = ("corner", "corner2", "corner3", "corner4")
#: cameras of the Sawyer model that move with the hand (MuJoCo ``track`` mode on the ``hand`` body)
HAND_CAMERAS = ("gripperPOV", "behindGripper")
#: the entries of the observation's ``state`` (metres, world frame; MetaWorld's normalised finger distance)
STATE_NAMES = ("hand_x", "hand_y", "hand_z", "gripper_opening")


# ---------------------------------------------------------------------------------------- configurations
def _mt1_seed(split: str, seed: int, block: int) -> int:
    if split not in ("train", "heldout"):
        raise ValueError(f"split must be 'train' or 'heldout', got {split!r}")
    return 2 * (int(seed) * 1000 + int(block)) + (1 if split == "heldout" else 0)


@lru_cache(maxsize=64)
def _mt1_tasks(env_name: str, mt1_seed: int) -> tuple:
    metaworld, _ = _require_metaworld()
    return tuple(metaworld.MT1(env_name, seed=mt1_seed).train_tasks)


def task_configurations(task: str, n: int, seed: int = 0, split: str = "train") -> list:
    """``n`` MetaWorld ``Task`` configurations of ``task``.

    Configuration ``i`` is ``MT1(name, seed=s).train_tasks[i % 50]`` with ``s = 2 * (1000 * seed + i // 50)``
    for ``split="train"`` and that plus one for ``split="heldout"``: distinct within a call (up to
    MetaWorld's sampling), and the two splits never share an MT1 seed.
    """
    name = metaworld_env_name(task)
    out = []
    for i in range(int(n)):
        out.append(_mt1_tasks(name, _mt1_seed(split, seed, i // 50))[i % 50])
    return out


# --------------------------------------------------------------------------------------------- rendering
@lru_cache(maxsize=64)
def model_camera_names(task: str) -> tuple[str, ...]:
    """The camera names of ``task``'s MuJoCo model (the Sawyer tasks share ``corner``..``corner4``,
    ``topview`` and the hand cameras ``HAND_CAMERAS``)."""
    _require_metaworld()
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    env = ALL_V3_ENVIRONMENTS[metaworld_env_name(task)]()
    try:
        return tuple(env.model.camera(i).name for i in range(env.model.ncam))
    finally:
        env.close()


def check_camera_names(task: str, names: Sequence[str]) -> None:
    """ValueError naming the unknown cameras and the valid ones, when ``names`` are not all cameras of
    ``task``'s model."""
    valid = model_camera_names(task)
    unknown = [n for n in names if n not in valid]
    if unknown:
        raise ValueError(f"unknown camera(s) {unknown} for {task}; this model has {list(valid)}")


def pinhole_intrinsics(fovy_deg: float, height: int, width: int) -> np.ndarray:
    """(3, 3) float32 K of a MuJoCo camera (vertical field of view, square pixels, centred)."""
    f = (height / 2.0) / np.tan(np.deg2rad(fovy_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]], dtype=np.float32)


@dataclass(frozen=True)
class CameraSpec:
    """What to render: camera name, output size, and an optional crop of the rendered frame.

    ``crop = (top, left, height, width)`` as fractions of the rendered frame (e.g. the workspace region);
    the frame is rendered at ``render_size`` (default: large enough that the crop is ``image_size`` pixels
    without upsampling) and the crop resized to ``image_size``; K follows both.
    """

    name: str = "corner4"
    image_size: int = 224
    crop: tuple[float, float, float, float] | None = None
    render_size: int | None = None
    max_depth_m: float = 10.0

    def render_hw(self) -> tuple[int, int]:
        if self.render_size is not None:
            return int(self.render_size), int(self.render_size)
        if self.crop is None:
            return self.image_size, self.image_size
        h = int(np.ceil(self.image_size / self.crop[2]))
        w = int(np.ceil(self.image_size / self.crop[3]))
        return h, w

    def crop_box_px(self) -> tuple[int, int, int, int] | None:
        """(top, left, height, width) in rendered pixels, or None."""
        if self.crop is None:
            return None
        top, left, h, w = self.crop
        if not (0 <= top < 1 and 0 <= left < 1 and 0 < h <= 1 - top + 1e-9 and 0 < w <= 1 - left + 1e-9):
            raise ValueError(
                f"crop (top, left, height, width) must be fractions inside the frame, got {self.crop}"
            )
        H, W = self.render_hw()
        return int(round(top * H)), int(round(left * W)), int(round(h * H)), int(round(w * W))


class RGBDRenderer:
    """Single-pass RGB + metric depth rendering of one camera of a MuJoCo model, in its own GL context.

    ``render(data) -> (rgb (H, W, 3) uint8, depth_m (H, W) float32)`` in the upright orientation and at the
    spec's output size; ``K`` is the matching (3, 3) float32 intrinsics; ``camera_pose(data)`` the
    frame's ``T_world_from_cam`` (a camera attached to a moving body, e.g. ``gripperPOV``, moves with it).
    Renderers of several cameras (of different sizes) coexist in one process.
    """

    def __init__(self, model, spec: CameraSpec) -> None:
        _, mujoco = _require_metaworld()
        self.mujoco = mujoco
        self.model = model
        self.spec = spec
        self.cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, spec.name)
        if self.cam_id < 0:
            names = [model.camera(i).name for i in range(model.ncam)]
            raise ValueError(f"unknown camera {spec.name!r}; this model has {names}")
        self.render_h, self.render_w = spec.render_hw()
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), self.render_w)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), self.render_h)
        model.vis.quality.offsamples = 0  # no multi-sampling: one cheap pass
        try:
            self.gl = mujoco.GLContext(self.render_w, self.render_h)
            self.gl.make_current()
            self.ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        except Exception as err:  # pragma: no cover - depends on the machine
            raise RuntimeError(
                f"no OpenGL backend for headless MuJoCo rendering (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): "
                "set MUJOCO_GL=egl (needs libEGL) or MUJOCO_GL=osmesa (Debian: apt install libosmesa6) "
                "before anything imports mujoco"
            ) from err
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.ctx)
        self.ctx.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR  # reversed Z: precise far away
        self.scene = mujoco.MjvScene(model, maxgeom=10000)
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self.option = mujoco.MjvOption()
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.camera.fixedcamid = self.cam_id
        self.rect = mujoco.MjrRect(0, 0, self.render_w, self.render_h)
        self._rgb = np.empty((self.render_h, self.render_w, 3), np.uint8)
        self._zbuf = np.empty((self.render_h, self.render_w), np.float32)
        self.rotate_180 = spec.name in CORNER_CAMERAS
        self.K = self._intrinsics()
        atexit.register(self.close)  # free the GL context before the interpreter tears EGL down

    def _intrinsics(self) -> np.ndarray:
        from ..ego3d import crop_intrinsics, scale_intrinsics

        K = pinhole_intrinsics(float(self.model.cam_fovy[self.cam_id]), self.render_h, self.render_w)
        box = self.spec.crop_box_px()
        h, w = self.render_h, self.render_w
        if box is not None:
            top, left, h, w = box
            K = crop_intrinsics(K, top, left)
        size = self.spec.image_size
        return np.asarray(scale_intrinsics(K, (h, w), (size, size)), dtype=np.float32)

    def _metric_depth(self, zbuf: np.ndarray) -> np.ndarray:
        """Reversed-Z buffer values -> metres (the perspective divide MuJoCo's own Renderer undoes)."""
        extent = float(self.model.stat.extent)
        near = np.float32(self.model.vis.map.znear * extent)
        far = np.float32(self.model.vis.map.zfar * extent)
        c = -(far + near) / (far - near)
        d = -(np.float32(2) * far * near) / (far - near)
        c, d = np.float32(-0.5) * c - np.float32(0.5), np.float32(-0.5) * d
        with np.errstate(divide="ignore"):
            depth = (d / (zbuf.astype(np.float64) + c)).astype(np.float32)
        depth[~(depth < self.spec.max_depth_m) | (depth <= 0)] = 0.0
        return depth

    def render(self, data) -> tuple[np.ndarray, np.ndarray]:
        mj = self.mujoco
        self.gl.make_current()
        mj.mjv_updateScene(
            self.model, data, self.option, None, self.camera, mj.mjtCatBit.mjCAT_ALL, self.scene
        )
        mj.mjr_render(self.rect, self.scene, self.ctx)
        mj.mjr_readPixels(self._rgb, self._zbuf, self.rect, self.ctx)
        # OpenGL rows run bottom-up: flip rows (upright for ordinary cameras); corner cameras are mounted
        # upside-down, and the extra 180-degree rotation makes the net flip a horizontal one.
        rgb = self._rgb[:, ::-1] if self.rotate_180 else self._rgb[::-1]
        depth = self._metric_depth(self._zbuf[:, ::-1] if self.rotate_180 else self._zbuf[::-1])
        return self._crop_resize(np.ascontiguousarray(rgb), depth)

    def _crop_resize(self, rgb: np.ndarray, depth_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        box = self.spec.crop_box_px()
        if box is not None:
            top, left, h, w = box
            rgb, depth_m = rgb[top : top + h, left : left + w], depth_m[top : top + h, left : left + w]
        size = self.spec.image_size
        if rgb.shape[:2] == (size, size):
            return rgb, depth_m
        from PIL import Image

        rgb = np.asarray(Image.fromarray(rgb).resize((size, size), Image.BILINEAR))
        depth_m = np.asarray(Image.fromarray(depth_m).resize((size, size), Image.NEAREST))  # no edge mixing
        return rgb, np.ascontiguousarray(depth_m, dtype=np.float32)

    def camera_pose(self, data) -> np.ndarray:
        """(4, 4) float64 ``T_world_from_cam`` of the *returned* image in the OpenCV convention
        (x right, y down, z forward), so ``K @ (R^T (p - t))`` projects a world point ``p``."""
        R_mj = np.asarray(data.cam_xmat[self.cam_id], np.float64).reshape(3, 3)  # x right, y up, z back
        flip = np.diag([-1.0, 1.0, -1.0]) if self.rotate_180 else np.diag([1.0, -1.0, -1.0])
        T = np.eye(4)
        T[:3, :3] = R_mj @ flip
        T[:3, 3] = data.cam_xpos[self.cam_id]
        return T

    def close(self) -> None:
        for name in ("ctx", "gl"):
            obj = getattr(self, name, None)
            if obj is not None and hasattr(obj, "free"):
                try:
                    obj.free()
                except Exception:  # pragma: no cover - interpreter shutdown
                    pass
            setattr(self, name, None)


# ---------------------------------------------------------------------------------------------- environment
def _gym():
    try:
        import gymnasium
    except ImportError as err:  # pragma: no cover
        raise ImportError("the MetaWorld environment needs the [sim] extra: pip install -e '.[sim]'") from err
    return gymnasium


def _camera_specs(
    camera: CameraSpec | str | Sequence[CameraSpec | str], image_size: int
) -> tuple[CameraSpec, ...]:
    """The cameras to render, in order: specs as given, names at ``image_size``; names must be distinct."""
    items = [camera] if isinstance(camera, (CameraSpec, str)) else list(camera)
    if not items:
        raise ValueError("camera: give a CameraSpec, a camera name, or a non-empty sequence of them")
    specs = []
    for item in items:
        if isinstance(item, CameraSpec):
            specs.append(item)
        elif isinstance(item, str):
            specs.append(CameraSpec(name=item, image_size=image_size))
        else:
            raise TypeError(
                f"camera: each camera is a CameraSpec or a camera name, got {type(item).__name__}"
            )
    names = [s.name for s in specs]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ValueError(f"camera: each camera may appear once, {repeated} repeat in {names}")
    return tuple(specs)


def _camera_space(gym, spec: CameraSpec):
    size = spec.image_size
    return gym.spaces.Dict(
        {
            "image": gym.spaces.Box(0, 255, (size, size, 3), np.uint8),
            "depth_m": gym.spaces.Box(0.0, np.inf, (size, size), np.float32),
            "intrinsic": gym.spaces.Box(-np.inf, np.inf, (3, 3), np.float32),
            "extrinsic": gym.spaces.Box(-np.inf, np.inf, (4, 4), np.float32),
        }
    )


def robot_state(metaworld_obs: np.ndarray) -> np.ndarray:
    """(4,) float32 ``[hand_x, hand_y, hand_z, gripper_opening]`` from MetaWorld's (39,) observation (its
    first four entries: the hand's position in metres, world frame, and the normalised finger distance)."""
    obs = np.asarray(metaworld_obs)
    if obs.ndim != 1 or obs.shape[0] < len(STATE_NAMES):
        raise ValueError(f"expected MetaWorld's (39,) observation vector, got shape {obs.shape}")
    return obs[: len(STATE_NAMES)].astype(np.float32)


def _camera_observation(renderer: RGBDRenderer, data) -> dict[str, np.ndarray]:
    """One camera's frame: image, depth_m, intrinsic (3, 3) and extrinsic (4, 4) ``T_world_from_cam``."""
    rgb, depth_m = renderer.render(data)
    return {
        "image": rgb,
        "depth_m": depth_m,
        "intrinsic": renderer.K.copy(),
        "extrinsic": renderer.camera_pose(data).astype(np.float32),
    }


class MetaWorldEnv(_gym().Env):
    """One MetaWorld MT1 task with RGB-D observations from one or several cameras and our 7-D actions.

    Args:
        task: short name (``reach``, ``push``, ...; see ``metaworld.env_dict``) or MetaWorld's ``*-v3``.
        seed: configuration seed; with ``split`` it selects the configurations (see
            :func:`task_configurations`): ``split="heldout"`` is for evaluation and never meets the
            configurations a ``split="train"`` collection used.
        split: ``train`` or ``heldout``.
        camera: a :class:`CameraSpec` or a camera name (then ``image_size`` applies), or a sequence of them
            (distinct names): every camera fills ``observation["cameras"][name]``, the first also the
            single-camera keys ``image`` / ``depth_m`` / ``intrinsic``.
        max_episode_steps: truncation (MetaWorld's own is 500; its experts succeed in 48-96 steps).
        terminate_on_success: end the episode at the first ``info["success"]``.
        renderer: renderer(s) to draw with instead of new ones, one per camera in ``camera``'s order and
            with the same specs (envs of one task share the model structure, so one renderer per camera
            can draw them all: :func:`make_envs`).
        action_scale_m: metres the hand moves per unit MetaWorld action, i.e. the largest step (MetaWorld's
            0.01). Another value is another robot: e.g. 0.015 moves up to 1.5 cm per step, and the scripted
            expert's actions (P-controllers clipped to the box) change their distribution, not only their unit.

    ``reset(options={"config_index": i})`` starts configuration ``i`` (default: the next one, cycling).
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(
        self,
        task: str,
        seed: int = 0,
        split: str = "train",
        camera: CameraSpec | str | Sequence[CameraSpec | str] = "corner4",
        image_size: int = 224,
        max_episode_steps: int = 200,
        terminate_on_success: bool = True,
        num_configurations: int = 50,
        renderer: RGBDRenderer | Sequence[RGBDRenderer] | None = None,
        action_scale_m: float = ACTION_SCALE_M,
    ) -> None:
        gym = _gym()
        if not (np.isfinite(action_scale_m) and action_scale_m > 0):
            raise ValueError(f"action_scale_m must be a positive number of metres, got {action_scale_m!r}")
        self.action_scale_m = float(action_scale_m)
        self.env_name = metaworld_env_name(task)
        self.task = self.env_name[: -len("-v3")]
        self.instruction = task_instruction(self.task)
        self.seed_value, self.split = int(seed), split
        self.configurations = task_configurations(self.task, num_configurations, seed, split)
        self.camera_specs = _camera_specs(camera, image_size)
        self.camera_names = [spec.name for spec in self.camera_specs]
        _require_metaworld()
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        self._env = ALL_V3_ENVIRONMENTS[self.env_name]()
        self._env.max_path_length = max(int(max_episode_steps), 1)
        self._env.action_scale = self.action_scale_m
        self._env.set_task(self.configurations[0])
        self.renderers = self._renderers(renderer)
        self._owns_renderer = renderer is None
        self.max_episode_steps = int(max_episode_steps)
        self.terminate_on_success = bool(terminate_on_success)
        first = self.camera_specs[0]
        size = first.image_size
        self.observation_space = gym.spaces.Dict(
            {
                "image": gym.spaces.Box(0, 255, (size, size, 3), np.uint8),
                "depth_m": gym.spaces.Box(0.0, np.inf, (size, size), np.float32),
                "intrinsic": gym.spaces.Box(-np.inf, np.inf, (3, 3), np.float32),
                "cameras": gym.spaces.Dict({s.name: _camera_space(gym, s) for s in self.camera_specs}),
                "state": gym.spaces.Box(-np.inf, np.inf, (len(STATE_NAMES),), np.float32),
                "metaworld_obs": gym.spaces.Box(-np.inf, np.inf, (39,), np.float32),
                "instruction": gym.spaces.Text(max_length=256, charset=string.printable),
            }
        )
        # our 7-D action: metres per step, radians per step (ignored), gripper in [0, 1] (1 = open)
        high = np.array([self.action_scale_m] * 3 + [np.pi] * 3 + [1.0], np.float32)
        low = np.array([-self.action_scale_m] * 3 + [-np.pi] * 3 + [0.0], np.float32)
        self.action_space = gym.spaces.Box(low, high, dtype=np.float32)
        self._next_config = 0
        self.config_index = 0
        self.steps = 0
        self._raw_obs: np.ndarray | None = None

    def _renderers(self, given: RGBDRenderer | Sequence[RGBDRenderer] | None) -> list[RGBDRenderer]:
        """New renderers for ``camera_specs``, or the given ones after checking they draw those cameras."""
        if given is None:
            return [RGBDRenderer(self._env.model, spec) for spec in self.camera_specs]
        renderers = [given] if isinstance(given, RGBDRenderer) else list(given)
        specs = tuple(r.spec for r in renderers)
        if specs != self.camera_specs:
            raise ValueError(
                f"renderer: the given renderers draw {list(specs)}, but camera asks for "
                f"{list(self.camera_specs)}; pass one renderer per camera, in order"
            )
        return renderers

    @property
    def renderer(self) -> RGBDRenderer:
        """The first camera's renderer (the single-camera keys of the observation)."""
        return self.renderers[0]

    @property
    def unwrapped_metaworld(self):
        """The MetaWorld ``SawyerXYZEnv`` (for experts and geometry)."""
        return self._env

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float32 K of the first camera."""
        return self.renderer.K.copy()

    def _observation(self, raw_obs: np.ndarray) -> dict[str, Any]:
        data = self._env.data
        cameras = {r.spec.name: _camera_observation(r, data) for r in self.renderers}
        first = cameras[self.camera_names[0]]
        return {
            "image": first["image"],
            "depth_m": first["depth_m"],
            "intrinsic": first["intrinsic"].copy(),
            "cameras": cameras,
            "state": robot_state(raw_obs),
            "metaworld_obs": np.asarray(raw_obs, np.float32),
            "instruction": self.instruction,
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        index = (options or {}).get("config_index")
        if index is None:
            index = self._next_config
        index = int(index)
        if not 0 <= index < len(self.configurations):
            raise ValueError(
                f"config_index {index} out of range: this env holds {len(self.configurations)} configurations "
                "(num_configurations)"
            )
        self._next_config = (index + 1) % len(self.configurations)
        self.config_index = index
        self._env.set_task(self.configurations[index])
        raw, info = self._env.reset()
        self._raw_obs, self.steps = raw, 0
        info = dict(info, config_index=index)
        return self._observation(raw), info

    def step(self, action_7d: np.ndarray):
        if self._raw_obs is None:
            raise RuntimeError("call reset() before step()")
        raw, reward, _, truncated, info = self._env.step(to_metaworld_action(action_7d, self.action_scale_m))
        self._raw_obs = raw
        self.steps += 1
        success = bool(info.get("success", 0.0) > 0)
        terminated = success and self.terminate_on_success
        truncated = bool(truncated) or self.steps >= self.max_episode_steps
        info = dict(info, success=success, config_index=self.config_index)
        return self._observation(raw), float(reward), terminated, truncated and not terminated, info

    def expert_action(self) -> np.ndarray:
        """The scripted expert's action for the current state, as our 7-D action (clipped to the box)."""
        if not hasattr(self, "_expert"):
            self._expert = ExpertPolicy(self.task, action_scale_m=self.action_scale_m)
        return self._expert.select_action({"metaworld_obs": self._raw_obs})  # the full-precision vector

    def render(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB of the first camera."""
        rgb, _ = self.renderer.render(self._env.data)
        return rgb

    def close(self) -> None:
        if self._owns_renderer:
            for r in self.renderers:
                r.close()
        self._env.close()


def make_envs(
    task: str,
    n: int,
    seed: int,
    split: str,
    camera: CameraSpec | str | Sequence[CameraSpec | str],
    max_episode_steps: int,
    num_configurations: int,
    action_scale_m: float = ACTION_SCALE_M,
    terminate_on_success: bool = True,
) -> Sequence[MetaWorldEnv]:
    """``n`` independent environments of one task sharing one renderer per camera (lockstep batched
    evaluation); ``camera`` as for :class:`MetaWorldEnv`."""
    options = {
        "max_episode_steps": max_episode_steps,
        "num_configurations": num_configurations,
        "action_scale_m": action_scale_m,
        "terminate_on_success": terminate_on_success,
    }
    first = MetaWorldEnv(task, seed, split, camera, **options)
    specs, renderers = first.camera_specs, first.renderers
    rest = [MetaWorldEnv(task, seed, split, specs, renderer=renderers, **options) for _ in range(n - 1)]
    return [first, *rest]
