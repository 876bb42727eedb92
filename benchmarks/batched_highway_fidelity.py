"""The batched highway against highway-env in distribution: 200 seeded episodes each of the
IDM/MOBIL rule driver and of uniformly random actions, on ``highway`` and ``highway-batched``.

For each decider and each statistic (mean return, episode length, crash rate, violation rate)
it prints both means with their 95 % intervals, and a two-sample Kolmogorov-Smirnov test of the
return and length distributions; it also counts the episodes whose returns agree to 1e-6 (the
engine replays highway-env's seed draw for draw). Results: one JSON line per decider appended to
benchmarks/results/batched_highway_fidelity.jsonl; docs/batched_highway.md quotes them.

    python benchmarks/batched_highway_fidelity.py [--episodes 200] [--continuous]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy import stats

from controllers import make_controller
from envs import make_env
from safedrl.reproducible import kernel_record

OUT = Path("benchmarks/results/batched_highway_fidelity.jsonl")


def episodes(alias: str, decider: str, seeds: range) -> dict[str, list[float]]:
    env = make_env(alias)
    driver = make_controller("rule", env.spec.id, env) if decider == "rule" else None
    out: dict[str, list[float]] = {"return": [], "length": [], "crash": [], "violated": []}
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        total, n, crash, violated, done = 0.0, 0, False, False, False
        while not done:
            action = driver.act(obs) if driver else env.action_space.sample()
            obs, r, te, tr, info = env.step(action)
            total, n = total + r, n + 1
            crash |= "crash" in info["danger"]
            violated |= info["cost"] > 0
            done = te or tr
        for key, value in (("return", total), ("length", n), ("crash", float(crash)),
                           ("violated", float(violated))):
            out[key].append(value)
    return out


def ci95(x: np.ndarray) -> float:
    return float(1.96 * x.std(ddof=1) / np.sqrt(x.size)) if x.size > 1 else float("nan")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--continuous", action="store_true")
    args = parser.parse_args()
    suffix = "-continuous" if args.continuous else ""
    seeds = range(args.episodes)
    for decider in ("rule", "random"):
        start = time.perf_counter()
        he = {k: np.asarray(v) for k, v in episodes(f"highway{suffix}", decider, seeds).items()}
        he_s = time.perf_counter() - start
        start = time.perf_counter()
        en = {k: np.asarray(v) for k, v in
              episodes(f"highway-batched{suffix}", decider, seeds).items()}
        en_s = time.perf_counter() - start
        row = {"decider": decider, "world": f"highway{suffix}", "episodes": args.episodes,
               "same_return_1e-6": int(np.sum(np.abs(he["return"] - en["return"]) <= 1e-6)),
               "highway_env_s": round(he_s, 1), "engine_s": round(en_s, 1)}
        for key in he:
            row[key] = {"highway_env": [float(he[key].mean()), ci95(he[key])],
                        "engine": [float(en[key].mean()), ci95(en[key])]}
        for key in ("return", "length"):
            row[f"ks_{key}_p"] = float(stats.ks_2samp(he[key], en[key]).pvalue)
        kernels = kernel_record()
        row["machine"] = f"{kernels['cpu']} ({kernels['aten_capability']}), numpy {np.__version__}"
        print(json.dumps(row), flush=True)
        OUT.parent.mkdir(parents=True, exist_ok=True)
        with OUT.open("a") as fh:
            fh.write(json.dumps(row) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
