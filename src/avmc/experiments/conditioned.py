"""One policy for every task text: the start of a conditioned policy, and its evaluation by text.

PPO refines where it starts; it does not travel (docs/training.md). A conditioned policy must
sit at a different place for each Guidance, so it starts at the *shaped optima* of many
Guidances, distilled into its network before PPO:

1. **The pool** (:func:`search_pool`): CMA-ES searches the best constant gains under each
   anchor Guidance (the corners, edges and centre of the priority simplex, eq. 9 alone, and
   three stated limits); every candidate any search played, on the same training scenarios,
   is kept with what eq. 11 needs of its episodes (eq. 9's return, Kp_E, |v_E|, error, F_rep
   per step). One pool serves every seed.
2. **The optima** (:meth:`CandidatePool.best`): for a Guidance, the candidate with the best
   mean shaped return over the pool's scenarios, scored by the shaping's own counting
   (``llm/shaping.predicate_counts``) -- no new episode, so thousands of Guidances cost
   seconds; what is distilled is :meth:`CandidatePool.target`, the candidates weighted by
   their shaped return (a soft-max), which moves smoothly with the Guidance.
3. **The distillation** (:func:`distil`): the policy's mean action regressed on the optima of
   ``start_guidances`` Guidances drawn from the training distribution, paired with observations
   of the anchors' optima; the observation normaliser starts from those inputs' statistics.

What PPO adds beyond this start is measured in docs/conditioned.md.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from avmc.envs.config import EnvConfig
from avmc.errors import InputError
from avmc.evaluation.episode import EpisodeTrace
from avmc.evaluation.records import write_json
from avmc.llm.conditioning import (
    GuidanceDistribution,
    eq9_guidance,
    guidance_features,
    priority_guidance,
)
from avmc.llm.guidance import LABELS, Guidance
from avmc.llm.shaping import predicate_counts, predicate_inputs

__all__ = ["anchor_guidances", "CandidatePool", "conditioned_prepare", "distil", "ensure_pool",
           "POOL_FILE", "search_pool"]

POOL_FILE = "start-pool.npz"
STIFFNESS_MARGIN = 0.1  # CandidatePool.best
TEMPERATURE = 1.0  # CandidatePool.target: in units of the shaped return (an episode's is -5..-30)
# the observations the start's normaliser statistics count for: the network was fitted to
# inputs normalised so, and a normaliser that moved on to the training's statistics (at the
# weight of the 4 096 pairs it was computed from) changed what every Guidance's input meant
NORMALISER_WEIGHT = 1e6
POOL_RECORD = "start-pool.json"
POOL_VERSION = 2  # 2: the visited states from 4 scenarios per anchor, each anchor its own


def anchor_guidances() -> list[Guidance]:
    """The Guidances whose CMA-ES searches fill the pool: the priority simplex's corners,
    edge midpoints and centre, eq. 9 alone, and the centre with a stated force (5 N), time
    (0.4 s) and stiffness (150 N/m) limit."""
    names = ("safety", "compliance", "efficiency")
    corners = [dict(zip(names, w, strict=True)) for w in
               ((1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, 0, 1), (0, 1, 1), (1, 1, 1))]
    equal = dict.fromkeys(names, 1.0)
    return ([priority_guidance(c) for c in corners] + [eq9_guidance()]
            + [priority_guidance(equal, {name: value}) for name, value in
               (("force_n", 5.0), ("time_s", 0.4), ("stiffness_n_per_m", 150.0))])


@dataclass
class CandidatePool:
    """Constant actions and what eq. 11 needs of their episodes on common scenarios."""

    actions: np.ndarray  # (N, A)
    returns: np.ndarray  # (N, S) eq. 9 returns
    stiffness_e: np.ndarray  # (N, S, T) Kp_E per judged step, NaN past an episode's end
    speed_e: np.ndarray  # (N, S, T)
    error_m: np.ndarray  # (N, S, T)
    force_n: np.ndarray  # (N, S, T)
    time_s: np.ndarray  # (T,)
    observations: np.ndarray  # (M, obs_dim): states the anchors' optima visit

    def shaped_returns(self, guidance: Guidance) -> np.ndarray:
        """(N,) each candidate's mean shaped return (eq. 11) over the scenarios."""
        counts = predicate_counts(self.stiffness_e, self.speed_e, self.error_m, self.force_n,
                                  self.time_s, guidance.thresholds)
        penalty = sum(guidance.weights[label] * counts[label] for label in LABELS
                      if guidance.labels[label])
        return (self.returns - penalty).mean(axis=1)

    def best(self, guidance: Guidance, stiffness_margin: float = STIFFNESS_MARGIN
             ) -> np.ndarray:
        """The candidate action with the best shaped return under ``guidance``, judged with its
        K* lowered by ``stiffness_margin``: Kp_E >= K* fires on every step at once, the one
        cliff of eq. 11 in the action, and a start fitted to within a few per cent of an
        optimum right below it fell off it (-270 shaped return against -7)."""
        return self.actions[int(np.argmax(self._margined_returns(guidance, stiffness_margin)))]

    def target(self, guidance: Guidance, temperature: float = TEMPERATURE,
               stiffness_margin: float = STIFFNESS_MARGIN) -> np.ndarray:
        """What the distillation fits for ``guidance``: the candidates' actions weighted by
        exp((R - R_best) / ``temperature``) of their shaped returns R (K* lowered as in
        :meth:`best`). The best candidate alone jumps between distant actions as the Guidance
        moves a little, which a regression cannot follow between the Guidances it was fitted
        on (the conveyor text's start on 4-6-E at 832 N/m against its optimum's 455); the
        weighted mean moves smoothly and is as good or better on every text measured
        (docs/conditioned.md)."""
        returns = self._margined_returns(guidance, stiffness_margin)
        weights = np.exp((returns - returns.max()) / temperature)
        return (weights / weights.sum()) @ self.actions

    def _margined_returns(self, guidance: Guidance, stiffness_margin: float) -> np.ndarray:
        if stiffness_margin:
            t = guidance.thresholds
            guidance = guidance.model_copy(update={"thresholds": t.model_copy(update={
                "stiffness_n_per_m": t.stiffness_n_per_m * (1.0 - stiffness_margin)})})
        return self.shaped_returns(guidance)

    def save(self, path: Path) -> None:
        np.savez_compressed(path, **{k: getattr(self, k) for k in self.__dataclass_fields__})

    @classmethod
    def load(cls, path: Path) -> CandidatePool:
        try:
            with np.load(path) as data:
                return cls(**{k: data[k] for k in cls.__dataclass_fields__})
        except (OSError, KeyError, ValueError) as err:
            raise InputError(f"{path} is not a conditioned start's pool ({type(err).__name__}: "
                             f"{str(err)[:100]}); delete it to search again") from None


def search_pool(env: EnvConfig, trials: int, episodes: int, seed: int = 1,
                log=None) -> tuple[CandidatePool, dict]:
    """The pool of :func:`anchor_guidances`' CMA-ES searches (``trials`` x ``episodes`` each,
    started at eq. 9's best-fixed gains) and a record of what it cost."""
    from avmc.evaluation.fixed_gains import fixed_gain_action, load_fixed_gains
    from avmc.experiments.tuning import tune_fixed_gains

    box = env.gain_box()
    start = fixed_gain_action(load_fixed_gains(None, env.configuration, env.reading), box,
                              "best-fixed")
    time_s = _step_times(env)
    steps = len(time_s)
    rows: dict[tuple, list] = {}
    order: list[tuple] = []

    def keep(action: np.ndarray, trace: EpisodeTrace) -> None:
        key = tuple(np.round(action, 12))
        if key not in rows:
            rows[key] = []
            order.append(key)
        inputs = predicate_inputs(trace, env.n_nodes)
        padded = np.full((4, steps), np.nan, dtype=np.float32)
        for i, values in enumerate(inputs[:4]):
            padded[i, : len(values)] = values
        rows[key].append((float(trace.reward.sum()), padded))

    started = time.perf_counter()
    anchors = anchor_guidances()
    optima = []
    for i, guidance in enumerate(anchors):
        found = tune_fixed_gains(env, trials, seed, episodes, guidance=guidance, start=start,
                                 on_episode=keep, sampler_seed=seed + i)
        optima.append(np.array(found["action"]))
        if log is not None:
            log(f"start pool: anchor {i + 1}/{len(anchors)} searched "
                f"({time.perf_counter() - started:.0f} s, {len(order)} candidates)")
    complete = [k for k in order if len(rows[k]) >= episodes]  # a repeat trial plays twice
    per_step = np.stack([np.stack([p for _, p in rows[k][:episodes]]) for k in complete])
    pool = CandidatePool(
        actions=np.array(complete), returns=np.array([[r for r, _ in rows[k][:episodes]]
                                                      for k in complete]),
        stiffness_e=per_step[:, :, 0], speed_e=per_step[:, :, 1], error_m=per_step[:, :, 2],
        force_n=per_step[:, :, 3], time_s=time_s,
        observations=_visited_states(env, optima))
    record = {"anchors": [g.model_dump(mode="json") for g in anchors],
              "anchor_optima": [a.tolist() for a in optima], "candidates": len(complete),
              "trials": trials, "episodes": episodes, "seed": seed,
              "env_steps": len(anchors) * trials * episodes * steps,
              "wall_time_s": time.perf_counter() - started}
    return pool, record


def _step_times(env: EnvConfig) -> np.ndarray:
    """The time after each env step of a whole episode, as :func:`run_episode` records it."""
    from avmc.envs.reach import ReachEnv

    reach = ReachEnv(config=env)
    return reach.step_s * np.arange(1, reach.max_episode_steps + 1)


def _visited_states(env: EnvConfig, actions: list[np.ndarray], episodes: int = 4
                    ) -> np.ndarray:
    """Observations of each action's episodes, each on training scenarios of its own: the
    states the distillation pairs with Guidances, and the normaliser's first statistics (on
    two scenarios in all, targets barely varied, and the network read every other target as
    a state far outside what it was fitted on)."""
    from avmc.envs.reach import ReachEnv
    from avmc.evaluation.episode import run_episode
    from avmc.evaluation.fixed_gains import constant_policy
    from avmc.robot.scenario import sample_scenarios

    reach = ReachEnv(config=env)
    return np.concatenate([
        run_episode(reach, constant_policy(a), s).observations
        for k, a in enumerate(actions)
        for s in sample_scenarios(episodes, 2**20 + k, "train", reach.distribution)
    ]).astype(np.float32)


def distil(model, venv, pool: CandidatePool, distribution: GuidanceDistribution,
           guidances: int, fit_steps: int, seed: int) -> dict:
    """Start ``model``'s policy at the pool's optima of ``guidances`` Guidances drawn from
    ``distribution`` (and the anchors'): the observation normaliser (``venv``, a VecNormalize)
    set to the statistics of (state, Guidance features) pairs, the actor's mean regressed on
    the optima by Adam. Returns what was fitted and how well."""
    import torch as th

    rng = np.random.default_rng([seed, 0x5354])
    drawn = [distribution.sample(rng) for _ in range(guidances)] + anchor_guidances()
    targets = np.stack([pool.target(g) for g in drawn]).astype(np.float32)
    features = np.stack([guidance_features(g) for g in drawn])
    states = pool.observations
    pairs = 4096
    sample = np.hstack([states[rng.integers(len(states), size=pairs)],
                        features[rng.integers(len(features), size=pairs)]])
    normalize = getattr(venv, "obs_rms", None)
    if normalize is not None:
        normalize.mean, normalize.var = sample.mean(axis=0), sample.var(axis=0)
        normalize.count = NORMALISER_WEIGHT

    def inputs(obs: np.ndarray) -> np.ndarray:
        return venv.normalize_obs(obs) if normalize is not None else obs

    policy = model.policy
    parameters = [*policy.mlp_extractor.policy_net.parameters(),
                  *policy.action_net.parameters()]
    optimizer = th.optim.Adam(parameters, lr=1e-3)
    started = time.perf_counter()
    batch = 256
    for _ in range(fit_steps):
        i, j = rng.integers(len(states), size=batch), rng.integers(len(drawn), size=batch)
        obs = th.as_tensor(inputs(np.hstack([states[i], features[j]])), dtype=th.float32)
        mean = policy.action_net(policy.mlp_extractor.forward_actor(obs))
        loss = ((mean - th.as_tensor(targets[j])) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with th.no_grad():  # how well the mean action meets each Guidance's optimum, over states
        i = rng.integers(len(states), size=len(drawn))
        obs = th.as_tensor(inputs(np.hstack([states[i], features])), dtype=th.float32)
        error = (policy.action_net(policy.mlp_extractor.forward_actor(obs)).numpy() - targets)
    return {"guidances": len(drawn), "fit_steps": fit_steps,
            "fit_wall_time_s": time.perf_counter() - started,
            "fit_rms_action_error": float(np.sqrt((error ** 2).mean())),
            "optima_action_spread": targets.std(axis=0).tolist()}


def conditioned_prepare(pool_path: Path, config):
    """The ``prepare`` hook of :func:`avmc.rl.train.train_run` for a conditioned run: the
    distillation from the pool at ``pool_path``, recorded in the run's start.json."""
    settings = config.conditioning

    def prepare(model, venv, run_dir: Path) -> None:
        pool = CandidatePool.load(Path(pool_path))
        record = distil(model, venv, pool, settings.distribution, settings.start_guidances,
                        settings.start_fit_steps, config.seed)
        write_json(Path(run_dir) / "start.json",
                   {"pool": os.path.relpath(pool_path, run_dir), **record})
        # the start as a policy of its own (start/model.zip): what PPO adds is measured on it
        from avmc.evaluation.records import write_atomically
        from avmc.rl.run import MODEL_FILE, NORMALISATION_FILE, start_folder
        from avmc.rl.train import write_policy_arrays

        folder = start_folder(run_dir)
        write_atomically(folder / MODEL_FILE, model.save)
        if hasattr(venv, "obs_rms"):
            write_atomically(folder / NORMALISATION_FILE, lambda tmp: venv.save(str(tmp)))
        write_policy_arrays(folder, model, venv if hasattr(venv, "obs_rms") else None)

    return prepare


def ensure_pool(root: Path, config, log=None) -> Path:
    """The pool of a conditioned run's seeds under ``root`` (``config``: a TrainConfig with
    ``conditioning``): searched once into ``root/start-pool.npz`` (its record beside it), or
    the one there if it was searched for the same env and search settings."""
    settings = config.conditioning
    path, record_path = Path(root) / POOL_FILE, Path(root) / POOL_RECORD
    wanted = {"env": config.env.model_dump(mode="json"), "trials": settings.start_trials,
              "episodes": settings.start_episodes, "seed": settings.start_seed,
              "version": POOL_VERSION}
    if path.exists() and record_path.exists():
        from avmc.evaluation.records import read_record

        found = read_record(record_path, "start pool record")
        if {k: found.get(k) for k in wanted} == wanted:
            return path
        if log is not None:
            log(f"{path} was searched with other settings: searching again")
    pool, record = search_pool(config.env, settings.start_trials, settings.start_episodes,
                               settings.start_seed, log)
    from avmc.evaluation.records import write_atomically

    write_atomically(path, lambda tmp: pool.save(tmp))
    write_json(record_path, {**wanted, **record})
    return path
