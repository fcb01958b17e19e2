"""Camera frames of the simulation, free of any ROS API: off-screen MuJoCo rendering of the
OGBench scene and JPEG/PNG encoding with Pillow.

The camera only reads the simulation state (``mujoco.Renderer.update_scene`` copies it into a
scene; nothing is written back), so a rollout with the camera on has exactly the observations,
rewards and states of one without it (``tests/test_camera.py`` checks this).

Frames follow SIM time, not wall time: one at every reset and one every
``round(1 / (fps * dt))`` steps of an episode (at least every step), so the frame rate of a
recorded video is ``1 / (interval * dt)`` whatever the speed of the machine; and one of the
last state of every episode (off that schedule at most once per episode), so a video always
shows how its episode ended.

Render quality: the shadow map is sized to the frame (4x its larger side, 512..4096 texels;
OGBench's model asks for 4096 whatever the frame) and multisampling is off. At the default
160x120 that makes a frame about 3x cheaper in software GL (Mesa llvmpipe, the usual headless
case) and looks the same; these are visual settings of the model, which physics never reads.

Off-screen rendering needs a working OpenGL platform (``MUJOCO_GL``: ``egl``, the default set
here as by ``laser_train.evaluate``, or ``osmesa``); :func:`probe_gl` checks that at start-up and
raises :class:`RenderError` with one line saying what to install.
"""

from __future__ import annotations

import io
import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

os.environ.setdefault('MUJOCO_GL', 'egl')  # as laser_train.evaluate: headless, never a window

# camera_format -> (Pillow format name, CompressedImage.format)
FORMATS = {'jpeg': ('JPEG', 'jpeg'), 'png': ('PNG', 'png')}


class RenderError(RuntimeError):
    """Off-screen rendering does not work here (one line: MUJOCO_GL and what to install)."""


def render_hint(exc: BaseException) -> str:
    """The one-line explanation of a failed off-screen render: MUJOCO_GL, what to install,
    then the cause."""
    why = ' '.join(f'{type(exc).__name__}: {exc}'.split())
    if len(why) > 140:
        why = why[:137] + '...'
    gl = os.environ.get('MUJOCO_GL', '<unset>')
    return (
        f'camera: off-screen rendering does not work with MUJOCO_GL={gl}: install EGL '
        f'(apt-get install libegl1) and set MUJOCO_GL=egl, or OSMesa (apt-get install '
        f'libosmesa6) and set MUJOCO_GL=osmesa; or run without the camera (cause: {why})'
    )


@dataclass(frozen=True)
class CameraConfig:
    """What to render: size in pixels, frames per second of SIM time, encoding."""

    width: int = 160
    height: int = 120
    fps: float = 10.0
    format: str = 'jpeg'
    quality: int = 85  # JPEG quality, 1..100 (Pillow); ignored for PNG

    def __post_init__(self) -> None:
        if not (1 <= int(self.width) <= 4096 and 1 <= int(self.height) <= 4096):
            raise ValueError(
                f'camera size {self.width}x{self.height}: width and height must be in 1..4096'
            )
        if not (math.isfinite(float(self.fps)) and float(self.fps) > 0):
            raise ValueError(f'camera_fps {self.fps!r} must be > 0')
        if self.format not in FORMATS:
            raise ValueError(f'camera_format {self.format!r}: use one of {", ".join(FORMATS)}')
        if not 1 <= int(self.quality) <= 100:
            raise ValueError(f'camera_quality {self.quality!r} must be in 1..100')

    def interval_steps(self, dt: float) -> int:
        """Steps between two frames: ``round(1 / (fps * dt))``, at least 1."""
        return max(1, int(round(1.0 / (float(self.fps) * float(dt)))))


@dataclass
class Frame:
    """One encoded camera frame of the state at ``stamp_ns`` (sim time)."""

    stamp_ns: int
    episode: int
    step: int  # steps into the episode (0: the frame at reset)
    format: str  # CompressedImage.format: 'jpeg' or 'png'
    data: bytes


def encode(rgb: np.ndarray, fmt: str = 'jpeg', quality: int = 85) -> bytes:
    """An ``(H, W, 3)`` uint8 image as JPEG or PNG bytes (Pillow)."""
    from PIL import Image

    pil_fmt = FORMATS[fmt][0]
    buf = io.BytesIO()
    img = Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8), 'RGB')
    if pil_fmt == 'JPEG':
        img.save(buf, 'JPEG', quality=int(quality))
    else:
        img.save(buf, 'PNG', compress_level=1)  # fast; PNG is lossless at any level
    return buf.getvalue()


def probe_gl(width: int, height: int) -> None:
    """Render one frame of a one-geom model at ``width`` x ``height``; RenderError if the GL
    platform (``MUJOCO_GL``) cannot render off-screen here. The simulation's own model is not
    touched."""
    try:
        import mujoco

        xml = (
            f'<mujoco><visual><global offwidth="{int(width)}" offheight="{int(height)}"/>'
            f'</visual><worldbody><light pos="0 0 2"/><geom size="0.1"/></worldbody></mujoco>'
        )
        model = mujoco.MjModel.from_xml_string(xml)
        data = mujoco.MjData(model)
        renderer = mujoco.Renderer(model, height=int(height), width=int(width))
        try:
            renderer.update_scene(data)
            renderer.render()
        finally:
            renderer.close()
    except Exception as e:  # noqa: BLE001  (ImportError, RuntimeError, mujoco.FatalError, GL errors)
        raise RenderError(render_hint(e)) from None


def make_camera_env(env_name: str, cfg: CameraConfig) -> Any:
    """The OGBench single-task env ``env_name`` set up to render ``cfg.width`` x
    ``cfg.height`` RGB frames (as ``laser_train.evaluate.make_eval_env``, plus the render
    arguments OGBench passes through to its MuJoCo env)."""
    import warnings

    try:
        import ogbench  # imports mujoco, which reads MUJOCO_GL
    except RuntimeError as e:
        if 'MUJOCO_GL' in str(e):
            raise RenderError(render_hint(e)) from None
        raise
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        return ogbench.make_env_and_datasets(
            env_name,
            env_only=True,
            render_mode='rgb_array',
            width=int(cfg.width),
            height=int(cfg.height),
        )


class Camera:
    """Renders and encodes frames of ``env`` on the schedule of ``cfg`` (``dt``: control step)."""

    def __init__(self, env: Any, cfg: CameraConfig, dt: float) -> None:
        self.env = env
        self.cfg = cfg
        self.interval = cfg.interval_steps(dt)
        self.fps_effective = 1.0 / (self.interval * float(dt))
        self.frames = 0
        side = 4 * max(int(cfg.width), int(cfg.height))
        self.shadowsize = min(4096, max(512, 1 << (side - 1).bit_length()))

    def due(self, step: int, last: bool = False) -> bool:
        """Whether the state after ``step`` steps of an episode gets a frame (0: the reset;
        ``last``: the episode ended with this step)."""
        return last or step % self.interval == 0

    def render(self) -> np.ndarray:
        """The current state as an ``(height, width, 3)`` uint8 RGB image."""
        try:
            # read when the env (re)creates its GL context: before its first render, and after
            # a recompilation of the model
            q = self.env.unwrapped.model.vis.quality
            q.shadowsize, q.offsamples = self.shadowsize, 0
            return np.asarray(self.env.render())
        except Exception as e:  # noqa: BLE001
            raise RenderError(render_hint(e)) from None

    def capture(self, stamp_ns: int, episode: int, step: int) -> Frame:
        self.frames += 1
        return Frame(
            stamp_ns,
            episode,
            step,
            FORMATS[self.cfg.format][1],
            encode(self.render(), self.cfg.format, self.cfg.quality),
        )
