"""Steps per second of safedrl's highway-env worlds against highway-env's own envs, same config.

For each of our eight driving worlds, highway-env's scenario is made with exactly our resolved
config (``gym.make(<highway-env id>, config=ours.unwrapped.config)``), both behind gymnasium's
usual ``make`` wrappers, and the two are stepped in lockstep: the same seed, the same random
actions, both reset when ours ends an episode. Each call is timed on its own, alternating
between the two, so that the load of a shared machine falls on both alike. The overhead is
ours' seconds per step over highway-env's, minus one; resets are counted in both.

highway-env 1.12.1's merge and roundabout cannot run a continuous action at all (their reward
asks ``action in [0, 2]`` of an array, which raises, already in ``reset``); for those two the
peer is highway-env's class with that one line fixed as ours fixes it, marked ``raw*``.

Run::

    python benchmarks/highway_speed.py              # 5 s of our stepping per env
    python benchmarks/highway_speed.py --seconds 20 --json out.json
"""

from __future__ import annotations

import argparse
import copy
import json
import time
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
from highway_env.envs.merge_env import MergeEnv
from highway_env.envs.roundabout_env import RoundaboutEnv

from envs import make_env

# our alias → the highway-env id it is built on
PEERS = {
    "highway": "highway-fast-v0",
    "highway-continuous": "highway-fast-v0",
    "merge": "merge-v0",
    "merge-continuous": "safedrl-bench/merge-array-fix-v0",
    "intersection": "intersection-v0",
    "intersection-continuous": "intersection-v0",
    "roundabout": "roundabout-v0",
    "roundabout-continuous": "safedrl-bench/roundabout-array-fix-v0",
}
SEED = 0


class _MergeArrayFix(MergeEnv):
    def _rewards(self, action):
        return super()._rewards(None if isinstance(action, np.ndarray) else action)


class _RoundaboutArrayFix(RoundaboutEnv):
    def _rewards(self, action):
        return super()._rewards(None if isinstance(action, np.ndarray) else action)


def _register_fixed_peers() -> None:
    for env_id, cls in (("safedrl-bench/merge-array-fix-v0", _MergeArrayFix),
                        ("safedrl-bench/roundabout-array-fix-v0", _RoundaboutArrayFix)):
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=cls)


def _timed(clock, fn, *args, **kwargs) -> tuple[Any, float]:
    t0 = clock()
    out = fn(*args, **kwargs)
    return out, clock() - t0


def measure_one(alias: str, seconds: float = 5.0) -> dict[str, Any]:
    """Lockstep timing of our ``alias`` and its highway-env peer for ``seconds`` of ours."""
    ours = make_env(alias)
    peer_id = PEERS[alias]
    peer = gym.make(peer_id, config=copy.deepcopy(ours.unwrapped.config))
    space = ours.action_space
    space.seed(SEED)
    clock = time.perf_counter
    t_ours = t_peer = 0.0
    steps = episodes = 0
    seed = SEED
    (_, dt), (_, dp) = _timed(clock, ours.reset, seed=seed), _timed(clock, peer.reset, seed=seed)
    t_ours, t_peer = t_ours + dt, t_peer + dp
    peer_done = False
    while t_ours < seconds:
        action = space.sample()
        (_, _, term, trunc, _), dt = _timed(clock, ours.step, action)
        t_ours += dt
        if peer_done:  # highway-env ended first (its rules differ a little): keep its work going
            _, dp = _timed(clock, peer.reset, seed=seed)
            t_peer += dp
            peer_done = False
        (_, _, p_term, p_trunc, _), dp = _timed(clock, peer.step, action)
        t_peer += dp
        peer_done = p_term or p_trunc
        steps += 1
        if term or trunc:
            episodes += 1
            seed += 1
            _, dt = _timed(clock, ours.reset, seed=seed)
            _, dp = _timed(clock, peer.reset, seed=seed)
            t_ours, t_peer = t_ours + dt, t_peer + dp
            peer_done = False
    ours.close()
    peer.close()
    return {"env": alias, "peer": peer_id if "bench" not in peer_id else f"{peer_id} (raw*)",
            "steps": steps, "episodes": episodes, "ours_steps_s": steps / t_ours,
            "peer_steps_s": steps / t_peer, "overhead": t_ours / t_peer - 1.0}


def measure(seconds: float = 5.0) -> list[dict[str, Any]]:
    """One row per world: steps/s of ours and of highway-env, and ours' overhead."""
    _register_fixed_peers()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium's env-checker chatter on highway-env's spaces
        return [measure_one(alias, seconds) for alias in PEERS]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=5.0, help="seconds of our stepping per env")
    p.add_argument("--json", help="also write the rows to this JSON file")
    args = p.parse_args(argv)
    rows = measure(args.seconds)
    print(f"{'env':<24} {'ours steps/s':>12} {'highway-env':>12} {'overhead':>9}  "
          f"{'steps':>6} {'episodes':>8}  peer")
    for r in rows:
        print(f"{r['env']:<24} {r['ours_steps_s']:>12.1f} {r['peer_steps_s']:>12.1f} "
              f"{100 * r['overhead']:>8.1f}%  {r['steps']:>6} {r['episodes']:>8}  {r['peer']}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
