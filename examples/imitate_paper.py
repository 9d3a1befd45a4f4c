"""Imitate the paper's law with a small learned policy, then fly the policy like any controller.

    python examples/imitate_paper.py [--scenario ring20] [--steps 9000] [--every 3]
        [--dagger 3] [--out runs/imitation]

1. Demonstrations: the paper protocol flies ``--steps`` control steps of the scenario in
   the PettingZoo environment (``testbed.env.parallel_env``); every ``--every``-th step
   each UAV's observation and the protocol's action (clipped to the action box, as the
   environment clips a policy's) are kept.
2. The policy: a linear map of a few features of the observation (the observation itself,
   a constant, and for each neighbour / obstacle slot its unit direction times exp(-gap /
   s) at two scales s), fitted to the demonstrations by least squares (``numpy.linalg.
   lstsq``). Then ``--dagger`` rounds: the policy flies, the law labels the states it
   reaches (clipped to the largest |u| of the law's own flight), and the policy is fitted
   again to all samples so far.
3. The flight: the weights go to ``OUT/policy.npz``, and ``testbed run`` flies the
   scenario with ``--set controller.name="imitate_paper:factory" --set
   controller.params.weights=".../policy.npz"`` (as ``[controller]`` and
   ``[controller.params]`` in a scenario file, with this directory on PYTHONPATH) next to
   the paper's own run; the two summaries are printed side by side.

``factory`` below is the controller factory: ``testbed.env.policy_controller`` makes the
fitted policy a controller of the project's contract.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from testbed.fast import make_controller
from testbed.env import OBSTACLE_FEATURES, UAV_FEATURES, parallel_env, policy_controller, resolve

SCALES = (2.0, 8.0)  # [m] of the proximity features


def features(obs: np.ndarray, k_uavs: int, k_obstacles: int) -> np.ndarray:
    """(B, F) features of (B, size) observations: the observation, 1, and for each
    neighbour and obstacle slot present * (d / |d|) * exp(-gap / s) for each scale s
    (d: its relative position, gap = |d| - its radius)."""
    b = len(obs)
    end = 4 + UAV_FEATURES * k_uavs
    prox = []
    for part, f in ((obs[:, 4:end], UAV_FEATURES), (obs[:, end:], OBSTACLE_FEATURES)):
        slots = part.reshape(b, -1, f)
        d = slots[:, :, 0:2]
        dist = np.sqrt((d * d).sum(axis=2))
        present = slots[:, :, f - 1] > 0.0
        unit = np.where(present[:, :, None], d / np.where(dist > 0.0, dist, 1.0)[:, :, None],
                        0.0)
        gap = np.maximum(dist - slots[:, :, f - 2], 0.0)
        prox += [(unit * np.exp(-gap / s)[:, :, None]).reshape(b, -1) for s in SCALES]
    return np.concatenate([obs, np.ones((b, 1))] + prox, axis=1)


class LinearPolicy:
    """u = features(obs) @ W, on the batch of every UAV's observation."""

    def __init__(self, weights: np.ndarray, k_uavs: int, k_obstacles: int):
        self.w, self.k = np.asarray(weights, dtype=float), (int(k_uavs), int(k_obstacles))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return features(obs, *self.k) @ self.w


def factory(scenario, weights: str, clip_actions: bool = True):
    """The controller factory named in the scenario: ``[controller] name =
    "imitate_paper:factory"``, ``[controller.params] weights = "policy.npz"``."""
    data = np.load(weights)
    k_uavs, k_obstacles = int(data["k_uavs"]), int(data["k_obstacles"])
    policy = LinearPolicy(data["w"], k_uavs, k_obstacles)
    return policy_controller(policy, k_uavs=k_uavs, k_obstacles=k_obstacles,
                             sensing_range=float(data["sensing_range"]), batched=True,
                             clip_actions=clip_actions)(scenario)


def demonstrations(scenario: str, steps: int, every: int, observer_opts: dict, policy=None):
    """(observations (M, size), the protocol's actions (M, 2), clipped to the action box)
    along a flight of ``steps`` control steps flown by the protocol itself (policy None)
    or by ``policy`` (the protocol then only labels the states the policy reaches)."""
    env = parallel_env(scenario, overrides=[f"duration={steps * resolve(scenario).dt:.9g}"],
                       **observer_opts)
    ctrl = make_controller(env.scenario)
    bound = np.repeat(env.bounds, 2).reshape(-1, 2)
    agents = env.possible_agents
    obs, _ = env.reset()
    X, Y, k = [], [], 0
    while env.agents:
        o = np.array([obs[a] for a in agents])
        u = ctrl(env.swarm_state, env.time).u
        if k % every == 0:
            X.append(o)
            Y.append(np.clip(u, -bound, bound))
        act = u if policy is None else policy(o)
        obs, *_ = env.step({a: act[i] for i, a in enumerate(agents)})
        k += 1
    return np.concatenate(X), np.concatenate(Y), len(env.ledger)


def fit(X: np.ndarray, Y: np.ndarray, k: tuple) -> tuple[np.ndarray, float]:
    """Least-squares weights of features(X, *k) -> Y and the fit's R^2."""
    F = features(X, *k)
    w, *_ = np.linalg.lstsq(F, Y, rcond=None)
    r2 = 1.0 - float(((Y - F @ w) ** 2).sum() / ((Y - Y.mean(axis=0)) ** 2).sum())
    return w, r2


def fly(scenario: str, out: Path, *extra: str) -> dict:
    """``testbed run`` of a scenario (and ``extra`` arguments), with this directory on the
    module path (so that ``imitate_paper:factory`` imports); its summary."""
    from testbed.cli import main as testbed

    here = str(Path(__file__).resolve().parent)
    if here not in sys.path:
        sys.path.insert(0, here)
    args = ["run", scenario, "--out", str(out), "--force", "--quiet", "--no-record", *extra]
    code = testbed(args)
    if code not in (0, 1):
        raise SystemExit(f"testbed {' '.join(args)}: exit {code}")
    return json.loads((out / "summary.json").read_text())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="ring20", help="bundled name or path")
    ap.add_argument("--steps", type=int, default=9000, help="demonstration steps")
    ap.add_argument("--every", type=int, default=3, help="keep every this many steps")
    ap.add_argument("--dagger", type=int, default=3, help="rounds in which the policy "
                    "flies and the protocol labels the states it reaches")
    ap.add_argument("--fly-duration", type=float, help="fly this long [s] (default: the "
                    "scenario's duration)")
    ap.add_argument("--k-uavs", type=int, default=4)
    ap.add_argument("--k-obstacles", type=int, default=2)
    ap.add_argument("--sensing-range", type=float, default=30.0)
    ap.add_argument("--out", default="runs/imitation")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    opts = {"k_uavs": args.k_uavs, "k_obstacles": args.k_obstacles,
            "sensing_range": args.sensing_range}

    t0 = time.perf_counter()
    k_slots = (args.k_uavs, args.k_obstacles)
    X, Y, _ = demonstrations(args.scenario, args.steps, args.every, opts)
    # the labels of later rounds clipped to what the law commands on its own flight: far
    # from it (a UAV about to hit another) it commands far more, which would swamp the fit
    cap = float(np.abs(Y).max())
    w, r2 = fit(X, Y, k_slots)
    print(f"demonstrations: {len(X)} (UAV, step) samples from {args.steps} steps of the "
          f"protocol on {args.scenario}; least squares on {len(w)} features: R^2 = {r2:.3f}")
    for i in range(args.dagger):  # the policy flies, the protocol labels what it reaches
        Xi, Yi, contacts = demonstrations(args.scenario, args.steps, args.every, opts,
                                          LinearPolicy(w, *k_slots))
        X, Y = np.concatenate((X, Xi)), np.concatenate((Y, np.clip(Yi, -cap, cap)))
        w, r2 = fit(X, Y, k_slots)
        print(f"  round {i + 1}: the policy flew {args.steps} steps ({contacts} contacts); "
              f"{len(X)} samples, R^2 = {r2:.3f}")
    print(f"  fitted in {time.perf_counter() - t0:.1f} s")
    weights = (out / "policy.npz").resolve()
    np.savez(weights, w=w, sensing_range=args.sensing_range, k_uavs=args.k_uavs,
             k_obstacles=args.k_obstacles)

    sets = [] if args.fly_duration is None else ["--set", f"duration={args.fly_duration:g}"]
    rows = {"paper": fly(args.scenario, out / "paper", *sets),
            "imitation": fly(args.scenario, out / "imitation", *sets,
                             "--set", 'controller.name="imitate_paper:factory"',
                             "--set", f"controller.params.weights={json.dumps(str(weights))}")}
    keys = ("completed", "contacts", "min_separation", "min_clearance",
            "formation_error_final", "goal_distance_final", "goal_reached")
    print(f"  {'':<24}{'paper':>24}{'imitation':>24}")
    for key in keys:
        print(f"  {key:<24}" + "".join(f"{_short(rows[r].get(key)):>24}" for r in rows))
    print(f"  outputs: {out}/paper, {out}/imitation")
    return 0


def _short(v) -> str:
    if isinstance(v, dict):
        return "/".join(str(x) for x in v.values())
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


if __name__ == "__main__":
    sys.exit(main())
