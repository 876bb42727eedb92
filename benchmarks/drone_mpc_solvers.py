"""Solve times of the drone MPC's solvers at horizons 10, 20 and 30, on the same seeded episodes.

Every configuration (solver × QP solver × horizon) is a fresh ``DroneMPCController`` on the
``drone`` env, evaluated by ``safedrl.evaluation.evaluate`` on episodes seeded ``seed``,
``seed + 1``, … (the same initial states for all). Per configuration: the build time (CasADi
graph, and the JIT compilation when on), the solve time's median, p99 and maximum in wall time
(what a control loop waits for) and the thread's CPU time beside it (wall minus CPU is what a
busy machine added), failed and timed-out solves, fallbacks, violations and the mean return.

Target (issue 5): at horizon 20, median solve at most 2 ms and p99 at most 10 ms.
docs/controllers.md has the figures, with the machine they were measured on.

Run::

    python benchmarks/drone_mpc_solvers.py [--episodes 20] [--horizons 10,20,30]
        [--solvers rti/hpipm,rti/qrqp,rti/osqp,sqp/hpipm,sqp/qrqp,sqp/osqp,ipopt]
        [--no-compile]
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any

from controllers.drone_mpc import DroneMPCController
from envs import make_env
from safedrl.evaluation import evaluate

ALL_SOLVERS = ("rti/hpipm", "rti/qrqp", "rti/osqp", "sqp/hpipm", "sqp/qrqp", "sqp/osqp", "ipopt")
TARGET_P50_MS, TARGET_P99_MS, TARGET_HORIZON = 2.0, 10.0, 20


def measure(solver_spec: str, horizon: int, episodes: int, seed: int,
            compiler: str | None) -> dict[str, Any]:
    """One configuration's row."""
    solver, _, qp_solver = solver_spec.partition("/")
    env = make_env("drone")
    start = time.perf_counter()
    controller = DroneMPCController(env.unwrapped, solver=solver, qp_solver=qp_solver or "qrqp",
                                    horizon=horizon, compiler=compiler)
    build_s = time.perf_counter() - start
    result = evaluate(controller, env, episodes, seed, name=solver_spec, env_name="drone")
    env.close()
    summary = result.summary()
    return {"solver": solver_spec, "horizon": horizon, "build_s": build_s, **summary}


def _row(r: dict[str, Any]) -> str:
    return (f"| {r['solver']:<9} | {r['horizon']:>2} | {'yes' if r['mpc_compiled'] else 'no':>3} "
            f"| {r['build_s']:5.1f} | {r['solve_ms_p50']:6.2f} | {r['solve_ms_p99']:6.2f} "
            f"| {r['solve_ms_max']:6.1f} | {r['solve_cpu_ms_p50']:6.2f} "
            f"| {r['solve_cpu_ms_p99']:6.2f} | {r['mpc_failed_solves']:>4} "
            f"| {r['mpc_timeouts']:>4} | {r['mpc_fallbacks']:>4} "
            f"| {r['violations']:>2}/{r['episodes']:<3} | {r['return_mean']:7.3f} |")


HEADER = ("| solver    |  N | JIT | build s | p50 ms | p99 ms | max ms | CPU p50 | CPU p99 "
          "| failed | timeouts | fallbacks | violations | return |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--horizons", default="10,20,30")
    parser.add_argument("--solvers", default=",".join(ALL_SOLVERS))
    parser.add_argument("--no-compile", action="store_true", help="CasADi's VM, no JIT")
    args = parser.parse_args()
    horizons = [int(h) for h in args.horizons.split(",")]
    solvers = [s.strip() for s in args.solvers.split(",") if s.strip()]
    compiler = None if args.no_compile else "gcc"
    print(f"{args.episodes} episodes from seed {args.seed}; load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs at the start")
    print(HEADER, flush=True)
    rows = []
    for horizon in horizons:
        for spec in solvers:
            row = measure(spec, horizon, args.episodes, args.seed, compiler)
            rows.append(row)
            print(_row(row), flush=True)
    print(f"load average {os.getloadavg()[0]:.1f} at the end")
    at_target = [r for r in rows if r["horizon"] == TARGET_HORIZON]
    for r in at_target:
        met = r["solve_ms_p50"] <= TARGET_P50_MS and r["solve_ms_p99"] <= TARGET_P99_MS
        print(f"{r['solver']} at N={TARGET_HORIZON}: median {r['solve_ms_p50']:.2f} ms, p99 "
              f"{r['solve_ms_p99']:.2f} ms (target ≤ {TARGET_P50_MS:g} / ≤ {TARGET_P99_MS:g}): "
              f"{'met' if met else 'NOT met'}")


if __name__ == "__main__":
    main()
