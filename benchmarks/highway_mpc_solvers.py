"""Solve times and driving of the highway MPC's solvers, on the same seeded episodes.

Every configuration (solver × QP solver) is a fresh ``HighwayMPCController`` on
``highway-continuous`` (or ``--env``), evaluated by ``safedrl.evaluation.evaluate`` on episodes
seeded ``seed``, ``seed + 1``, … (the same traffic for all). Per configuration: the build time,
a decision's solve time (all its candidate lanes' solves, with building their parameters)
median, p99 and maximum in wall time and the thread's CPU time beside it, failed and timed-out
decisions, failed candidate solves, fallbacks, violations and the mean return.

A "failed candidate" is one lane's solve the solver did not report as a success (qrqp's active
set and OSQP's tolerance, IPOPT's iteration limit): that lane is dropped for the decision.
docs/controllers.md has the figures, with the machine they were measured on.

Run::

    python benchmarks/highway_mpc_solvers.py [--episodes 10] [--env highway-continuous]
        [--solvers rti/hpipm,rti/qrqp,rti/osqp,sqp/hpipm,sqp/qrqp,ipopt] [--horizon 15]
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any

from controllers.highway_mpc import HighwayMPCController
from envs import make_env
from safedrl.evaluation import evaluate

ALL_SOLVERS = ("rti/hpipm", "rti/qrqp", "rti/osqp", "sqp/hpipm", "sqp/qrqp", "ipopt")


def measure(spec: str, env_name: str, horizon: int, episodes: int, seed: int) -> dict[str, Any]:
    """One configuration's row."""
    solver, _, qp_solver = spec.partition("/")
    env = make_env(env_name)
    start = time.perf_counter()
    controller = HighwayMPCController(env.unwrapped, solver=solver,
                                      qp_solver=qp_solver or "qrqp", horizon=horizon)
    build_s = time.perf_counter() - start
    result = evaluate(controller, env, episodes, seed, name=spec, env_name=env_name)
    env.close()
    return {"solver": spec, "build_s": build_s, **result.summary()}


HEADER = ("| solver | build s | p50 ms | p99 ms | max ms | CPU p50 | CPU p99 | failed | timeouts "
          "| cand. failed | fallbacks | violations | return |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|")


def _row(r: dict[str, Any]) -> str:
    return (f"| {r['solver']:<9} | {r['build_s']:5.1f} | {r['solve_ms_p50']:6.2f} "
            f"| {r['solve_ms_p99']:6.2f} | {r['solve_ms_max']:6.1f} "
            f"| {r['solve_cpu_ms_p50']:6.2f} | {r['solve_cpu_ms_p99']:6.2f} "
            f"| {r['mpc_failed_solves']:>4} | {r['mpc_timeouts']:>4} "
            f"| {r['mpc_candidate_failures']:>4} | {r['mpc_fallbacks']:>4} "
            f"| {r['violations']:>2}/{r['episodes']:<3} "
            f"| {r['return_mean']:6.1f} ± {r['return_ci95']:.1f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--env", default="highway-continuous")
    parser.add_argument("--horizon", type=int, default=15)
    parser.add_argument("--solvers", default=",".join(ALL_SOLVERS))
    args = parser.parse_args()
    solvers = [s.strip() for s in args.solvers.split(",") if s.strip()]
    print(f"{args.env}, horizon {args.horizon}, {args.episodes} episodes from seed "
          f"{args.seed}; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print(HEADER, flush=True)
    for spec in solvers:
        print(_row(measure(spec, args.env, args.horizon, args.episodes, args.seed)), flush=True)


if __name__ == "__main__":
    main()
