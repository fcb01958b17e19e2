"""Camera frames: rendering leaves the rollout unchanged, frames decode, a broken
off-screen GL is one clear line at start-up, and laser-analyze --video makes one readable MP4
per episode (or says in one line why not)."""

from __future__ import annotations

import io
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from sim_bridge.bridge.camera import CameraConfig, RenderError
from sim_bridge.bridge.simulation import Simulation

pytestmark = [pytest.mark.sim]

ENV = "cube-single-play-singletask-task2-v0"
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CAM = CameraConfig(width=64, height=48, fps=10.0)  # every 2 steps of dt 0.05 s


def _state(sim: Simulation) -> np.ndarray:
    d = sim.env.unwrapped._data
    return np.concatenate([d.qpos, d.qvel, d.act, [d.time]])


def _run(sim: Simulation, actions: np.ndarray, reset_at: tuple[int, ...] = (0, 17)):
    """Observations, rewards, MuJoCo states and frames of a fixed action sequence (a reset
    at each index of ``reset_at``)."""
    obs, rewards, states, frames = [], [], [], []
    for i, a in enumerate(actions):
        if i in reset_at:
            obs.append(sim.reset().copy())
            states.append(_state(sim))
            frames.append(sim.take_frame())
        rec = sim.step(a, obs_stamp_ns=sim.stamp_ns, chunk_index=0)
        obs.append(sim.obs.copy())
        rewards.append(rec.reward)
        states.append(_state(sim))
        frames.append(sim.take_frame())
    return obs, rewards, states, frames


@pytest.fixture(scope="module")
def both():
    actions = np.random.default_rng(0).uniform(-1, 1, size=(30, 5))
    plain = _run(Simulation(ENV, seed=7), actions)
    camera_sim = Simulation(ENV, seed=7, camera=CAM)
    return plain, _run(camera_sim, actions), camera_sim


# slow: more camera rollouts; the PNG frames test stays
@pytest.mark.slow
def test_rendering_does_not_change_the_rollout(both):
    (o0, r0, s0, f0), (o1, r1, s1, f1), _ = both
    assert all(f is None for f in f0)
    assert len(o0) == len(o1) == 32
    for a, b in zip(o0, o1):
        np.testing.assert_array_equal(a, b)
    assert r0 == r1
    for a, b in zip(s0, s1):
        np.testing.assert_array_equal(a, b)


def test_frames_follow_sim_time_and_decode_to_the_requested_size(both):
    _, (_, _, _, frames), sim = both
    assert sim.camera.interval == 2 and sim.camera.fps_effective == pytest.approx(10.0)
    got = [f for f in frames if f is not None]
    # episode 0: reset + steps 2, 4, .., 16; episode 1: reset + steps 2, 4, .., 12
    assert [(f.episode, f.step) for f in got] == (
        [(0, s) for s in range(0, 17, 2)] + [(1, s) for s in range(0, 14, 2)]
    )
    stamps = [f.stamp_ns for f in got]
    assert stamps == sorted(set(stamps))
    assert stamps[1] - stamps[0] == 2 * round(sim.dt * 1e9)
    colours = set()
    for f in got:
        assert f.format == "jpeg"
        img = Image.open(io.BytesIO(f.data))
        assert img.format == "JPEG" and img.size == (64, 48)
        px = np.asarray(img.convert("RGB"))
        assert px.reshape(-1, 3).std(axis=0).max() > 5  # not one flat colour
        colours.add(px.tobytes())
    assert len(colours) > 1  # the arm moves


# slow: more camera rollouts; the PNG frames test stays
@pytest.mark.slow
def test_last_state_of_an_episode_gets_a_frame():
    sim = Simulation(ENV, seed=0, episodes=1, camera=CameraConfig(width=32, height=24, fps=0.6))
    assert sim.camera.interval == 33
    sim.reset()
    frames = [sim.take_frame()]
    while not sim.needs_reset:
        sim.step(np.zeros(5), obs_stamp_ns=0, chunk_index=0)
        frames.append(sim.take_frame())
    got = [(f.step, f.stamp_ns) for f in frames if f is not None]
    assert [s for s, _ in got] == [0, 33, 66, 99, 132, 165, 198, 200]  # 200: the last state
    assert got[-1][1] == sim.summaries[0].end_stamp_ns


def test_png_frames():
    sim = Simulation(ENV, seed=1, camera=CameraConfig(width=40, height=30, format="png"))
    sim.reset()
    f = sim.take_frame()
    img = Image.open(io.BytesIO(f.data))
    assert f.format == "png" and img.format == "PNG" and img.size == (40, 30)


@pytest.mark.parametrize(
    "kw, needle",
    [
        ({"width": 0}, "width and height"),
        ({"fps": 0.0}, "camera_fps"),
        ({"format": "gif"}, "jpeg, png"),
        ({"quality": 101}, "camera_quality"),
    ],
)
def test_bad_camera_config_is_one_line(kw, needle):
    with pytest.raises(ValueError, match=needle) as e:
        CameraConfig(**kw)
    assert "\n" not in str(e.value)


def test_interval_rounds_to_whole_steps():
    assert CameraConfig(fps=10).interval_steps(0.05) == 2
    assert CameraConfig(fps=30).interval_steps(0.05) == 1  # at most one frame per step
    assert CameraConfig(fps=3).interval_steps(0.05) == 7


def test_render_failure_is_one_line_and_only_with_the_camera(monkeypatch):
    import mujoco

    def broken(*a, **k):
        raise mujoco.FatalError("gladLoadGL error")

    monkeypatch.setattr(mujoco, "Renderer", broken)
    with pytest.raises(RenderError) as e:
        Simulation(ENV, seed=0, camera=CAM)
    text = str(e.value)
    assert "\n" not in text and "MUJOCO_GL=" in text
    assert "libegl1" in text and "libosmesa6" in text and "gladLoadGL" in text
    Simulation(ENV, seed=0).reset()  # no camera: rendering is never touched


def _bridge(env: dict, *params: str) -> subprocess.CompletedProcess:
    from sim_bridge.tools.rollout import loopback_env, private_domain_id

    e = loopback_env(private_domain_id(os.getpid() + 31), base=dict(os.environ, **env))
    e["LASER_ROS_BACKEND"] = os.environ.get("LASER_ROS_BACKEND_UNDER_TEST", "auto")
    cmd = [
        sys.executable,
        "-m",
        "sim_bridge.bridge.bridge_node",
        "--ros-args",
        "-p",
        "wait_timeout_s:=1.0",
        *[x for p in params for x in ("-p", p)],
    ]
    return subprocess.run(cmd, env=e, cwd=REPO, capture_output=True, text=True, timeout=120)


def _errors(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.strip() and not ln.startswith("[INFO]")]


# slow: more camera rollouts; the PNG frames test stays
@pytest.mark.slow
def test_bridge_with_broken_gl_fails_at_start_up_in_one_line():
    # an invalid MUJOCO_GL fails in every installation (mujoco checks the value at import)
    r = _bridge({"MUJOCO_GL": "bogus"}, "camera:=true")
    assert r.returncode == 2, r.stdout + r.stderr
    lines = _errors(r.stderr)
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("error: camera:") and "MUJOCO_GL=bogus" in lines[0]
    assert "MUJOCO_GL=egl" in lines[0] and "READY" not in r.stdout


def test_bridge_with_a_bad_camera_parameter_fails_in_one_line():
    r = _bridge({}, "camera:=true", "camera_format:=gif")
    assert r.returncode == 2, r.stdout + r.stderr
    lines = _errors(r.stderr)
    assert len(lines) == 1 and "camera_format 'gif'" in lines[0], r.stderr


# ------------------------------------------------------------------------- laser-analyze --video
EPISODES = [{"length": 9, "success_at": 7}, {"length": 6}, {"length": 5, "timeout_steps": 2}]


@pytest.fixture(scope="module")
def camera_bag(tmp_path_factory):
    from support.synth_bags import write_rollout_bag

    d = tmp_path_factory.mktemp("camera_bag")
    truth = write_rollout_bag(
        d / "bag", EPISODES, h=3, diag_every=4, camera={"width": 48, "height": 36, "every": 2}
    )
    return truth


def _analyze(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "sim_bridge.analysis.cli", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )


def _read_mp4(path) -> tuple[dict, list[np.ndarray]]:
    import imageio_ffmpeg

    gen = imageio_ffmpeg.read_frames(str(path))
    meta = next(gen)
    w, h = meta["size"]
    return meta, [np.frombuffer(b, np.uint8).reshape(h, w, 3) for b in gen]


def test_video_per_episode_is_readable(camera_bag, tmp_path):
    out = tmp_path / "videos"
    r = _analyze(camera_bag["bag"], "--video", str(out), "-q")
    assert r.returncode == 0, r.stderr
    files = sorted(p.name for p in out.iterdir())
    assert files == ["episode_000.mp4", "episode_001.mp4", "episode_002.mp4"]  # no temporaries
    assert "videos: " in r.stdout and "at 10 fps" in r.stdout
    for ep in range(3):
        want = [f for f in camera_bag["frames"] if f["episode"] == ep]
        meta, frames = _read_mp4(out / f"episode_{ep:03d}.mp4")
        assert len(frames) == len(want)
        assert meta["fps"] == pytest.approx(camera_bag["camera_fps"])
        # the frame, with the caption strip under it (even sizes for yuv420p)
        assert meta["size"][0] == 48 and meta["size"][1] > 36
        strip = frames[0][36:]
        assert strip.max() > 128  # white caption text on black


def test_captions_follow_the_steps(camera_bag):
    from sim_bridge.analysis.video import assign, frame_rate, read_bag

    by_ep = assign(read_bag(camera_bag["bag"]))
    got = [vf for ep in sorted(by_ep) for vf in by_ep[ep]]
    truth = camera_bag["frames"]
    assert [(v.stamp_ns, v.episode, v.step, v.success) for v in got] == [
        (f["stamp_ns"], f["episode"], f["step"], f["success"]) for f in truth
    ]
    assert all(math.isclose(v.ret, f["return"], abs_tol=1e-9) for v, f in zip(got, truth))
    assert any(v.success for v in got)  # episode 0 ends with success: its last frame shows it
    assert frame_rate(by_ep) == pytest.approx(10.0)


def test_analysis_counts_frames_and_a_camera_less_bag_misses_nothing(camera_bag, tmp_path):
    from sim_bridge.analysis import analyze_bag
    from support.synth_bags import write_rollout_bag

    rep, _ = analyze_bag(camera_bag["bag"])
    assert rep["camera"]["frames"] == len(camera_bag["frames"]) and rep["topics_missing"] == []
    plain = write_rollout_bag(tmp_path / "plain", EPISODES[:1], h=3, diag_every=4)
    rep, _ = analyze_bag(plain["bag"])
    assert rep["camera"]["frames"] == 0 and rep["topics_missing"] == []
    assert "/sim/camera/image/compressed" not in rep["messages_by_topic"]  # no channel at all


def test_no_frames_is_one_line_and_exit_2(tmp_path):
    from support.synth_bags import write_rollout_bag

    plain = write_rollout_bag(tmp_path / "plain", EPISODES[:1], h=3, diag_every=4)
    r = _analyze(plain["bag"], "--video", str(tmp_path / "v"), "-q")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert (
        len(lines) == 1 and "no camera frames" in lines[0] and "laser-rollout --camera" in lines[0]
    )
    assert not (tmp_path / "v").exists() and r.stdout == ""


def test_existing_video_is_never_overwritten(camera_bag, tmp_path):
    out = tmp_path / "v"
    out.mkdir()
    (out / "episode_001.mp4").write_bytes(b"mine")
    r = _analyze(camera_bag["bag"], "--video", str(out), "-q")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "episode_001.mp4 already exists" in lines[0]
    assert (out / "episode_001.mp4").read_bytes() == b"mine"
    assert sorted(p.name for p in out.iterdir()) == ["episode_001.mp4"]  # nothing else written


@pytest.mark.slow
# slow: more multi-process rollouts with kills; the policy-node kill and restart stays
@pytest.mark.slow
def test_closed_loop_rollout_with_camera_makes_videos(tmp_path):
    """laser-rollout --camera (real bridge, policy node, recorder), then laser-analyze --video."""
    from support.nodes import write_policy

    from sim_bridge.tools.rollout import private_domain_id

    pol = write_policy(tmp_path / "policy")
    bag = tmp_path / "bag"
    env = dict(os.environ, LASER_ROS_BACKEND=os.environ["LASER_ROS_BACKEND_UNDER_TEST"])
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "sim_bridge.tools.rollout",
            "--checkpoint",
            str(pol),
            "--episodes",
            "1",
            "--out",
            str(bag),
            "--timeout",
            "300",
            "--camera",
            "--camera-width",
            "64",
            "--camera-height",
            "48",
            "--camera-fps",
            "2",
            "--domain-id",
            str(private_domain_id(os.getpid() + 41)),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
        timeout=360,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "21 camera frames" in r.stdout  # 200 steps, one frame every 10, plus the reset
    v = _analyze(str(bag), "--video", str(tmp_path / "v"), "-q")
    assert v.returncode == 0, v.stderr
    meta, frames = _read_mp4(tmp_path / "v" / "episode_000.mp4")
    assert len(frames) == 21 and meta["fps"] == pytest.approx(2.0) and meta["size"][0] == 64
