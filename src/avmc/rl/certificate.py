"""Certificate checks: does a Lyapunov candidate decrease along the closed loop where it should?

Three candidates, checked the same way:

* ``learned``: the Lyapunov critic L_phi of a Lyapunov PPO run, against the descent condition of
  eq. 7, Delta = L(o') - L(o) + c cost(o) <= 0 (``rl/lyapunov.py``);
* ``physical``: the closed loop's stored energy V = kinetic + weighted virtual springs (eq. 1) +
  obstacle springs (``ReachEnv.stored_energy_j``), evaluated at the gains the policy applied in
  that step, against V(s') - V(s) <= 0. Gravity is compensated and the virtual dampers, the joint
  friction and the obstacles' dampers only dissipate, so with the gains of the step held the
  energy cannot grow (up to integration error and torque saturation) whatever the policy does;
  what can add energy is a gain *change* between steps, which the passivity filter pays from
  its tank (``control/passivity.py``). Energy alone does not decrease strictly (at rest off the
  goal its change is 0): it certifies passivity, and with LaSalle's invariance principle
  convergence at constant gains;
* ``strict``: V_eps = V + eps dU/dt, U the weighted virtual springs' potential (Koditschek's
  cross term for PD control with gravity compensation; ``ReachEnv.stored_energy_j``), against
  V_eps(s') - V_eps(s) < 0 at the step's gains: its change adds -eps |grad U|^2_{M^-1}, which
  is negative wherever the springs pull, at rest too, so it decreases strictly off the goal.

For the two energy candidates the rollouts are also checked *along* the trajectory, with the
gain change between steps charged, V(s', g_t) - V(s, g_t-1): what a gain-adapting policy
adds. With the passivity filter on, the tank's energy T is part of the storage there
(V + T, the filtered loop's storage function): the filter pays every increase from T.

Where the condition is asked (:class:`Region`): outside a small ball around the goal (where
noise, not the policy, decides the sign of a tiny Delta) and away from states where an obstacle
blocks the way (it touches the arm, or the straight segment from the hand to the target passes
through the sphere grown by the hand capsule's radius, 3 cm): there the hand cannot go straight
on, and a function of the task error need not decrease. Every rate is reported inside the
region, with the region's share.

States checked: every transition of fresh deterministic rollouts (held-out scenarios), and states
sampled across the workspace (a held-out scenario's target and obstacle, its start pose
perturbed by up to +-0.5 rad per joint, random joint speeds) stepped once under the policy. The
worst violations are pushed further by local random search (counterexamples), each reported
with where it is.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from avmc.control.gains import VMCGains
from avmc.envs.config import EnvChoice, EnvConfig
from avmc.envs.observation import ObservationLayout
from avmc.envs.reach import CROSS_TIME_S, ReachEnv
from avmc.evaluation.episode import Policy
from avmc.evaluation.records import write_json
from avmc.rl.lyapunov import descent_violation
from avmc.robot import panda
from avmc.robot.scenario import sample_scenarios, sample_workspace_state

__all__ = ["CANDIDATES", "CROSS_TIME_S", "CandidateReport", "CertificateReport", "Counterexample",
           "Region", "certify_run", "check_certificate", "holds", "search_counterexamples"]

Critic = Callable[[np.ndarray], np.ndarray]  # raw observations (n, d) -> L (n,)
Cost = Callable[[np.ndarray], np.ndarray]  # raw observations (n, d) -> c (n,)
CANDIDATES = ("learned", "physical", "strict")
ENERGY_TOLERANCE_J = 1e-9
# what one step's change must not exceed, and the condition in words
TOLERANCE = {"learned": 0.0, "physical": ENERGY_TOLERANCE_J, "strict": -ENERGY_TOLERANCE_J}
CONDITIONS = {"learned": "L(o') - L(o) + c cost(o) <= 0 (eq. 7)",
              "physical": "V(s') - V(s) <= 0 at the step's gains (passivity)",
              "strict": "V_eps(s') - V_eps(s) < 0 at the step's gains, V_eps = V + eps dU/dt"}


@dataclass(frozen=True)
class Region:
    """The states where a decrease is asked (module docstring)."""

    goal_radius_m: float = 0.02
    goal_speed_m_s: float = 0.05
    blocked_margin_m: float = 0.03  # the hand capsule's radius: its straight path meets the sphere

    def classify(self, env: ReachEnv, obs: np.ndarray) -> str:
        """"goal", "blocked" or "inside" for the env's current state (``obs`` its observation)."""
        layout = env.layout
        ee = layout.end_effector
        hand = obs[layout.position(ee)].astype(float)
        error = float(np.linalg.norm(obs[layout.error(ee)]))
        speed = float(np.linalg.norm(obs[layout.velocity(ee)]))
        if error < self.goal_radius_m and speed < self.goal_speed_m_s:
            return "goal"
        if _touching(env):
            return "blocked"
        target = env.scene.target_m
        obstacles = env.scene.obstacles
        for center, radius in zip(obstacles.center_m, obstacles.radius_m, strict=True):
            if _segment_distance(hand, target, center) < radius + self.blocked_margin_m:
                return "blocked"
        return "inside"


def _touching(env: ReachEnv) -> bool:
    energy = np.zeros(env.scene.obstacles.radius_m.size)
    from avmc.robot.contact import apply_obstacle_forces

    apply_obstacle_forces(env.scene.views, env.scene.contact_geoms, env.scene.obstacles,
                          np.zeros(env.scene.model.nv), energy_out=energy)
    return bool(energy.sum() > 0.0)


def _segment_distance(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> float:
    ab = b - a
    t = float(np.clip((p - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(a + t * ab - p))


@dataclass(frozen=True)
class Counterexample:
    candidate: str
    violation: float  # Delta > 0 (learned: in L's units; physical: in J)
    end_effector_m: list[float]
    error_m: float
    speed_m_s: float
    qpos_rad: list[float]
    qvel_rad_s: list[float]
    scenario_index: int


@dataclass(frozen=True)
class CandidateReport:
    """One candidate's decrease rates (inside the region) and violation sizes."""

    candidate: str
    condition: str
    rollout_rate: float
    workspace_rate: float
    rollout_rate_all: float  # over every transition, the region ignored
    workspace_rate_all: float
    # energy candidates: along the rollout, the gain change between steps charged too,
    # V(s', g_t) - V(s, g_t-1) (+ the tank's change with the filter on); NaN for the learned one
    rollout_rate_along: float
    mean_violation: float  # over the violating states in the region
    max_violation: float
    counterexamples: list[Counterexample] = field(default_factory=list)


@dataclass(frozen=True)
class CertificateReport:
    candidates: dict[str, CandidateReport]
    region: dict
    n_rollout_transitions: int
    n_workspace_states: int
    rollout_region_share: float  # transitions inside the region
    workspace_region_share: float
    rollout_excluded: dict[str, float]  # share of transitions at the goal / blocked
    workspace_excluded: dict[str, float]
    safety_filter: str
    workspace_samples: list[dict] = field(default_factory=list)  # for the figure

    # the learned candidate's figures under the names earlier reports used
    @property
    def decrease_rate_rollouts(self) -> float:
        return self._first("rollout_rate")

    @property
    def decrease_rate_workspace(self) -> float:
        return self._first("workspace_rate")

    @property
    def counterexamples(self) -> list[Counterexample]:
        return [c for report in self.candidates.values() for c in report.counterexamples]

    def _first(self, key: str) -> float:
        report = self.candidates.get("learned") or next(iter(self.candidates.values()))
        return getattr(report, key)

    def save(self, out_dir: Path) -> Path:
        return write_json(Path(out_dir) / "certificate.json", asdict(self))


class _Checker:
    """Transitions from chosen states in one env, with every candidate's change."""

    def __init__(self, env: EnvConfig, policy: Policy, critic: Critic | None, cost: Cost,
                 descent_rate: float, region: Region, cross_time_s: float) -> None:
        self.env = ReachEnv(config=env)
        self.policy, self.critic, self.cost, self.c = policy, critic, cost, descent_rate
        self.region, self.eps = region, cross_time_s
        self.previous_gains: VMCGains | None = None  # of the step before, along a rollout
        self.layout = ObservationLayout(self.env.configuration.n_nodes)

    def transition(self, obs: np.ndarray) -> tuple[dict, np.ndarray, bool]:
        """Step once from the env's current state; (change per candidate, next obs, done)."""
        env = self.env
        state = (env.scene.data.qpos.copy(), env.scene.data.qvel.copy())
        where = self.region.classify(env, obs)
        tank_before = env.tank.energy_j if env.tank is not None else 0.0
        next_obs, _, terminated, truncated, info = env.step(
            np.asarray(self.policy(obs), dtype=np.float32))
        if "target_jumped" in info:  # the task moved the goal: no decrease is asked of it
            where = "target jump"
        gains = copy.deepcopy(env.last_gains)  # env reuses its buffer
        # along: the gains of the step before, and with the filter on its tank is part of the
        # stored energy; an episode's first action sets the initial system (and fills the
        # tank): nothing to charge
        first = self.previous_gains is None
        before = gains if first else self.previous_gains
        tank_change = 0.0 if first or env.tank is None else env.tank.energy_j - tank_before
        change, along = {}, {}
        for name, eps in (("physical", 0.0), ("strict", self.eps)):
            after = env.stored_energy_j(gains, cross_time_s=eps)
            change[name] = after - env.stored_energy_j(gains, state=state, cross_time_s=eps)
            along[name] = (after - env.stored_energy_j(before, state=state, cross_time_s=eps)
                           + tank_change)
        self.previous_gains = gains
        if self.critic is not None:
            pair = np.stack([obs, next_obs]).astype(float)
            values = self.critic(pair)
            change["learned"] = float(descent_violation(values[0], values[1],
                                                        self.cost(pair[:1])[0], self.c))
        return ({"change": change, "along": along, "where": where}, next_obs,
                terminated or truncated)

    def reset(self, scenario) -> np.ndarray:
        self.previous_gains = None
        return self.env.reset(options={"scenario": scenario})[0]

    def from_state(self, scenario, q: np.ndarray, qd: np.ndarray) -> tuple[dict, np.ndarray]:
        self.reset(scenario)
        obs = self.env.set_state(q, qd).copy()
        result, _, _ = self.transition(obs)
        return result, obs

    def where(self, obs: np.ndarray) -> dict:
        ee = self.layout.end_effector
        return {"end_effector_m": obs[self.layout.position(ee)].astype(float).tolist(),
                "error_m": float(np.linalg.norm(obs[self.layout.error(ee)])),
                "speed_m_s": float(np.linalg.norm(obs[self.layout.velocity(ee)]))}


def search_counterexamples(violation: Callable[[object], float],
                           perturb: Callable[[object, np.random.Generator], object],
                           starts: list, rng: np.random.Generator, rounds: int = 20
                           ) -> list[tuple[float, object]]:
    """From each start, keep a random perturbation whenever it raises the violation (a local
    random search, the falsifier of Neural Lyapunov Control in its simplest form); returns
    (violation, state) of the states that violate (> 0), worst first. Works for any system:
    ``violation(state)`` is Delta of one step from ``state``."""
    found = []
    for state in starts:
        worst = violation(state)
        for _ in range(rounds):
            candidate = perturb(state, rng)
            value = violation(candidate)
            if value > worst:
                state, worst = candidate, value
        if worst > 0.0:
            found.append((float(worst), state))
    return sorted(found, key=lambda f: -f[0])


def holds(candidate: str, change: float) -> bool:
    """Whether one step's change satisfies the candidate's condition: the learned critic's
    Delta of eq. 7 <= 0; the energy does not grow (within integration error); the strict energy
    falls (by more than that error)."""
    return change <= TOLERANCE[candidate]


def check_certificate(
    policy: Policy,
    critic: Critic | None,
    cost: Cost,
    env: EnvConfig,
    descent_rate: float,
    *,
    rollout_episodes: int = 10,
    workspace_states: int = 500,
    counterexamples: int = 10,
    refine_rounds: int = 20,
    joint_spread_rad: float = 0.5,
    joint_speed_rad_s: float = 0.5,
    region: Region | None = None,
    cross_time_s: float = CROSS_TIME_S,
    seed: int = 0,
) -> CertificateReport:
    """Decrease rates of every candidate (``learned`` needs ``critic``) and the worst
    counterexamples found (module docstring)."""
    region = region or Region()
    rng = np.random.default_rng(seed)
    checker = _Checker(env, policy, critic, cost, descent_rate, region, cross_time_s)
    candidates = [c for c in CANDIDATES if c != "learned" or critic is not None]
    scenarios = sample_scenarios(max(rollout_episodes, workspace_states // 10, 1), seed, "eval",
                                 checker.env.distribution)
    # 1. fresh deterministic rollouts
    rollout = []
    for scenario in scenarios[:rollout_episodes]:
        obs, done = checker.reset(scenario), False
        while not done:
            result, obs, done = checker.transition(obs)
            rollout.append(result)
    # 2. states across the workspace, one step each
    samples = []
    for _ in range(workspace_states):
        index = int(rng.integers(len(scenarios)))
        q, qd = sample_workspace_state(rng, np.asarray(scenarios[index].start_q_rad),
                                       joint_spread_rad, joint_speed_rad_s)
        result, obs = checker.from_state(scenarios[index], q, qd)
        samples.append({**result, "index": index, "q": q, "qd": qd, **checker.where(obs)})
    reports = {}
    for candidate in candidates:
        def violation(state, name=candidate) -> float:
            index, q, qd = state
            result, _ = checker.from_state(scenarios[index], q, qd)
            if result["where"] != "inside":
                return -math.inf  # outside the region nothing is asked
            change = result["change"][name]
            return change - TOLERANCE[name]

        def perturb(state, generator) -> tuple:
            index, q, qd = state
            return (index, np.clip(q + generator.uniform(-0.05, 0.05, q.size),
                                   panda.JOINT_LOWER_RAD, panda.JOINT_UPPER_RAD),
                    qd + generator.normal(0.0, 0.1, qd.size))

        inside = [s for s in samples if s["where"] == "inside"]
        starts = [(s["index"], s["q"], s["qd"]) for s in
                  sorted(inside, key=lambda s, n=candidate: -s["change"][n])[:counterexamples]]
        found = []
        for worst, (index, q, qd) in search_counterexamples(violation, perturb, starts, rng,
                                                             refine_rounds):
            _, obs = checker.from_state(scenarios[index], q, qd)
            found.append(Counterexample(candidate, worst, **checker.where(obs),
                                        qpos_rad=q.tolist(), qvel_rad_s=qd.tolist(),
                                        scenario_index=index))
        reports[candidate] = _candidate_report(candidate, rollout, samples, found)
    return CertificateReport(
        candidates=reports, region=asdict(region), n_rollout_transitions=len(rollout),
        n_workspace_states=len(samples),
        rollout_region_share=_share(rollout, "inside"),
        workspace_region_share=_share(samples, "inside"),
        rollout_excluded={k: _share(rollout, k) for k in ("goal", "blocked")},
        workspace_excluded={k: _share(samples, k) for k in ("goal", "blocked")},
        safety_filter=checker.env.config.safety_filter,
        workspace_samples=[{"error_m": s["error_m"], "speed_m_s": s["speed_m_s"],
                            "end_effector_m": s["end_effector_m"], "where": s["where"],
                            **{f"change_{c}": s["change"][c] for c in candidates}}
                           for s in samples])


def _share(items: list[dict], where: str) -> float:
    return float(np.mean([i["where"] == where for i in items])) if items else math.nan


def _rate(items: list[dict], candidate: str, key: str = "change") -> float:
    if not items or candidate not in items[0][key]:
        return math.nan
    return float(np.mean([holds(candidate, i[key][candidate]) for i in items]))


def _candidate_report(candidate: str, rollout: list[dict], samples: list[dict],
                      found: list[Counterexample]) -> CandidateReport:
    inside_rollout = [r for r in rollout if r["where"] == "inside"]
    inside_samples = [s for s in samples if s["where"] == "inside"]
    violations = [i["change"][candidate] for i in inside_rollout + inside_samples
                  if not holds(candidate, i["change"][candidate])]
    return CandidateReport(
        candidate=candidate, condition=CONDITIONS[candidate],
        rollout_rate=_rate(inside_rollout, candidate),
        workspace_rate=_rate(inside_samples, candidate),
        rollout_rate_all=_rate(rollout, candidate),
        workspace_rate_all=_rate(samples, candidate),
        rollout_rate_along=_rate(inside_rollout, candidate, "along"),
        mean_violation=float(np.mean(violations)) if violations else 0.0,
        max_violation=float(np.max(violations)) if violations else 0.0,
        counterexamples=found)


def certify_run(path: Path, out_dir: Path, episodes: int, states: int, seed: int,
                env_choice: EnvChoice | None = None, cross_time_s: float = CROSS_TIME_S
                ) -> tuple[CertificateReport, Path, Path]:
    """Check every candidate of a trained run (the learned one if it is Lyapunov PPO; the
    first seed of a run folder) and save certificate.json; returns (report,
    its file, the run checked); ``experiments.plots.plot_certificate`` draws it."""
    from avmc.rl.lyapunov import LyapunovPPO, LyapunovSettings, task_cost
    from avmc.rl.run import TrainedRun

    run = TrainedRun.open_all(Path(path))[0]
    model, vec_normalize = run.load_model()
    policy = run.policy(model, vec_normalize)
    critic = None
    if isinstance(model, LyapunovPPO):
        settings, n_nodes = model.lyapunov, model.n_nodes
        if not model.energy_candidate:  # (that candidate's critic values injection: no L)
            def critic(raw):
                obs = vec_normalize.normalize_obs(raw) if vec_normalize is not None else raw
                return model.lyapunov_values(obs)
    else:
        settings, n_nodes = LyapunovSettings(), run.env.n_nodes
    env = (env_choice or EnvChoice()).apply(run.env)
    report = check_certificate(
        policy, critic, lambda raw: task_cost(raw, n_nodes, settings), env,
        settings.descent_rate, rollout_episodes=episodes, workspace_states=states,
        cross_time_s=cross_time_s, seed=seed)
    return report, report.save(Path(out_dir)), run.path
