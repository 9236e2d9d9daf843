"""Recovery data (DART, Laskey et al. 2017): the executed control is perturbed in seeded episodes, so the logs hold
states off the expert's own path, while every label stays the expert's corrective action at the state reached
(docs/design.md section 5, "Recovery data").

`pd-collect --perturb SHARE` plans, per route from (route seed, PERTURB_SALT), episodes of 0.5-2 s that hold a
steer offset and a pedal offset (throttle added, or brake) until a share SHARE of the route's time limit is covered;
`--start-offset M` starts each route up to M metres to the side of the lane centre (drawn per route). While the
car stands an episode applies nothing (its time runs on: a stop is not a drift), and none starts in the first
seconds. The plan is in the log's
`perturbation` metadata with the frames whose applied control was perturbed (reader: `Frame.perturbed`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .world import Control

PERTURB_SALT = 0xDA27  # the plan's seed is (route seed, this): the route's other draws stay as they were
EPISODE_S = (0.5, 2.0)  # [s] how long an offset is held, drawn uniformly
STEER_OFFSET = (0.05, 0.25)  # |steer| added, drawn uniformly, either side
PEDAL_OFFSET = (0.2, 0.6)  # throttle added (or brake applied instead), drawn uniformly; a third of episodes none
FIRST_START_S = 4.0  # [s] no episode before the car is under way
MOVING_SPEED = 1.0  # [m/s] slower than this the episode is paused: the car stands or starts off


@dataclass(frozen=True)
class Episode:
    start: float  # [s] since the route started
    end: float
    steer: float  # added to the expert's steer
    pedal: float  # > 0: throttle added (brake released); < 0: brake of that size (throttle released); 0: none

    def to_list(self) -> list[float]:
        return [round(self.start, 3), round(self.end, 3), round(self.steer, 4), round(self.pedal, 4)]


def plan_episodes(route_seed: int, share: float, horizon_s: float) -> list[Episode]:
    """The episodes covering `share` of [0, horizon_s): each followed by a gap that keeps that share on average."""
    if share <= 0.0:
        return []
    rng = np.random.default_rng([route_seed, PERTURB_SALT])
    episodes, t = [], FIRST_START_S + float(rng.uniform(0.0, 2.0))
    while t < horizon_s:
        length = float(rng.uniform(*EPISODE_S))
        steer = float(rng.uniform(*STEER_OFFSET)) * (1.0 if rng.random() < 0.5 else -1.0)
        kind = int(rng.integers(3))  # 0 none, 1 throttle, 2 brake
        pedal = 0.0 if kind == 0 else float(rng.uniform(*PEDAL_OFFSET)) * (1.0 if kind == 1 else -1.0)
        episodes.append(Episode(t, t + length, steer, pedal))
        t += length + length * (1.0 - share) / share * float(rng.uniform(0.5, 1.5))
    return episodes


def start_offset(route_seed: int, largest_m: float) -> float:
    """The lateral offset [m] (left positive) a route starts at."""
    if largest_m <= 0.0:
        return 0.0
    return float(np.random.default_rng([route_seed, PERTURB_SALT, 1]).uniform(-largest_m, largest_m))


def episode_at(episodes: list[Episode], t: float) -> Episode | None:
    """The episode in force at time t, if any."""
    for e in episodes:
        if e.start <= t < e.end:
            return e
        if e.start > t:
            break
    return None


def perturbed(control: Control, episode: Episode, speed: float) -> Control:
    """The control executed during `episode` (the expert's while the car stands)."""
    if speed < MOVING_SPEED:
        return control
    steer = min(1.0, max(-1.0, control.steer + episode.steer))
    if episode.pedal > 0:
        return Control(steer, min(1.0, control.throttle + episode.pedal), 0.0)
    if episode.pedal < 0:
        return Control(steer, 0.0, max(control.brake, -episode.pedal))
    return Control(steer, control.throttle, control.brake)


def shifted(x: float, y: float, yaw: float, offset: float) -> tuple[float, float]:
    """A pose moved `offset` metres to its left."""
    return x - math.sin(yaw) * offset, y + math.cos(yaw) * offset
