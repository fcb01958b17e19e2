"""A two-joint planar arm (Gymnasium's MuJoCo ``Reacher-v5``) and a scripted, noisy teleoperator.

The arm stands in for a user's robot: a state of joint positions and velocities, a target point,
a torque command of two values in [-1, 1], 50 control steps of 0.02 s per episode. An episode
**succeeds** when the fingertip is within ``SUCCESS_RADIUS`` (2 cm) of the target at its end,
the arm's own definition (Gymnasium's reward has none).

The teleoperator (``NoisyTeleoperator``) is what a person with a joystick is to a real arm: a
Jacobian-transpose PD controller towards the target (fingertip error through the arm's
kinematics, ``tau = K J^T e - D dq``) with a gain drawn per episode, hand tremor (Gaussian noise on
every command) and now and then a lapse (a stretch of commands that drift), so that it succeeds in
roughly a third to a half of its episodes: data a learner can improve on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SUCCESS_RADIUS = 0.02  # m: the fingertip this close to the target at the episode's end
EPISODE_STEPS = 50
LINKS = (0.1, 0.11)  # m: shoulder to elbow, elbow to fingertip (the model's body offsets)


@dataclass
class ArmState:
    q: np.ndarray  # joint angles (2,), rad
    dq: np.ndarray  # joint velocities (2,), rad/s
    target: np.ndarray  # (2,), m
    tip: np.ndarray  # fingertip (2,), m

    @property
    def distance(self) -> float:
        return float(np.linalg.norm(self.tip - self.target))


class ReacherArm:
    """``Reacher-v5`` as a robot: ``reset(seed)`` and ``step(torque)`` give an ``ArmState``."""

    def __init__(self) -> None:
        import gymnasium as gym

        self.env = gym.make('Reacher-v5').unwrapped
        self.dt = float(self.env.dt)
        self.steps = 0

    def state(self) -> ArmState:
        d = self.env.data
        return ArmState(
            q=np.array(d.qpos[:2], dtype=np.float64),
            dq=np.array(d.qvel[:2], dtype=np.float64),
            target=np.array(d.qpos[2:4], dtype=np.float64),
            tip=np.array(self.env.get_body_com('fingertip')[:2], dtype=np.float64),
        )

    def reset(self, seed: int) -> ArmState:
        self.env.reset(seed=int(seed))
        self.steps = 0
        return self.state()

    def step(self, torque) -> ArmState:
        a = np.clip(np.asarray(torque, dtype=np.float64).reshape(2), -1.0, 1.0)
        self.env.do_simulation(a, self.env.frame_skip)
        self.steps += 1
        return self.state()

    @property
    def done(self) -> bool:
        return self.steps >= EPISODE_STEPS

    def close(self) -> None:
        self.env.close()


def fingertip(q: np.ndarray) -> np.ndarray:
    """The fingertip of the two-link arm at joint angles ``q`` (m)."""
    l1, l2 = LINKS
    return np.array(
        [
            l1 * math.cos(q[0]) + l2 * math.cos(q[0] + q[1]),
            l1 * math.sin(q[0]) + l2 * math.sin(q[0] + q[1]),
        ]
    )


def jacobian(q: np.ndarray) -> np.ndarray:
    """d tip / d q of the two-link arm (2 x 2)."""
    l1, l2 = LINKS
    s1, c1 = math.sin(q[0]), math.cos(q[0])
    s12, c12 = math.sin(q[0] + q[1]), math.cos(q[0] + q[1])
    return np.array([[-l1 * s1 - l2 * s12, -l2 * s12], [l1 * c1 + l2 * c12, l2 * c12]])


class NoisyTeleoperator:
    """A person steering the arm towards the target, imperfectly (module doc)."""

    def __init__(self, seed: int, *, tremor: float = 0.35, lapse_p: float = 0.5) -> None:
        self.rng = np.random.default_rng(seed)
        self.tremor = float(tremor)
        self.lapse_p = float(lapse_p)
        self.start_episode()

    def start_episode(self) -> None:
        r = self.rng
        self.gain = float(r.uniform(60.0, 160.0))
        self.damping = self.gain * float(r.uniform(0.0006, 0.0012))
        # a lapse: from a random step on, the commands drift away for a while
        self.lapse = (
            (int(r.integers(15, 45)), int(r.integers(6, 20)), r.uniform(-1, 1, size=2))
            if r.random() < self.lapse_p
            else None
        )
        self.k = 0

    def command(self, s: ArmState) -> np.ndarray:
        e = s.target - s.tip
        tau = self.gain * jacobian(s.q).T @ e - self.damping * s.dq
        tau = tau + self.tremor * self.rng.normal(size=2)
        if self.lapse is not None:
            start, length, drift = self.lapse
            if start <= self.k < start + length:
                tau = drift + 0.3 * self.rng.normal(size=2)
        self.k += 1
        return np.clip(tau, -1.0, 1.0)
