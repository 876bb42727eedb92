"""Steps/s of every safedrl world next to the raw engine it is built on, in one run.

Collects the three per-world benchmarks into one table:

- ``drone``: the env with random actions against bare PyBullet stepping of the same airframe
  (``benchmarks/drone_speed.py``; target ≥ 5,000 control steps/s);
- ``arm``: the env against bare PyBullet stepping of the same arm (``benchmarks/arm_speed.py``);
- the highway scenarios: our wrappers against highway-env's own env with the same config
  (``benchmarks/highway_speed.py``; target: at most 5 % overhead).

Run::

    python benchmarks/env_speed.py [--seconds 3] [--only drone,arm,highway]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import arm_speed  # noqa: E402
import drone_speed  # noqa: E402
import highway_speed  # noqa: E402


def _drone(seconds: float) -> list[dict]:
    ours, bare = drone_speed.measure(seconds)
    return [{"env": "drone", "variant": "random actions", "ours": ours["steps_per_s"],
             "raw": bare["steps_per_s"], "raw_engine": "bare PyBullet",
             "target": f"≥ {drone_speed.TARGET_STEPS_PER_S:,.0f} steps/s: "
                       + ("met" if ours["meets_target"] else "NOT met")}]


def _arm(seconds: float) -> list[dict]:
    rows = arm_speed.measure(seconds)
    out = []
    for bare, ours in zip(rows[::2], rows[1::2], strict=True):
        out.append({"env": "arm", "variant": f"{ours['n_links']} links, {ours['action_mode']}",
                    "ours": ours["steps_per_s"], "raw": bare["steps_per_s"],
                    "raw_engine": "bare PyBullet", "target": ""})
    return out


def _highway(seconds: float) -> list[dict]:
    out = []
    for r in highway_speed.measure(seconds):
        out.append({"env": r["env"], "variant": "random actions", "ours": r["ours_steps_s"],
                    "raw": r["peer_steps_s"], "raw_engine": "highway-env",
                    "target": "≤ 5 % overhead: "
                              + ("met" if r["overhead"] <= 0.05 else "NOT met")})
    return out


GROUPS = {"drone": _drone, "arm": _arm, "highway": _highway}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="wall time per measurement")
    parser.add_argument("--only", default=",".join(GROUPS), help="comma-separated subset")
    args = parser.parse_args()
    wanted = [g.strip() for g in args.only.split(",") if g.strip()]
    unknown = set(wanted) - set(GROUPS)
    if unknown:
        parser.error(f"unknown group(s) {', '.join(sorted(unknown))}; allowed: "
                     f"{', '.join(GROUPS)}")
    rows = [row for g in wanted for row in GROUPS[g](args.seconds)]
    print(f"{'env':<24} {'variant':<20} {'ours steps/s':>12} {'raw steps/s':>12} "
          f"{'ours/raw':>8}  raw engine      target")
    for r in rows:
        print(f"{r['env']:<24} {r['variant']:<20} {r['ours']:>12,.1f} {r['raw']:>12,.1f} "
              f"{r['ours'] / r['raw']:>8.3f}  {r['raw_engine']:<15} {r['target']}")


if __name__ == "__main__":
    main()
