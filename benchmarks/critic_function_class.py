"""Which function class certifies a trained policy's loop on held-out scenarios? (issue 48)

A fresh Lyapunov critic is fitted to one trained Lyapunov PPO run's deterministic rollouts of
training scenarios (their realised cost-to-go outside the ball and eq. 7's hinge with weight
100 and margin 0.2, 60 epochs, torch), then eq. 7 is checked on held-out rollouts inside the
certificate's region. Variants: the network alone, with each obstacle's centre and radius as
inputs (``--obstacles``), and L = network + kappa c_B(o), a known term of the task cost
beyond the ball beside the network (``--kappa``; ``known_cost``, the package's candidate).

    python benchmarks/critic_function_class.py RUN/seed-0 --scenarios 64 --kappa 0 50

Prints the share of in-region held-out rollout steps where eq. 7 holds, and on the training
rollouts themselves. One run each; the numbers move by a few hundredths between runs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch as th

from avmc.rl.certificate import Region
from avmc.rl.fused import numpy_policy, torch_parameters
from avmc.rl.lyapunov import LyapunovCritic, known_cost, outside_ball, task_cost
from avmc.rl.run import TrainedRun
from avmc.robot.scenario import sample_scenarios


def rollouts(model, vec_normalize, scenarios) -> dict[str, np.ndarray]:
    """Every step of the deterministic policy's episodes: o, o', the obstacles before and
    after, the realised cost-to-go outside the ball, and where the step is (Region)."""
    env, _ = model._falsifier()
    settings, n = model.lyapunov, model.n_nodes
    act = numpy_policy(torch_parameters(model.policy))
    low, high = model.action_space.low, model.action_space.high
    region = Region.of(settings)
    out = {k: [] for k in ("now", "next", "obstacles", "obstacles_next", "to_go", "where")}

    def obstacles():
        o = env.scene.obstacles
        return np.concatenate([o.center_m.ravel(), o.radius_m.ravel()])

    for scenario in scenarios:
        obs, done = env.reset(options={"scenario": scenario})[0], False
        steps, seen, where = [obs], [obstacles()], []
        while not done:
            where.append(region.classify(env, obs))
            action = act(vec_normalize.normalize_obs(obs).astype(np.float32)[None])[0][0]
            obs, _, terminated, truncated, _ = env.step(np.clip(action, low, high)
                                                        .astype(np.float32))
            steps.append(obs)
            seen.append(obstacles())
            done = terminated or truncated
        raw, seen = np.asarray(steps), np.asarray(seen)
        cost = task_cost(raw[:-1], n, settings) * outside_ball(raw[:-1], n, settings)
        out["now"].append(raw[:-1])
        out["next"].append(raw[1:])
        out["obstacles"].append(seen[:-1])
        out["obstacles_next"].append(seen[1:])
        out["to_go"].append(np.cumsum(cost[::-1])[::-1])
        out["where"].append(np.asarray(where))
    return {k: np.concatenate(v) for k, v in out.items()}


def holds(model, vec_normalize, data, critic, kappa: float, obstacles: bool) -> np.ndarray:
    settings, n = model.lyapunov, model.n_nodes

    def value(raw, seen):
        z = vec_normalize.normalize_obs(raw)
        z = np.hstack([z, 5.0 * seen]) if obstacles else z
        known = known_cost(raw, n, settings)
        with th.no_grad():
            return critic(th.as_tensor(z, dtype=th.float32)).numpy() + kappa * known

    delta = (value(data["next"], data["obstacles_next"]) - value(data["now"], data["obstacles"])
             + settings.descent_rate * task_cost(data["now"], n, settings))
    return delta <= 0.0


def fit(model, vec_normalize, data, kappa: float, obstacles: bool, epochs: int = 60):
    settings, n = model.lyapunov, model.n_nodes

    def inputs(raw, seen):
        z = vec_normalize.normalize_obs(raw)
        return th.as_tensor(np.hstack([z, 5.0 * seen]) if obstacles else z, dtype=th.float32)

    def known(raw):
        return th.as_tensor(known_cost(raw, n, settings), dtype=th.float32)

    now, after = inputs(data["now"], data["obstacles"]), inputs(data["next"],
                                                                data["obstacles_next"])
    k_now, k_after = known(data["now"]), known(data["next"])
    target = th.as_tensor(data["to_go"], dtype=th.float32)
    cost = th.as_tensor(task_cost(data["now"], n, settings), dtype=th.float32)
    asked = th.as_tensor(outside_ball(data["now"], n, settings), dtype=th.float32)
    critic = LyapunovCritic(now.shape[1])
    optimizer = th.optim.Adam(critic.parameters(), 3e-4)
    for _ in range(epochs):
        order = th.randperm(len(now))
        for start in range(0, len(now) - 255, 256):
            j = order[start:start + 256]
            value_now = critic(now[j]) + kappa * k_now[j]
            value_next = critic(after[j]) + kappa * k_after[j]
            delta = value_next - value_now + (settings.descent_rate + 0.2) * cost[j]
            loss = (((value_now - target[j]) ** 2).mean()
                    + 100.0 * (th.relu(delta) * asked[j]).mean())
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    return critic


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a Lyapunov PPO run folder (one seed)")
    parser.add_argument("--scenarios", type=int, default=64, help="training scenarios")
    parser.add_argument("--held-out", type=int, default=10, help="held-out scenarios")
    parser.add_argument("--kappa", type=float, nargs="+", default=[0.0, 50.0])
    parser.add_argument("--obstacles", action="store_true", help="the critic sees them")
    args = parser.parse_args()
    th.manual_seed(0)
    run = TrainedRun.open_all(args.run)[0]
    model, vec_normalize = run.load_model()
    model.get_vec_normalize_env = lambda: vec_normalize
    env, _ = model._falsifier()
    train = rollouts(model, vec_normalize,
                     sample_scenarios(args.scenarios, 0, "train", env.distribution))
    test = rollouts(model, vec_normalize,
                    sample_scenarios(args.held_out, 0, "eval", env.distribution))
    for kappa in args.kappa:
        critic = fit(model, vec_normalize, train, kappa, args.obstacles)
        rates = [float(np.mean(holds(model, vec_normalize, d, critic, kappa, args.obstacles)
                               [d["where"] == "inside"])) for d in (test, train)]
        print(f"kappa {kappa:g}{', obstacles seen' if args.obstacles else ''}: eq. 7 holds on "
              f"{rates[0]:.3f} of the in-region held-out rollout steps "
              f"({int((test['where'] == 'inside').sum())}), {rates[1]:.3f} on its own training "
              "rollouts")


if __name__ == "__main__":
    main()
