"""Drivers that do everything a bad model might: the loop must survive each one.

Each is seeded (the same seed gives the same rollout) and moves every controlled vehicle from
its current position, the last row of its history.
"""

from __future__ import annotations

import zlib

import numpy as np

from inttrajsim.driver_base import WARMUP_STEPS, LiveScene


class _Adversary:
    history_steps = WARMUP_STEPS
    moves_vehicles = True

    def __init__(self, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)

    def predict(self, scene: LiveScene) -> np.ndarray:
        now = scene.history[scene.controlled, -1]
        before = scene.history[scene.controlled, -2]
        ids = [v for v, c in zip(scene.vehicle_ids, scene.controlled) if c]
        return self.move(now, before, ids, scene.step) if ids else np.empty((0, 2))

    def move(self, now, before, ids, step) -> np.ndarray:
        raise NotImplementedError


def _unit(vectors: np.ndarray) -> np.ndarray:
    """Unit vectors; east where a vector is zero."""
    norm = np.hypot(vectors[:, 0], vectors[:, 1])[:, None]
    return np.where(norm > 1e-9, vectors / np.maximum(norm, 1e-9), [[1.0, 0.0]])


class Reversing(_Adversary):
    """Against the direction it arrived in, at 15 m/s from the first step it drives."""

    name = "reversing"

    def __init__(self, seed: int = 0) -> None:
        super().__init__(seed)
        self.arrival: dict[str, np.ndarray] = {}

    def move(self, now, before, ids, step):
        back = np.array([self.arrival.setdefault(v, -d) for v, d in zip(ids, _unit(now - before))])
        return now + 1.5 * back


class RandomWalk(_Adversary):
    """Steps of 1 m standard deviation in random directions."""

    name = "random-walk"

    def move(self, now, before, ids, step):
        return now + self.rng.normal(0.0, 1.0, now.shape)


class Jumping(_Adversary):
    """Constant velocity, and one step in five a jump of up to 20 m in any direction."""

    name = "jumping"

    def move(self, now, before, ids, step):
        jump = self.rng.uniform(0, 20.0, len(now)) * (self.rng.uniform(size=len(now)) < 0.2)
        angle = self.rng.uniform(-np.pi, np.pi, len(now))
        return now + (now - before) + jump[:, None] * np.column_stack([np.cos(angle),
                                                                        np.sin(angle)])


class OffRoad(_Adversary):
    """Drifts sideways off the road at 2 m/s while going on."""

    name = "off-road"

    def move(self, now, before, ids, step):
        velocity = now - before
        return now + velocity + 0.2 * _unit(np.column_stack([-velocity[:, 1], velocity[:, 0]]))


class Oscillating(_Adversary):
    """Two metres forward, two metres back, every other step."""

    name = "oscillating"

    def move(self, now, before, ids, step):
        return now - 2.0 * _unit(now - before)


class StandingStill(_Adversary):
    """Never moves again (in the junction too): the lifetime cap must end it."""

    name = "standing-still"

    def move(self, now, before, ids, step):
        return now.copy()


class NaNs(_Adversary):
    """Constant velocity with NaN or infinite positions now and then."""

    name = "nans"

    def move(self, now, before, ids, step):
        out = now + (now - before)
        bad = self.rng.uniform(size=len(out)) < 0.01
        out[bad] = self.rng.choice([np.nan, np.inf, -np.inf], size=(int(bad.sum()), 2))
        return out


ADVERSARIES = (Reversing, RandomWalk, Jumping, OffRoad, Oscillating, StandingStill, NaNs)


class Mixture(_Adversary):
    """Each vehicle driven by one of the adversaries, chosen by its id."""

    name = "mixture"

    def __init__(self, seed: int = 0) -> None:
        super().__init__(seed)
        self.members = [kind(seed + k) for k, kind in enumerate(ADVERSARIES)]

    def move(self, now, before, ids, step):
        out = np.empty_like(now)
        choice = np.array([zlib.crc32(v.encode()) % len(self.members) for v in ids])
        for k, member in enumerate(self.members):
            mine = np.flatnonzero(choice == k)
            if len(mine):
                out[mine] = member.move(now[mine], before[mine], [ids[i] for i in mine], step)
        return out
