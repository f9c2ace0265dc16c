"""Certificate checks: does a Lyapunov candidate decrease along the closed loop where it should?

Three candidates, checked the same way:

* ``learned``: the certified candidate of a Lyapunov PPO run, L = L_psi(o, s) + kappa c_B(o) +
  mu V_eps(x; pi(o)) (``LyapunovPPO.certificate_values``), against the descent condition of
  eq. 7, Delta = L(o') - L(o) + c cost(o) <= 0 (``rl/lyapunov.py``);
* ``physical``: the closed loop's stored energy V = kinetic + weighted virtual springs (eq. 1) +
  obstacle springs + a payload's potential (``ReachEnv.stored_energy_j``), evaluated at the
  gains the policy applied in that step, against V(s') - V(s) <= 0. Gravity is compensated
  (but for a payload, whose weight is counted) and the virtual dampers, the joint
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
blocks the way: a moving obstacle touches the arm (it does work on it), and, for a candidate
of the task error alone (``Region.path_blocks``), any obstacle touches it or the straight
segment from the hand to the target passes through the sphere grown by the hand capsule's
radius, 3 cm: there the hand cannot go straight on, and a function of the task error need not
decrease. The learned candidate with its energy term is asked there too. Every rate is
reported inside the region, with the region's share.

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
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from avmc.control.gains import VMCGains
from avmc.envs.config import EnvChoice, EnvConfig
from avmc.envs.observation import ObservationLayout
from avmc.envs.reach import CROSS_TIME_S, ReachEnv
from avmc.evaluation.episode import Policy
from avmc.evaluation.records import write_json
from avmc.rl.lyapunov import asked_energy_j, descent_violation, lambda_returns
from avmc.robot import panda
from avmc.robot.scenario import sample_scenarios, sample_workspace_state

__all__ = ["CANDIDATES", "CROSS_TIME_S", "KINDS", "CandidateReport", "CertificateReport",
           "Counterexample", "Region", "certificate_tables", "certify_run", "check_certificate",
           "holds", "known_term_lipschitz", "lipschitz_reach", "search_counterexamples"]

# raw observations (n, d) -> L (n,); with check_certificate's system_state, raw states
# [o, s] (n, d + k), s the env's system_state; with its energy, V_eps(x; pi(o)) appended
# (asked_energy_j: the stored energy at the gains the policy asks at x)
Critic = Callable[[np.ndarray], np.ndarray]
Cost = Callable[[np.ndarray], np.ndarray]  # raw observations (n, d) -> c (n,)
CANDIDATES = ("learned", "physical", "strict")
KINDS = ("transient", "near obstacle", "rest")  # the parts of the region (Region.kind)
REST_SPEED_M_S = 0.02
NEAR_OBSTACLE_M = 0.10
ENERGY_TOLERANCE_J = 1e-9
# what one step's change must not exceed, and the condition in words
TOLERANCE = {"learned": 0.0, "physical": ENERGY_TOLERANCE_J, "strict": -ENERGY_TOLERANCE_J}
CONDITIONS = {"learned": "L(o') - L(o) + c cost(o) <= 0 (eq. 7)",
              "physical": "V(s') - V(s) <= 0 at the step's gains (passivity)",
              "strict": "V_eps(s') - V_eps(s) < 0 at the step's gains, V_eps = V + eps dU/dt"}


@dataclass(frozen=True)
class Region:
    """The states where a decrease is asked (module docstring): outside the ball
    (e / goal_radius)^2 + (v / goal_speed)^2 <= 1 of the hand's error e and speed v, and not
    blocked. :meth:`of` gives the ball of a Lyapunov PPO run's settings, c(o) <= (r / s_e)^2.

    *Blocked*: an obstacle in motion touches the arm (it does work on it, which no candidate
    here accounts for); with ``path_blocks`` (a candidate that is a function of the task error
    alone) also any contact, and the straight segment from the hand to the target passing
    within ``blocked_margin_m`` of a sphere: there the hand cannot go straight on. A candidate
    that reads the obstacles and the stored energy (the energy term, whose obstacle springs are
    conservative and whose dampers dissipate) is asked there too."""

    goal_radius_m: float = 0.03
    goal_speed_m_s: float = 0.1
    blocked_margin_m: float = 0.03  # the hand capsule's radius: its straight path meets the sphere
    path_blocks: bool = True

    @classmethod
    def of(cls, settings, energy: bool = False) -> Region:
        """The ultimate-boundedness ball of ``LyapunovSettings``: radius r at rest, speed
        r s_v / s_e at the target; for a candidate with the energy term (``energy``), blocked
        only where a moving obstacle touches the arm."""
        r = settings.ball_radius_m
        return cls(r, r * settings.speed_scale_m_s / settings.error_scale_m,
                   path_blocks=not energy)

    def in_ball(self, error_m: float, speed_m_s: float) -> bool:
        if self.goal_radius_m <= 0 or self.goal_speed_m_s <= 0:
            return False
        return (error_m / self.goal_radius_m) ** 2 + (speed_m_s / self.goal_speed_m_s) ** 2 <= 1

    def classify(self, env: ReachEnv, obs: np.ndarray) -> str:
        """"goal", "blocked" or "inside" for the env's current state (``obs`` its observation)."""
        layout = env.layout
        ee = layout.end_effector
        hand = obs[layout.position(ee)].astype(float)
        error = float(np.linalg.norm(obs[layout.error(ee)]))
        speed = float(np.linalg.norm(obs[layout.velocity(ee)]))
        if self.in_ball(error, speed):
            return "goal"
        touching = _touching(env)
        moving = np.linalg.norm(env.scene.obstacles.velocity_m_s, axis=1) > 0.0
        if (touching & moving).any() or (self.path_blocks and touching.any()):
            return "blocked"
        if not self.path_blocks:
            return "inside"
        target = env.scene.target_m
        obstacles = env.scene.obstacles
        for center, radius in zip(obstacles.center_m, obstacles.radius_m, strict=True):
            if _segment_distance(hand, target, center) < radius + self.blocked_margin_m:
                return "blocked"
        return "inside"

    def kind(self, env: ReachEnv, obs: np.ndarray) -> str:
        """Which part of the region an inside state is in (docs/stability.md, "Where eq. 7
        fails"): at rest off the goal (hand slower than REST_SPEED_M_S), near an obstacle
        (the hand within NEAR_OBSTACLE_M of a sphere's surface), or in the transient."""
        layout = env.layout
        ee = layout.end_effector
        if float(np.linalg.norm(obs[layout.velocity(ee)])) < REST_SPEED_M_S:
            return "rest"
        hand = obs[layout.position(ee)].astype(float)
        obstacles = env.scene.obstacles
        for center, radius in zip(obstacles.center_m, obstacles.radius_m, strict=True):
            if np.linalg.norm(hand - center) < radius + NEAR_OBSTACLE_M:
                return "near obstacle"
        return "transient"


def _touching(env: ReachEnv) -> np.ndarray:
    """Per obstacle, whether it touches the arm (its penalty spring is stretched)."""
    energy = np.zeros(env.scene.obstacles.radius_m.size)
    from avmc.robot.contact import apply_obstacle_forces

    apply_obstacle_forces(env.scene.views, env.scene.contact_geoms, env.scene.obstacles,
                          np.zeros(env.scene.model.nv), energy_out=energy)
    return energy > 0.0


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
    # per part of the region (KINDS): shares, rates and the critic's error (_breakdown)
    breakdown: dict[str, dict] = field(default_factory=dict)
    median_margin: float = math.nan  # of -Delta over the holding states in the region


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
    rollout_final_error_m: list[float] = field(default_factory=list)  # where each rollout ends
    workspace_samples: list[dict] = field(default_factory=list)  # for the figure
    lipschitz: dict = field(default_factory=dict)  # the learned critic's (lipschitz_reach)
    # what the learned candidate is: its inputs, kappa, the fit's own validation rate
    critic: dict = field(default_factory=dict)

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
                 descent_rate: float, region: Region, cross_time_s: float,
                 system_state: bool = False, energy: bool = False) -> None:
        self.env = ReachEnv(config=env)
        self.system_state, self.energy = system_state, energy
        self.policy, self.critic, self.cost, self.c = policy, critic, cost, descent_rate
        self.region, self.eps = region, cross_time_s
        self.previous_gains: VMCGains | None = None  # of the step before, along a rollout
        # (o', pi(o'), V_eps there): computed for a transition's o', the next one's start
        self._ahead: tuple | None = None
        self.layout = ObservationLayout(self.env.configuration.n_nodes)

    def transition(self, obs: np.ndarray) -> tuple[dict, np.ndarray, bool]:
        """Step once from the env's current state; (change per candidate, next obs, done)."""
        env = self.env
        state = (env.scene.data.qpos.copy(), env.scene.data.qvel.copy())
        where = self.region.classify(env, obs)
        tank_before = env.tank.energy_j if env.tank is not None else 0.0
        system = env.system_state() if self.system_state else np.zeros(0)
        ahead, self._ahead = self._ahead, None
        if ahead is not None and ahead[0] is obs:  # along a rollout: known from the step before
            action, energy = ahead[1], ahead[2]
        else:
            action = np.asarray(self.policy(obs), dtype=np.float32)
            energy = asked_energy_j(env, action) if self.energy else math.nan
        if self.energy:  # the candidate's V_eps(x; pi(o)) rides as the state's last column
            system = np.append(system, energy)
        next_obs, _, terminated, truncated, info = env.step(action)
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
        record = {"change": change, "along": along, "where": where,
                  "kind": self.region.kind(env, obs) if where == "inside" else where,
                  "cost": float(self.cost(obs[None].astype(float))[0])}
        if self.critic is not None:
            after = env.system_state() if self.system_state else np.zeros(0)
            if self.energy:  # at o', the gains the policy asks there
                energy = math.nan
                if not terminated:
                    ahead_action = np.asarray(self.policy(next_obs), dtype=np.float32)
                    energy = asked_energy_j(env, ahead_action)
                    self._ahead = (next_obs, ahead_action, energy)
                after = np.append(after, energy)
            pair = np.stack([np.concatenate([obs, system]),
                             np.concatenate([next_obs, after])]).astype(float)
            values = self.critic(pair)
            # the part of L regressed on the cost-to-go (without mu V_eps: its energy zeroed)
            record["value"] = float(values[0]) if not self.energy else float(
                self.critic(np.append(pair[0, :-1], 0.0)[None])[0])
            change["learned"] = float(descent_violation(values[0], values[1], record["cost"],
                                                        self.c))
        return record, next_obs, terminated or truncated

    def reset(self, scenario) -> np.ndarray:
        self.previous_gains, self._ahead = None, None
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


def _rollout(checker: _Checker, scenario) -> tuple[list[dict], float]:
    """One deterministic episode's transitions, each with its realised (undiscounted)
    cost-to-go outside the ball, cut where the target jumps (what L is regressed on,
    rl/lyapunov.py), and the episode's final error."""
    obs, done, episode = checker.reset(scenario), False, []
    while not done:
        result, obs, done = checker.transition(obs)
        episode.append(result)
    charged = np.array([[0.0 if r["where"] == "goal" else r["cost"]] for r in episode])
    jumped = np.array([[r["where"] == "target jump"] for r in episode], dtype=float)
    starts = np.concatenate([np.zeros((1, 1)), jumped[:-1]])
    zeros = np.zeros_like(starts)
    to_go = lambda_returns(charged, zeros, zeros[0], starts, np.ones(1), 1.0, 1.0)[:, 0]
    for result, value in zip(episode, to_go, strict=True):
        result["cost_to_go"] = float(value)
    return episode, checker.where(obs)["error_m"]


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
    system_state: bool = False,
    energy: bool = False,
) -> CertificateReport:
    """Decrease rates of every candidate (``learned`` needs ``critic``: Critic) and the worst
    counterexamples found (module docstring)."""
    region, rng = region or Region(), np.random.default_rng(seed)
    checker = _Checker(env, policy, critic, cost, descent_rate, region, cross_time_s,
                       system_state, energy)
    candidates = [c for c in CANDIDATES if c != "learned" or critic is not None]
    scenarios = sample_scenarios(max(rollout_episodes, workspace_states // 10, 1), seed, "eval",
                                 checker.env.distribution)
    # 1. fresh deterministic rollouts
    rollout, final_errors = [], []
    for scenario in scenarios[:rollout_episodes]:
        episode, final_error = _rollout(checker, scenario)
        rollout += episode
        final_errors.append(final_error)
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
        safety_filter=checker.env.config.safety_filter, rollout_final_error_m=final_errors,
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


def _breakdown(candidate: str, rollout: list[dict], samples: list[dict]) -> dict[str, dict]:
    """Per part of the region (Region.kind): its share of the in-region states, the rate
    there, and for the learned critic its error against the realised cost-to-go (rollouts)."""
    table = {}
    for kind in KINDS:
        row = {}
        for name, items in (("rollout", rollout), ("workspace", samples)):
            chosen = [i for i in items if i["kind"] == kind]
            row[f"{name}_share"] = len(chosen) / len(items) if items else math.nan
            row[f"{name}_rate"] = _rate(chosen, candidate)
        chosen = [i for i in rollout if i["kind"] == kind and "value" in i]
        if candidate == "learned" and chosen:
            error = np.array([i["value"] - i["cost_to_go"] for i in chosen])
            row["critic_minus_cost_to_go_median"] = float(np.median(error))
            row["critic_abs_error_median"] = float(np.median(np.abs(error)))
            row["cost_to_go_median"] = float(np.median([i["cost_to_go"] for i in chosen]))
        table[kind] = row
    return table


def _candidate_report(candidate: str, rollout: list[dict], samples: list[dict],
                      found: list[Counterexample]) -> CandidateReport:
    inside_rollout = [r for r in rollout if r["where"] == "inside"]
    inside_samples = [s for s in samples if s["where"] == "inside"]
    violations = [i["change"][candidate] for i in inside_rollout + inside_samples
                  if not holds(candidate, i["change"][candidate])]
    margins = [-i["change"][candidate] for i in inside_rollout + inside_samples
               if holds(candidate, i["change"][candidate])]
    return CandidateReport(
        candidate=candidate, condition=CONDITIONS[candidate],
        breakdown=_breakdown(candidate, inside_rollout, inside_samples),
        rollout_rate=_rate(inside_rollout, candidate),
        workspace_rate=_rate(inside_samples, candidate),
        rollout_rate_all=_rate(rollout, candidate),
        workspace_rate_all=_rate(samples, candidate),
        rollout_rate_along=_rate(inside_rollout, candidate, "along"),
        median_margin=float(np.median(margins)) if margins else math.nan,
        mean_violation=float(np.mean(violations)) if violations else 0.0,
        max_violation=float(np.max(violations)) if violations else 0.0,
        counterexamples=found)


def lipschitz_reach(weights: list[np.ndarray], margin: float, box_std: float = 2.0,
                    known_bound: float = 0.0) -> dict:
    """What a Lipschitz bound says beyond the sampled states (docs/stability.md).

    L_phi = Softplus(W_k tanh(... tanh(W_1 o + b_1) ...)) is Lipschitz in the normalised
    observation with a constant at most the product of the weights' spectral norms (tanh and
    Softplus are 1-Lipschitz); ``known_bound`` is the known term's over the same box
    (:func:`known_term_lipschitz`), added. A state where eq. 7 holds with margin m = -Delta
    keeps it for every state within m / (2 Lip) of it *if* its successor moves no further (the
    one-step map's own constant is not bounded here, nor the cost's change). Covering a box of
    +-``box_std`` in each of the d coordinates (unit variance each) with such balls needs
    (box_std / radius)^d of them: its log10 says how far sampling is from a proof.
    """
    bound = float(np.prod([np.linalg.norm(w, 2) for w in weights])) + known_bound
    d = int(weights[0].shape[1])
    radius = margin / (2.0 * bound) if math.isfinite(margin) and margin > 0 else math.nan
    cells = d * math.log10(box_std / radius) if math.isfinite(radius) else math.nan
    return {"bound": bound, "median_margin": margin, "radius": radius, "dimensions": d,
            "log10_cells": cells}


def known_term_lipschitz(kappa: float, mean: np.ndarray, std: np.ndarray, n_nodes: int,
                         settings, box_std: float = 2.0) -> float:
    """A Lipschitz constant of kappa c_B(o) in the normalised observation z = (o - mean) / std
    over the box |z_i| <= box_std: c_B's derivative in z_i is 2 o_i std_i / s_i^2 on the
    end-effector's error and velocity (s_i their scales), at most 2 (|mean_i| + box_std std_i)
    std_i / s_i^2 there, and 0 elsewhere."""
    layout = ObservationLayout(n_nodes)
    ee = layout.end_effector
    scale = np.zeros(len(mean))
    scale[layout.error(ee)] = settings.error_scale_m
    scale[layout.velocity(ee)] = settings.speed_scale_m_s
    on = scale > 0
    slope = 2.0 * (np.abs(mean[on]) + box_std * std[on]) * std[on] / scale[on] ** 2
    return float(kappa * np.linalg.norm(slope))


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
    critic, reads_system, reads_energy = None, False, False
    if isinstance(model, LyapunovPPO):
        settings, n_nodes = model.lyapunov, model.n_nodes
        model._vec_normalize_env = vec_normalize  # where SB3 keeps a VecNormalize env
        if not model.energy_candidate:  # (that candidate's critic values injection: no L)
            critic, reads_system = model.certificate_values, model.reads_system_state
            reads_energy = model.reads_energy
    else:
        settings, n_nodes = LyapunovSettings(), run.env.n_nodes
    env = (env_choice or EnvChoice()).apply(run.env)
    report = check_certificate(
        policy, critic, lambda raw: task_cost(raw, n_nodes, settings), env,
        settings.descent_rate, rollout_episodes=episodes, workspace_states=states,
        region=Region.of(settings, reads_energy), cross_time_s=cross_time_s, seed=seed,
        system_state=reads_system, energy=reads_energy)
    if critic is not None:
        network = (model.certificate.module() if model.certificate is not None
                   else model.lyapunov_critic)
        weights = [p.detach().cpu().numpy() for name, p in
                   network.named_parameters() if name.endswith("weight")]
        known = 0.0
        if model.known_weight and vec_normalize is not None:
            rms = vec_normalize.obs_rms
            known = known_term_lipschitz(model.known_weight, rms.mean,
                                         np.sqrt(rms.var + vec_normalize.epsilon), n_nodes,
                                         settings)
        report = replace(report, lipschitz=lipschitz_reach(
            weights, report.candidates["learned"].median_margin, known_bound=known),
            critic=_critic_record(model))
    return report, report.save(Path(out_dir)), run.path


def _critic_record(model) -> dict:
    """What a Lyapunov PPO model's certified candidate is (CertificateReport.critic)."""
    certificate = model.certificate
    inputs = ["o", *(["the system state"] if model.reads_system_state else []),
              *(["the stored energy"] if model.reads_energy else [])]
    return {"inputs": ", ".join(inputs[:-1]) + " and " + inputs[-1] if len(inputs) > 1
            else inputs[0],
            "system_state_size": certificate.system_size if certificate is not None else 0,
            "known_weight": float(model.known_weight),
            "energy_weight_per_j": float(model.energy_weight),
            "validation_rate": (certificate.validation_rate if certificate is not None
                                else math.nan)}


# ----------------------------------------------------------------------------- the tables
LEARNED_HEADER = [
    "| policy | rollouts | workspace | region: share of the rollout steps outside the ball "
    "| left out (rollouts): ball, blocked | ball radius (m) | episodes end: median / max "
    "error (m), inside the ball | counterexamples |",
    "|---|---|---|---|---|---|---|---|"]
ENERGY_HEADER = [
    "| policy | candidate | rollouts | workspace | along (rollouts) "
    "| region share (rollouts, workspace) | mean / max violation |",
    "|---|---|---|---|---|---|---|"]
KIND_HEADER = [
    "| policy | " + " | ".join(f"{k}: share, rate" for k in KINDS)
    + " | critic − cost-to-go, median (transient, near obstacle; L without μ V_ε) |",
    "|---|" + "---|" * (len(KINDS) + 1)]


def certificate_tables(rows: list[tuple[str, dict]]) -> list[str]:
    """The certificate tables of REPORT.md and ``avmc certify`` from (label, certificate
    record) pairs (``asdict(CertificateReport)`` or a study's CertifyResult): the learned
    critic per policy with the region, the ball and where the episodes end; where in the
    region eq. 7 fails; the energy candidates."""
    learned = [(label, r) for label, r in rows if "learned" in r["candidates"]]
    lines = []
    if learned:
        lines += ["The learned critic against "
                  f"{CONDITIONS['learned']}, asked outside the ball:", "", *LEARNED_HEADER]
        for label, r in learned:
            c, ex = r["candidates"]["learned"], r["rollout_excluded"]
            ends = np.asarray(r.get("rollout_final_error_m") or [math.nan])
            radius = r["region"]["goal_radius_m"]
            outside = 1.0 - ex["goal"]
            share = r["rollout_region_share"] / outside if outside > 0 else math.nan
            lines.append(
                f"| {label} | {_fmt(c['rollout_rate'])} | {_fmt(c['workspace_rate'])} | "
                f"{_fmt(share, '.2f')} | {ex['goal']:.2f}, {ex['blocked']:.2f} | {radius:.3f} | "
                f"{np.median(ends):.3f} / {np.max(ends):.3f}, {np.mean(ends <= radius):.0%} | "
                f"{len(c['counterexamples'])} |")
        lines += _critic_lines(learned)
        lipschitz = [(label, r["lipschitz"]) for label, r in learned if r.get("lipschitz")]
        if lipschitz:
            lines += ["", "What a Lipschitz bound adds (lipschitz_reach): " + "; ".join(
                f"{label}: Lip ≤ {x['bound']:.3g}, median margin {_fmt(x['median_margin'], '.3g')}"
                f", so each sample covers a ball of {_fmt(x['radius'], '.2g')} (normalised "
                f"units) and ±2 std in {x['dimensions']} dimensions need 10^"
                f"{_fmt(x['log10_cells'], '.0f')} of them" for label, x in lipschitz) + "."]
        lines += ["", "Where in the region eq. 7 fails (rollouts; Region.kind: *rest* "
                  f"slower than {REST_SPEED_M_S} m/s, *near obstacle* within "
                  f"{NEAR_OBSTACLE_M} m of a sphere, *transient* the rest):", "", *KIND_HEADER]
        for label, r in learned:
            table = r["candidates"]["learned"].get("breakdown") or {}
            cells = [f"{_fmt(table[k]['rollout_share'], '.2f')}, "
                     f"{_fmt(table[k]['rollout_rate'])}"
                     if k in table else "–" for k in KINDS]
            error = [_fmt(table.get(k, {}).get("critic_minus_cost_to_go_median", math.nan),
                          ".2f") for k in ("transient", "near obstacle")]
            lines.append(f"| {label} | " + " | ".join(cells) + f" | {', '.join(error)} |")
    energy = [(label, name, r) for label, r in rows for name in r["candidates"]
              if name != "learned"]
    if energy:
        lines += ["", *ENERGY_HEADER]
        for label, name, r in energy:
            c = r["candidates"][name]
            lines.append(f"| {label} | {name} | {_fmt(c['rollout_rate'])} | "
                         f"{_fmt(c['workspace_rate'])} | {_fmt(c.get('rollout_rate_along'))} | "
                         f"{r['rollout_region_share']:.2f}, {r['workspace_region_share']:.2f} | "
                         f"{c['mean_violation']:.3g} / {c['max_violation']:.3g} |")
    return lines


def _critic_lines(learned: list[tuple[str, dict]]) -> list[str]:
    """What each certified candidate reads, its kappa and its fit's validation rate."""
    critics = [(label, r["critic"]) for label, r in learned if r.get("critic")]
    if not critics:
        return []
    return ["", "The certified candidate L = L_psi + kappa c_B + mu V_eps: " + "; ".join(
        f"{label}: reads {c['inputs']}"
        + (f" ({c['system_state_size']} numbers of system state)"
           if c["system_state_size"] else "")
        + f", kappa {c['known_weight']:g}, mu {c.get('energy_weight_per_j', 0.0):g} per J, "
        f"eq. 7 on {_fmt(c['validation_rate'])} of its "
        "validation transitions (training scenarios the fit did not see)"
        for label, c in critics) + "."]


def _fmt(x, spec: str = ".3f") -> str:
    return "–" if x is None or not math.isfinite(float(x)) else format(x, spec)
