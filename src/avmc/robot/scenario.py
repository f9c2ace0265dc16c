"""Seeded reaching scenarios: start pose, target and compliant obstacles "extremely nearby".

Distribution (docs/design-choices.md, "Scenario distribution"):

* start: the ready pose plus uniform joint noise of +-0.05 rad;
* target: uniform in the box x 0.35-0.65 m, y -0.3-0.3 m, z 0.2-0.6 m (world frame, base at origin);
* each obstacle: a sphere of radius 4-6 cm beside the end of the approach: its centre lies 0-10 cm
  back from the target along the straight line to the start TCP and, perpendicular to that line in
  a random direction, at radius + 2-6 cm from it. Its surface is thus a few centimetres from the
  target and from the straight path, within reach of the 21 cm wide Franka Hand: a stiff, straight
  end-effector reach presses into it (peak F_rep ~70 N for Kp = 1500 N/m) while a compliant reach
  only grazes it (~14 N at Kp = 60 N/m), at the cost of reach time and accuracy;
* obstacle stiffness log-uniform in 300-5000 N/m, damping ratio 0.5 against a 1 kg reference mass.

What moves within an episode (the ``dynamic`` task family, envs/families.py; off by default, and
nothing is drawn for it then, so the paper's streams stay as they are):

* a target jump: at a time drawn in ``target_jump_s`` the target moves to a second target of the
  same box, ``target_jump_distance_m`` from the first and clear of the obstacles;
* an obstacle entering: each obstacle starts ``obstacle_entry_distance_m`` farther out from the
  straight path than where it comes to rest (the layout above) and moves there in a straight
  line at a speed drawn in ``obstacle_entry_speed_m_s``, from a time drawn in
  ``obstacle_entry_start_s`` (a person's hand entering toward the path);
* an actuation delay of ``delay_steps`` physics steps, drawn per episode.

Training and held-out evaluation draw from independent streams of one root seed.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numba import njit

from avmc.errors import InputError
from avmc.robot import panda

__all__ = ["CompliantSphere", "ObstacleEntry", "sample_scenario", "sample_scenarios",
           "sample_workspace_state", "Scenario", "ScenarioDistribution", "split_rng", "SPLITS"]

SPLITS = ("train", "eval")


@dataclass(frozen=True)
class CompliantSphere:
    """A spherical obstacle that pushes back with a linear spring-damper on penetration."""

    center_m: tuple[float, float, float]
    radius_m: float
    stiffness_n_per_m: float
    damping_n_s_per_m: float
    # how much pressing on it costs, relative to eq. 9's lambda_F (1: the paper's task); the
    # "fragile" task family draws it per obstacle and lets the policy see it
    cost_scale: float = 1.0


@dataclass(frozen=True)
class ObstacleEntry:
    """An obstacle's straight entry: from ``start_m`` to its sphere's centre at ``speed_m_s``,
    from ``start_s`` into the episode on; it rests there after."""

    start_m: tuple[float, float, float]
    speed_m_s: float
    start_s: float

    def at(self, time_s: float, rest_m: np.ndarray, center_out: np.ndarray,
           velocity_out: np.ndarray) -> None:
        """The centre [m] and velocity [m/s] at ``time_s``, written into the outputs."""
        entry_state(time_s, np.asarray(self.start_m, dtype=float), np.asarray(rest_m, float),
                    self.speed_m_s, self.start_s, center_out, velocity_out)


@njit(cache=True)
def entry_state(time_s, start, rest, speed, start_s, center_out, velocity_out):  # pragma: no cover
    """An entering obstacle's centre and velocity at ``time_s`` (ObstacleEntry): on the
    straight line from ``start`` to ``rest`` at ``speed`` from ``start_s`` on, then at rest."""
    length = 0.0
    for c in range(3):
        length += (rest[c] - start[c]) ** 2
    length = np.sqrt(length)
    travelled = min(max(time_s - start_s, 0.0) * speed, length)
    moving = start_s <= time_s and travelled < length and length > 0.0
    for c in range(3):
        direction = (rest[c] - start[c]) / length if length > 0.0 else 0.0
        center_out[c] = start[c] + travelled * direction
        velocity_out[c] = speed * direction if moving else 0.0


@dataclass(frozen=True)
class Scenario:
    """One episode's initial state: joint angles, target position and obstacles; and what
    changes within it (a target jump, obstacles entering, an actuation delay)."""

    start_q_rad: tuple[float, ...]
    target_m: tuple[float, float, float]
    obstacles: tuple[CompliantSphere, ...] = ()
    payload_kg: float = 0.0  # an uncompensated mass on the hand (the adaptive task)
    second_target_m: tuple[float, float, float] | None = None  # where the target jumps to
    target_jump_s: float | None = None  # when [s]
    obstacle_entries: tuple[ObstacleEntry, ...] = ()  # one per obstacle, or none
    delay_steps: int = 0  # physics steps between a torque's computation and its application


@dataclass(frozen=True)
class ScenarioDistribution:
    """Parameters of the scenario distribution (SI units)."""

    start_noise_rad: float = 0.05
    target_low_m: tuple[float, float, float] = (0.35, -0.3, 0.2)
    target_high_m: tuple[float, float, float] = (0.65, 0.3, 0.6)
    n_obstacles: int = 1
    obstacle_radius_m: tuple[float, float] = (0.04, 0.06)
    obstacle_path_offset_m: tuple[float, float] = (0.0, 0.10)
    obstacle_lateral_clearance_m: tuple[float, float] = (0.02, 0.06)
    stiffness_n_per_m: tuple[float, float] = (300.0, 5000.0)
    damping_ratio: float = 0.5
    reference_mass_kg: float = 1.0
    start_clearance_m: float = 0.08
    floor_clearance_m: float = 0.02
    # a payload per episode, uniform in this range (None: none, and no draw, so that the
    # paper's scenario streams stay as they are)
    payload_range_kg: tuple[float, float] | None = None
    # each obstacle's cost scale, log-uniform in this range (None: 1, and no draw)
    obstacle_cost_range: tuple[float, float] | None = None
    # what moves within an episode (module docstring; None: nothing, and no draw)
    target_jump_s: tuple[float, float] | None = None
    target_jump_distance_m: tuple[float, float] = (0.10, 0.25)
    obstacle_entry_distance_m: tuple[float, float] | None = None
    obstacle_entry_speed_m_s: tuple[float, float] = (0.05, 0.25)
    obstacle_entry_start_s: tuple[float, float] = (0.0, 1.0)
    delay_steps: tuple[int, int] | None = None  # inclusive

    def __post_init__(self) -> None:
        if self.n_obstacles < 0:
            raise InputError(f"n_obstacles must be >= 0, got {self.n_obstacles}")
        for name in ("obstacle_radius_m", "obstacle_path_offset_m",
                     "obstacle_lateral_clearance_m", "stiffness_n_per_m"):
            low, high = getattr(self, name)
            if not low <= high:
                raise InputError(f"{name} must satisfy low <= high, got {(low, high)}")
        for name in ("target_jump_s", "target_jump_distance_m", "obstacle_entry_distance_m",
                     "obstacle_entry_speed_m_s", "obstacle_entry_start_s", "delay_steps"):
            value = getattr(self, name)
            if value is not None and not 0 <= value[0] <= value[1]:
                raise InputError(f"{name} must satisfy 0 <= low <= high, got {value}")
        if self.obstacle_radius_m[0] <= 0 or self.stiffness_n_per_m[0] <= 0:
            raise InputError("obstacle radius and stiffness must be positive")
        if np.any(np.asarray(self.target_low_m) > np.asarray(self.target_high_m)):
            raise InputError("target_low_m must not exceed target_high_m")
        costs = self.obstacle_cost_range
        if costs is not None and not 0.0 < costs[0] <= costs[1]:
            raise InputError(f"obstacle_cost_range must satisfy 0 < low <= high, got {costs}")


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _random_perpendicular(axis: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    v -= v.dot(axis) * axis
    return _unit(v)


def sample_scenario(dist: ScenarioDistribution, rng: np.random.Generator) -> Scenario:
    """Draw one scenario; rejection keeps obstacles off the start pose and above the floor.

    If a target leaves no room for its obstacles (it lies too close to the start pose), the
    target is drawn again.
    """
    noise = rng.uniform(-dist.start_noise_rad, dist.start_noise_rad, size=panda.N_JOINTS)
    q0 = np.clip(panda.READY_POSE_RAD + noise, panda.JOINT_LOWER_RAD, panda.JOINT_UPPER_RAD)
    arm_points = np.array([f[:3, 3] for f in panda.dh_frames(q0)])  # joints, flange, TCP
    while True:
        target = rng.uniform(dist.target_low_m, dist.target_high_m)
        obstacles = _sample_obstacles(dist, rng, target, arm_points)
        if obstacles is not None:
            payload = (float(rng.uniform(*dist.payload_range_kg))
                       if dist.payload_range_kg is not None else 0.0)
            scenario = Scenario(tuple(q0.tolist()), tuple(target.tolist()), obstacles, payload)
            return _sample_motion(dist, rng, scenario, arm_points[-1])


def _sample_motion(dist: ScenarioDistribution, rng: np.random.Generator, scenario: Scenario,
                   start_tcp: np.ndarray) -> Scenario:
    """The scenario with what moves within it (module docstring), drawn where enabled."""
    target = np.asarray(scenario.target_m)
    second, jump_s = None, None
    if dist.target_jump_s is not None:
        jump_s = float(rng.uniform(*dist.target_jump_s))
        for _ in range(1000):
            candidate = rng.uniform(dist.target_low_m, dist.target_high_m)
            low, high = dist.target_jump_distance_m
            clear = all(np.linalg.norm(candidate - np.asarray(o.center_m))
                        > o.radius_m + dist.start_clearance_m for o in scenario.obstacles)
            if low <= np.linalg.norm(candidate - target) <= high and clear:
                second = tuple(candidate.tolist())
                break
        else:
            raise InputError("no second target within target_jump_distance_m of the first: "
                             "widen the range or the target box")
    entries = ()
    if dist.obstacle_entry_distance_m is not None:
        back = _unit(start_tcp - target)
        made = []
        for sphere in scenario.obstacles:
            center = np.asarray(sphere.center_m)
            offset = center - target
            lateral = offset - offset.dot(back) * back  # away from the straight path
            lateral = _unit(lateral) if np.linalg.norm(lateral) > 1e-9 else \
                _random_perpendicular(back, rng)
            start = center + rng.uniform(*dist.obstacle_entry_distance_m) * lateral
            start[2] = max(start[2], sphere.radius_m + dist.floor_clearance_m)
            made.append(ObstacleEntry(tuple(start.tolist()),
                                      float(rng.uniform(*dist.obstacle_entry_speed_m_s)),
                                      float(rng.uniform(*dist.obstacle_entry_start_s))))
        entries = tuple(made)
    delay = (int(rng.integers(dist.delay_steps[0], dist.delay_steps[1] + 1))
             if dist.delay_steps is not None else 0)
    return replace(scenario, second_target_m=second, target_jump_s=jump_s,
                   obstacle_entries=entries, delay_steps=delay)


def _sample_obstacles(
    dist: ScenarioDistribution,
    rng: np.random.Generator,
    target: np.ndarray,
    arm_points: np.ndarray,
    max_tries: int = 100,
) -> tuple[CompliantSphere, ...] | None:
    back = _unit(arm_points[-1] - target)  # from the target back toward the start TCP
    obstacles: list[CompliantSphere] = []
    for _ in range(max_tries):
        if len(obstacles) == dist.n_obstacles:
            return tuple(obstacles)
        radius = rng.uniform(*dist.obstacle_radius_m)
        along = rng.uniform(*dist.obstacle_path_offset_m)
        lateral = radius + rng.uniform(*dist.obstacle_lateral_clearance_m)
        center = target + along * back + lateral * _random_perpendicular(back, rng)
        stiffness = float(np.exp(rng.uniform(*np.log(dist.stiffness_n_per_m))))
        if center[2] - radius < dist.floor_clearance_m:
            continue
        if np.min(np.linalg.norm(arm_points - center, axis=1)) < radius + dist.start_clearance_m:
            continue
        damping = 2.0 * dist.damping_ratio * np.sqrt(stiffness * dist.reference_mass_kg)
        cost = (float(np.exp(rng.uniform(*np.log(dist.obstacle_cost_range))))
                if dist.obstacle_cost_range is not None else 1.0)
        obstacles.append(
            CompliantSphere(tuple(center.tolist()), float(radius), stiffness, float(damping),
                            cost))
    return tuple(obstacles) if len(obstacles) == dist.n_obstacles else None


def split_rng(seed: int, split: str) -> np.random.Generator:
    """An independent random stream per split ("train" or "eval") of one root seed."""
    if split not in SPLITS:
        raise InputError(f"unknown split {split!r}; allowed: {', '.join(SPLITS)}")
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(SPLITS.index(split),)))


def sample_scenarios(
    n: int, seed: int, split: str = "eval", dist: ScenarioDistribution | None = None
) -> list[Scenario]:
    """``n`` scenarios from the ``split`` stream of ``seed`` (held-out evaluation by default)."""
    rng = split_rng(seed, split)
    dist = dist or ScenarioDistribution()
    return [sample_scenario(dist, rng) for _ in range(n)]


def sample_workspace_state(rng: np.random.Generator, start_q_rad: np.ndarray,
                           spread_rad: float = 0.5, speed_rad_s: float = 0.5
                           ) -> tuple[np.ndarray, np.ndarray]:
    """A joint state around a start pose: each joint within +-``spread_rad`` (clipped to its
    limits), joint speeds normal with std ``speed_rad_s`` (certificate checks, falsifier)."""
    q = np.clip(start_q_rad + rng.uniform(-spread_rad, spread_rad, start_q_rad.size),
                panda.JOINT_LOWER_RAD, panda.JOINT_UPPER_RAD)
    return q, rng.normal(0.0, speed_rad_s, start_q_rad.size)
