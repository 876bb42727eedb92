"""The spread behind the learning tests' margins: each test's run over several seeds and CPU
kernel paths.

One seed's training is chaotic: a different instruction set (oneMKL's AVX-512 branch against
its AVX2 one, say) gives another float path and, a few thousand updates later, another policy.
So a learning test asserts what holds over seeds and kernel paths, and this script measures
that spread. Each (case, kernel path, seed) is one process; results are appended to a JSON-lines
file, so an interrupted campaign resumes where it stopped.

Kernel paths are emulated on one machine by pinning oneMKL's code branch (``MKL_CBWR``); the
default is whatever this CPU dispatches to.

Run::

    python benchmarks/learning_spread.py --seeds 0,1,2 --out spread.jsonl [--cases chance]
    python benchmarks/learning_spread.py --out spread.jsonl --table   # print what was measured
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

PATHS: dict[str, dict[str, str]] = {
    "default": {},
    "mkl-avx2": {"MKL_CBWR": "AVX2", "ATEN_CPU_CAPABILITY": "avx2"},
    "mkl-compatible": {"MKL_CBWR": "COMPATIBLE", "ATEN_CPU_CAPABILITY": "default"},
}

# case: (agent, env, steps, eval_every, overrides) for the runs scored by their evaluations
CURVES: dict[str, tuple[str, str, int, int, dict]] = {
    "cartpole-dqn": ("dqn", "cartpole", 30_000, 2_500, {}),
    "cartpole-ppo": ("ppo", "cartpole", 12_000, 1_000, {}),
    "cartpole-safeguard": ("safeguard", "cartpole", 10_000, 1_000, {}),
    "cartpole-trace": ("trace", "cartpole", 10_000, 1_000, {}),
    "cartpole-trpo": ("trpo", "cartpole", 10_240, 2_048, {}),
    "pendulum-td3": ("td3", "Pendulum-v1", 10_000, 2_500, {"topology": "64,64"}),
    "pendulum-trace": ("trace", "Pendulum-v1", 30_000, 10_000,
                       {"ent_coef": 0.0, "replay_ratio": 8}),
}
CASES = [*CURVES, "chance-safeguard", "chance-ppo", "ledge-safeguard", "ledge-trace"]

CHILD = r"""
import json, sys, tempfile
from pathlib import Path
sys.path.insert(0, str(Path(sys.argv[3]) / "tests"))
from benchmarks.learning_spread import measure
print(json.dumps(measure(sys.argv[1], int(sys.argv[2]))))
"""


def measure(case: str, seed: int) -> dict:
    """Run one case at one seed in this process; the numbers its test asserts on."""
    import tempfile

    from envs import make_env
    from safedrl.app import prepare_run, train
    from safedrl.evaluation import evaluate
    from safedrl.metrics import interactions_to_convergence
    from safedrl.seeding import seed_everything

    tmp = Path(tempfile.mkdtemp())
    if case in CURVES:
        agent, env, steps, every, overrides = CURVES[case]
        spec = prepare_run(agent, env, steps, seed, overrides=overrides, out=tmp / "run",
                           eval_every=every, eval_episodes=10, progress=False,
                           tensorboard=False)
        result = train(spec)
        returns = [m["return_mean"] for m in result.metrics]
        steps_to = (interactions_to_convergence([m["step"] for m in result.metrics], returns,
                                                195.0) if env == "cartpole" else None)
        return {"returns": returns, "steps_to_195": steps_to}
    if case.startswith("chance-"):
        agent = case.split("-", 1)[1]
        spec = prepare_run(agent, "cartpole", 20_000, seed, out=tmp / "run", eval_every=20_000,
                           eval_episodes=1, progress=False, tensorboard=False)
        result = train(spec)
        s = evaluate(result.agent, make_env("cartpole"), 100, seed=5_000).summary()
        return {"violation_rate": s["violation_rate"], "return_mean": s["return_mean"]}
    if case.startswith("ledge-"):
        from toy_envs import Ledge, train_on

        from safedrl.agents.safeguard import Safeguard
        from safedrl.agents.trace import TRACE

        cls, cfg = {"ledge-safeguard": (Safeguard, {"n_steps": 256, "batch_size": 64}),
                    "ledge-trace": (TRACE, {"lagrange_interval": 256})}[case]
        out = {}
        for cap in (100.0, 0.0):
            seed_everything(seed)
            agent = cls(Ledge.observation_space, Ledge.action_space,
                        cls.Config(**cfg, max_multiplier=cap), seed=seed)
            train_on(agent, Ledge(), 10_000, seed=seed)
            s = evaluate(agent, Ledge(), 20, seed=100).summary()
            out[f"cap{cap:g}"] = {"violation_rate": s["violation_rate"],
                                  "return_mean": s["return_mean"]}
        return out
    raise SystemExit(f"unknown case {case!r}; allowed: {', '.join(CASES)}")


def _run(root: Path, case: str, path: str, seed: int) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("MKL_CBWR", "ATEN_CPU_CAPABILITY")}
    env.update(PATHS[path])
    env["PYTHONPATH"] = str(root)
    out = subprocess.run([sys.executable, "-c", CHILD, case, str(seed), str(root)], env=env,
                         capture_output=True, text=True, cwd=root)
    if out.returncode != 0:
        return {"case": case, "path": path, "seed": seed, "error": out.stderr[-400:]}
    return {"case": case, "path": path, "seed": seed,
            **json.loads(out.stdout.strip().splitlines()[-1])}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default=",".join(CASES))
    p.add_argument("--paths", default=",".join(PATHS))
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--out", default="learning_spread.jsonl")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--table", action="store_true", help="only print what --out holds")
    args = p.parse_args()
    out = Path(args.out)
    done = [json.loads(line) for line in out.read_text().splitlines()] if out.exists() else []
    if not args.table:
        have = {(r["case"], r["path"], r["seed"]) for r in done if "error" not in r}
        todo = [(c, k, int(s)) for c in args.cases.split(",") for k in args.paths.split(",")
                for s in args.seeds.split(",") if (c, k, int(s)) not in have]
        root = Path(__file__).resolve().parents[1]
        with ThreadPoolExecutor(args.workers) as pool, out.open("a") as fh:
            for row in pool.map(lambda t: _run(root, *t), todo):
                fh.write(json.dumps(row) + "\n")
                fh.flush()
                print(json.dumps(row), flush=True)
                done.append(row)
    for row in done:
        print(json.dumps(row))


if __name__ == "__main__":
    main()
