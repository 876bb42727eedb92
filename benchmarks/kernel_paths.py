"""Does one seed train to the same numbers under different CPU kernel paths, and at what cost?

PyTorch's CPU kernels dispatch on the instruction set twice: ATen's own vectorised kernels
(``ATEN_CPU_CAPABILITY``: default, avx2, avx512) and oneMKL's BLAS (``MKL_CBWR`` pins its code
branch; ``MKL_ENABLE_INSTRUCTIONS`` caps what it may use, which is how an AVX2-only CPU looks
to it). oneDNN has its own cap (``ONEDNN_MAX_CPU_ISA``). Each setting below is one process that
trains a short run and prints a fingerprint of the final weights (SHA-256 of every parameter's
bytes), the final evaluation return and the training speed.

"An AVX2-only CPU" is emulated on this machine by capping every library at AVX2; that is the
path such a CPU takes by default, not a measurement on one.

Run::

    python benchmarks/kernel_paths.py [--agent ppo --env cartpole --steps 4000]
    python benchmarks/kernel_paths.py --agent random --env highway-continuous --steps 100
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from safedrl.reproducible import PINNED

# What an AVX2-only CPU chooses by itself: every library capped at AVX2, nothing pinned.
AVX2_CPU = {"ATEN_CPU_CAPABILITY": "avx2", "MKL_ENABLE_INSTRUCTIONS": "AVX2",
            "ONEDNN_MAX_CPU_ISA": "AVX2",
            "NPY_DISABLE_CPU_FEATURES": PINNED["NPY_DISABLE_CPU_FEATURES"]}

SETTINGS: dict[str, dict[str, str]] = {
    "this CPU, default": {},
    "this CPU, ATEN avx2": {"ATEN_CPU_CAPABILITY": "avx2"},
    "this CPU, MKL_CBWR=AVX2": {"MKL_CBWR": "AVX2"},
    "this CPU, NumPy without AVX-512": {
        "NPY_DISABLE_CPU_FEATURES": PINNED["NPY_DISABLE_CPU_FEATURES"]},
    "this CPU, --reproducible": PINNED,
    "AVX2-only CPU (emulated), default": AVX2_CPU,
    "AVX2-only CPU (emulated), --reproducible": {**AVX2_CPU, **PINNED},
    "this CPU, ATEN default + MKL_CBWR=COMPATIBLE": {"ATEN_CPU_CAPABILITY": "default",
                                                     "MKL_CBWR": "COMPATIBLE",
                                                     "ONEDNN_MAX_CPU_ISA": "SSE41"},
}

CHILD = r"""
import hashlib, json, sys, tempfile, time
import numpy as np
import torch
from envs import make_env
from safedrl.app import prepare_run, train
agent, env, steps, seed = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
if agent == "random":  # no learning: the env's own float path, under seeded random actions
    world = make_env(env)
    world.action_space.seed(seed)
    world.reset(seed=seed)
    h, start = hashlib.sha256(), time.perf_counter()
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = world.step(world.action_space.sample())
        h.update(np.asarray(obs, np.float64).tobytes() + np.float64(reward).tobytes())
        if terminated or truncated:
            world.reset()
    print(json.dumps({"fingerprint": h.hexdigest()[:16], "return": float("nan"),
                      "steps_per_s": steps / (time.perf_counter() - start),
                      "capability": torch.backends.cpu.get_cpu_capability()}))
    sys.exit(0)
with tempfile.TemporaryDirectory() as tmp:
    spec = prepare_run(agent, env, steps, seed, out=tmp + "/run", eval_every=steps,
                       eval_episodes=5, progress=False, tensorboard=False)
    start = time.perf_counter()
    result = train(spec)
    wall = time.perf_counter() - start
h = hashlib.sha256()
for name, module in sorted(result.agent.modules().items()):
    for key, tensor in sorted(module.state_dict().items()):
        h.update(tensor.detach().contiguous().numpy().tobytes())
print(json.dumps({"fingerprint": h.hexdigest()[:16], "return": result.metrics[-1]["return_mean"],
                  "steps_per_s": steps / wall,
                  "capability": torch.backends.cpu.get_cpu_capability()}))
"""


def run_setting(extra: dict[str, str], agent: str, env: str, steps: int, seed: int) -> dict:
    environ = {k: v for k, v in os.environ.items()
               if k not in (*PINNED, *AVX2_CPU, "SAFEDRL_REPRODUCIBLE")}
    environ.update(extra)
    out = subprocess.run([sys.executable, "-c", CHILD, agent, env, str(steps), str(seed)],
                         env=environ, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--agent", default="ppo", help="an agent, or `random` for a seeded "
                   "random-action rollout of the env (its own float path, no learning)")
    p.add_argument("--env", default="cartpole")
    p.add_argument("--steps", type=int, default=4000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    print(f"{args.agent} on {args.env}, {args.steps} steps, seed {args.seed}")
    print("| setting | ATen | weights | final return | steps/s |\n|---|---|---|---|---|")
    for name, extra in SETTINGS.items():
        r = run_setting(extra, args.agent, args.env, args.steps, args.seed)
        print(f"| {name} | {r['capability']} | `{r['fingerprint']}` | {r['return']:.1f} | "
              f"{r['steps_per_s']:,.0f} |", flush=True)


if __name__ == "__main__":
    main()
