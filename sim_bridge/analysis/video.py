"""``laser-analyze BAG --video DIR``: one MP4 per episode from the bag's camera frames.

Frames are the bridge's ``/sim/camera/image/compressed`` messages (``laser-rollout --camera``),
in ``header.stamp`` (sim time) order. Each frame belongs to the episode of the state it shows:
the ``/sim/step`` with the same stamp (the frame after that step), else the episode of the next
step (a frame at a reset shows the state before the episode's first step); bags without
``/sim/step`` fall back to the ``[start_stamp_ns, end_stamp_ns]`` of the ``/sim/episode``
summaries. The caption burned in under each frame is taken from ``/sim/step``: episode, step,
success so far and return so far.

Frame rate: that of the recording, from the stamps (the median gap between consecutive frames
of an episode; ``camera_fps`` of the bridge, rounded to whole steps), so a video plays in sim
time. Encoding: H.264 (yuv420p) with the ffmpeg that imageio-ffmpeg ships.

Files: ``DIR/episode_NNN.mp4``. Each is written under a temporary name and then linked into
place, so a half-written video never has the final name, and an existing video is never
overwritten (:class:`VideoError`, before anything is written). The frames of a bag are held
in memory in their compressed form (a few KB each).
"""

from __future__ import annotations

import bisect
import io
import os
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from laser_ros.topics import CAMERA, EPISODE, STEP, TOPIC_TYPES
from sim_bridge.bag.reader import resolve_bag_files

from . import cdr
from .core import _norm_type
from .mcapstream import ChannelInfo, McapStream

DEFAULT_FPS = 10.0  # the bridge's camera_fps default: used when no episode has two frames
HINT = "record them with laser-rollout --camera (or sim_bridge_node -p camera:=true)"


class VideoError(ValueError):
    """A video cannot be made (one line): no frames, an existing file, an unreadable frame."""


@dataclass
class VideoFrame:
    """A camera frame and the caption of the state it shows (None: not known from the bag)."""

    stamp_ns: int
    fmt: str
    data: bytes
    episode: int | None = None
    step: int | None = None
    ret: float | None = None
    success: bool | None = None


@dataclass
class BagFrames:
    """What a video needs from a bag: frames, per-step states, episode intervals."""

    frames: list[tuple[int, str, bytes]] = field(default_factory=list)  # stamp, format, data
    # stamp, episode, step, reward, success
    steps: list[tuple[int, int, int, float, bool]] = field(default_factory=list)
    episodes: dict[int, tuple[int, int]] = field(default_factory=dict)  # ep -> (start, end) stamps


def read_bag(bag: str | Path) -> BagFrames:
    """One pass over the bag's files: camera frames, /sim/step states, /sim/episode intervals."""
    out = BagFrames()

    def on_frame(buf, s, e, log):
        stamp, _frame, fmt, data = cdr.decode_compressed_image(buf, s, e)
        out.frames.append((stamp, fmt, data))

    def on_step(buf, s, e, log):
        stamp, statuses = cdr.decode_diagnostic_array(buf, s, e)
        for st in statuses:
            if st[1] == "sim_bridge/step" or len(statuses) == 1:
                v = st[4]
                out.steps.append(
                    (
                        stamp,
                        int(v["episode"]),
                        int(v.get("step", -1)),
                        float(v.get("reward", "nan")),
                        v.get("success", "0") in ("1", "1.0", "true", "True"),
                    )
                )
                return

    def on_episode(buf, s, e, log):
        _stamp, statuses = cdr.decode_diagnostic_array(buf, s, e)
        for st in statuses:
            if st[1] == "sim_bridge/episode" or len(statuses) == 1:
                v = st[4]
                out.episodes[int(v["episode"])] = (int(v["start_stamp_ns"]), int(v["end_stamp_ns"]))

    handlers = {CAMERA: on_frame, STEP: on_step, EPISODE: on_episode}

    def on_channel(ch: ChannelInfo):
        fn = handlers.get(ch.topic)
        if fn is None or (ch.type_name and _norm_type(ch.type_name) != TOPIC_TYPES[ch.topic]):
            return None  # another topic, or one of the wrong type (the analysis warns)
        return fn

    _bag_dir, files, _meta = resolve_bag_files(Path(bag))
    for path in files:
        McapStream(path, on_channel).scan()  # a truncated bag: the frames up to the cut
    return out


def assign(bf: BagFrames) -> dict[int | None, list[VideoFrame]]:
    """The frames of each episode (None: episode unknown), in stamp order, with captions."""
    # cumulative return and success per step, in stamp order
    states = []
    acc: dict[int, tuple[float, bool]] = {}
    for stamp, ep, step, reward, succ in sorted(bf.steps):
        ret, ok = acc.get(ep, (0.0, False))
        acc[ep] = (ret + reward, ok or succ)
        states.append((stamp, ep, step, *acc[ep]))
    stamps = [s[0] for s in states]
    out: dict[int | None, list[VideoFrame]] = {}
    seen: set[int] = set()
    for stamp, fmt, data in sorted(bf.frames, key=lambda f: f[0]):
        if stamp in seen:  # a duplicate (replayed) frame
            continue
        seen.add(stamp)
        vf = VideoFrame(stamp, fmt, data)
        i = bisect.bisect_right(stamps, stamp) - 1  # last step at or before the frame
        j = bisect.bisect_left(stamps, stamp)  # first step at or after it
        if i >= 0 and stamps[i] == stamp:
            prev, vf.episode = states[i], states[i][1]
        elif j < len(states):
            vf.episode = states[j][1]
            prev = states[i] if i >= 0 and states[i][1] == vf.episode else None
            if prev is None:  # the frame at the reset: nothing happened yet
                vf.step, vf.ret, vf.success = max(0, states[j][2] - 1), 0.0, False
        elif i >= 0:
            prev, vf.episode = states[i], states[i][1]
        else:
            prev = None
            vf.episode = next(
                (ep for ep, (a, b) in sorted(bf.episodes.items()) if a <= stamp <= b), None
            )
        if prev is not None:
            vf.step, vf.ret, vf.success = prev[2], prev[3], prev[4]
        out.setdefault(vf.episode, []).append(vf)
    return out


def frame_rate(by_episode: dict[Any, list[VideoFrame]]) -> float:
    """Frames per second of sim time: 1 / the median gap between frames of an episode."""
    gaps = [
        b.stamp_ns - a.stamp_ns
        for frames in by_episode.values()
        for a, b in zip(frames, frames[1:])
        if b.stamp_ns > a.stamp_ns
    ]
    if not gaps:
        return DEFAULT_FPS
    return round(1e9 / statistics.median(gaps), 6)


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)  # scalable (Pillow >= 10.1 with FreeType)
    except (TypeError, OSError, AttributeError):
        return ImageFont.load_default()


def _caption_lines(vf: VideoFrame) -> list[str]:
    ep = "?" if vf.episode is None else str(vf.episode)
    step = "-" if vf.step is None else str(vf.step)
    succ = "-" if vf.success is None else ("yes" if vf.success else "no")
    ret = "-" if vf.ret is None else f"{vf.ret:.2f}"
    return [f"episode {ep}  step {step}", f"success {succ}  return {ret}"]


class Captioner:
    """Frame image + a caption strip under it, at one output size (even, for yuv420p)."""

    def __init__(self, width: int, height: int) -> None:
        from PIL import Image, ImageDraw

        self.w, self.h = width, height
        probe = ImageDraw.Draw(Image.new("RGB", (8, 8)))
        size = max(8, min(24, width // 14))
        widest = "success yes  return -1000.00"
        while size > 6 and probe.textlength(widest, font=_font(size)) > width - 4:
            size -= 1
        self.font = _font(size)
        self.line = size + 3
        self.strip = 2 * self.line + 4
        self.out_w = width + (width % 2)
        self.out_h = height + self.strip
        self.out_h += self.out_h % 2

    def __call__(self, vf: VideoFrame) -> bytes:
        from PIL import Image, ImageDraw

        try:
            img = Image.open(io.BytesIO(vf.data))
            img.load()
        except Exception as e:  # noqa: BLE001  (Pillow raises several kinds)
            raise VideoError(
                f"camera frame at stamp {vf.stamp_ns} ns is not a readable "
                f"{vf.fmt or 'image'} ({type(e).__name__}: {e})"
            ) from None
        img = img.convert("RGB")
        if img.size != (self.w, self.h):
            img = img.resize((self.w, self.h))
        canvas = Image.new("RGB", (self.out_w, self.out_h), (0, 0, 0))
        canvas.paste(img, (0, 0))
        d = ImageDraw.Draw(canvas)
        for k, text in enumerate(_caption_lines(vf)):
            d.text((3, self.h + 2 + k * self.line), text, fill=(255, 255, 255), font=self.font)
        return canvas.tobytes()


def _first_size(frames: list[VideoFrame]) -> tuple[int, int]:
    from PIL import Image

    for vf in frames:
        try:
            return Image.open(io.BytesIO(vf.data)).size
        except Exception:  # noqa: BLE001,S112  (the Captioner reports the bad frame)
            continue
    raise VideoError(f"none of the {len(frames)} camera frames is a readable image")


def video_name(episode: int | None) -> str:
    return "episode_unknown.mp4" if episode is None else f"episode_{episode:03d}.mp4"


def write_mp4(path: Path, frames: list[VideoFrame], fps: float) -> dict[str, Any]:
    """Encode ``frames`` (captioned) into ``path``: a temporary file, then linked into place;
    VideoError if ``path`` exists (never overwritten)."""
    import imageio_ffmpeg

    w, h = _first_size(frames)
    cap = Captioner(w, h)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.partial.mp4")
    try:
        gen = imageio_ffmpeg.write_frames(
            str(tmp),
            (cap.out_w, cap.out_h),
            fps=fps,
            codec="libx264",
            pix_fmt_out="yuv420p",
            macro_block_size=2,
            quality=8,
            ffmpeg_log_level="error",
            output_params=["-movflags", "+faststart"],
        )
        gen.send(None)
        try:
            for vf in frames:
                gen.send(cap(vf))
        finally:
            gen.close()
        try:
            os.link(tmp, path)  # atomic, and fails rather than replace an existing file
        except FileExistsError:
            raise VideoError(
                f"{path} already exists; not overwriting it (choose another "
                f"--video directory or remove it)"
            ) from None
    finally:
        tmp.unlink(missing_ok=True)
    return {
        "path": str(path),
        "frames": len(frames),
        "fps": fps,
        "width": cap.out_w,
        "height": cap.out_h,
    }


@dataclass
class VideoPlan:
    """The videos of one bag: read and checked, nothing written yet."""

    bag: str
    out_dir: Path
    by_episode: dict[int | None, list[VideoFrame]]
    fps: float

    def paths(self) -> dict[int | None, Path]:
        return {ep: self.out_dir / video_name(ep) for ep in self.by_episode}

    def write(self) -> list[dict[str, Any]]:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        out = []
        for ep in sorted(self.by_episode, key=lambda e: (e is None, e or 0)):
            rec = write_mp4(self.paths()[ep], self.by_episode[ep], self.fps)
            out.append({"episode": ep, **rec})
        return out


def no_frames(bag: str | Path) -> VideoError:
    return VideoError(f"{bag}: the bag has no camera frames ({CAMERA}); {HINT}")


def plan_videos(bag: str | Path, out_dir: str | Path) -> VideoPlan:
    """Read ``bag``'s frames and check the targets; VideoError (one line) when the bag has no
    camera frames or a video already exists."""
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        raise VideoError(
            "--video needs imageio-ffmpeg (a dependency of this package): "
            "pip install imageio-ffmpeg"
        ) from None
    bf = read_bag(bag)
    if not bf.frames:
        raise no_frames(bag)
    by_ep = assign(bf)
    plan = VideoPlan(str(bag), Path(out_dir), by_ep, frame_rate(by_ep))
    for p in plan.paths().values():
        if p.exists():
            raise VideoError(
                f"{p} already exists; not overwriting it (choose another --video "
                f"directory or remove it)"
            )
    return plan


def write_videos(bag: str | Path, out_dir: str | Path) -> list[dict[str, Any]]:
    """One MP4 per episode of ``bag`` in ``out_dir``; their paths, frame counts, fps, sizes."""
    return plan_videos(bag, out_dir).write()
