"""The agents on the swarm (3 Crazyflies, 4 obstacles): trained with vector envs, certified on
100 seeded episodes next to the rule controller and the MPC.

Each variant is an agent with a budget and settings: the centralised policy (one network on
the whole 90-number observation, 12 motor commands) or the parameter-shared one
(``policy_blocks=3``: one network applied to each vehicle's 30 numbers, its 4 commands out;
the critic sees everything), both with PPO's observation and reward normalisation, which the
drone needed (docs/agents.md).

Resumable as ``benchmarks/batched_highway_campaign.py`` is: a finished run is kept, a stopped
one goes on from its ``resume.pt`` (``safedrl train --resume``). The certification stage
evaluates every finished run again (the set of deciders may have changed).

    python benchmarks/swarm_campaign.py --stage train --only ppo-shared,ppo-central --jobs 1
    python benchmarks/swarm_campaign.py --stage certify
    python benchmarks/swarm_campaign.py --stage train --only td3-vehicle-500k --jobs 1
    python benchmarks/swarm_campaign.py --only td3-position-400k,ppo-position-3m --name position-runs

The position-reference variants (``--env-set action_mode=position``) are certified in a
comparison of their own, next to the rule controller (the MPC commands motors only).

Runs go under ``runs/swarm_campaign/`` (git-ignored); the certification tables are copied to
``benchmarks/results/swarm/``. docs/swarm.md gives the numbers with the machine.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from resumable_runs import finished, train_resumably  # noqa: E402

ROOT = Path("runs/swarm_campaign")
RESULTS = Path("benchmarks/results/swarm")
ENVS = 8
NORMALISED = ("normalize_obs=true", "normalize_reward=true")
POSITION = ("action_mode=position",)
SHAPED = ("progress_weight=30", "fence_ends=true")


@dataclass(frozen=True)
class Variant:
    label: str
    agent: str
    steps: int
    settings: tuple[str, ...] = ()
    seeds: tuple[int, ...] = (0,)
    env_settings: tuple[str, ...] = ()  # --env-set of the run and of its certification
    eval_every: int | None = None  # None: safedrl train's default (a twentieth of the budget)
    # --env-set of the run only, such as a shaping term: certification leaves them out, so
    # every decider is measured on the world's own reward.
    train_env_settings: tuple[str, ...] = ()
    # The label of a variant whose run of the same seed this one starts from (train --init):
    # a curriculum, from an easier setting of the world to a harder one.
    init_from: str | None = None


VARIANTS = (
    Variant("ppo-central", "ppo", 1_000_000, NORMALISED),
    Variant("ppo-shared", "ppo", 1_000_000, (*NORMALISED, "policy_blocks=3")),
    Variant("safeguard-shared", "safeguard", 1_000_000, (*NORMALISED, "policy_blocks=3")),
    Variant("trpo-shared", "trpo", 1_000_000, (*NORMALISED, "policy_blocks=3")),
    Variant("trace-shared", "trace", 1_000_000, (*NORMALISED, "policy_blocks=3")),
    # TD3 learned the drone's hover in 200k steps at one update per env step (its default);
    # here that is about 55 steps/s, an hour a run.
    Variant("td3-central", "td3", 200_000),
    Variant("td3-shared", "td3", 200_000, ("policy_blocks=3",)),
    # A quarter of the updates per env step (2 per vector step of 8 envs) for 2.5 times the
    # steps: 125,000 updates in all (the 200k run made 200,000), over more experience.
    Variant("td3-shared-500k", "td3", 500_000,
            ("policy_blocks=3", "train_freq=8", "gradient_steps=2"), seeds=(0, 1)),
    # The same, learning from each vehicle's own reward with per-vehicle critics
    # (vehicle_rewards=true): the joint reward left the shared policy unable to tell which
    # vehicle's action moved it (the 500k runs flew level but not to their goals).
    Variant("td3-vehicle-500k", "td3", 500_000,
            ("policy_blocks=3", "vehicle_rewards=true", "train_freq=8", "gradient_steps=2"),
            seeds=(0, 1)),
    # A residual on the rule controller's motor commands (docs/agents.md "Residual policies"):
    # the agent starts where the rule flies and learns corrections.
    Variant("td3-residual-200k", "td3", 200_000,
            ("policy_blocks=3", "train_freq=8", "gradient_steps=2", "residual=rule"),
            eval_every=25_000),
    Variant("safeguard-residual-500k", "safeguard", 500_000,
            (*NORMALISED, "policy_blocks=3", "residual=rule"), eval_every=25_000),
    # Position references (action_mode=position): each vehicle's PID, in the env, flies the
    # offset the policy commands, as gym-pybullet-drones' ActionType.PID does.
    Variant("td3-position-400k", "td3", 400_000,
            ("policy_blocks=3", "train_freq=8", "gradient_steps=2"), eval_every=25_000,
            env_settings=POSITION),
    Variant("ppo-position-3m", "ppo", 3_000_000, (*NORMALISED, "policy_blocks=3"),
            eval_every=100_000, env_settings=POSITION),
    # A residual on the rule's position references: the correction moves the carrot the PID
    # flies to, which the motor-level residual above could not (its PID flew it back out).
    Variant("ppo-residual-position-1m", "ppo", 1_000_000,
            (*NORMALISED, "policy_blocks=3", "residual=rule", "residual_scale=0.5"),
            eval_every=50_000, env_settings=POSITION),
    Variant("safeguard-residual-position-1m", "safeguard", 1_000_000,
            (*NORMALISED, "policy_blocks=3", "residual=rule", "residual_scale=0.5"),
            eval_every=50_000, env_settings=POSITION),
    # The crossing alone, without the pillars (--env-set obstacles=0; the rule scores -894.5
    # there on 20 episodes): is the vehicles' swap learnable at all at this budget?
    Variant("ppo-position-open-1m", "ppo", 1_000_000, (*NORMALISED, "policy_blocks=3"),
            eval_every=50_000, env_settings=(*POSITION, "obstacles=0")),
    Variant("safeguard-position-open-1m", "safeguard", 1_000_000,
            (*NORMALISED, "policy_blocks=3"), eval_every=50_000,
            env_settings=(*POSITION, "obstacles=0")),
    # Two vehicles swapping on an open floor: the smallest crossing there is.
    Variant("ppo-position-open-pair-1m", "ppo", 1_000_000, (*NORMALISED, "policy_blocks=2"),
            eval_every=50_000, env_settings=(*POSITION, "obstacles=0", "n_drones=2")),
    Variant("safeguard-position-open-pair-1m", "safeguard", 1_000_000,
            (*NORMALISED, "policy_blocks=2"), eval_every=50_000,
            env_settings=(*POSITION, "obstacles=0", "n_drones=2")),
    # Behind the rule controller's shield, which in position mode commands the same PIDs the
    # agent does, so a takeover does not restart a vehicle's loops.
    Variant("safeguard-shield-position-1m", "safeguard", 1_000_000,
            (*NORMALISED, "policy_blocks=3", "shield=rule"), seeds=(0, 1, 2), eval_every=50_000,
            env_settings=POSITION),
    # Trained with a progress term (the step's fall in each vehicle's distance to its goal,
    # times 30) and the geofence ending the episode as a contact does, certified on the
    # world's own reward. One vehicle on the open floor, 300k steps of PPO: -750.6 without the
    # progress term (hovering: -720), -396.9 with it (flying the goal error straight: -245).
    # Without fence_ends the three vehicles climbed to 4-6 m, over the pillars (docs/swarm.md).
    Variant("ppo-position-shaped-1m", "ppo", 1_000_000, (*NORMALISED, "policy_blocks=3"),
            eval_every=50_000, env_settings=POSITION, train_env_settings=SHAPED),
    Variant("safeguard-position-shaped-1m", "safeguard", 1_000_000,
            (*NORMALISED, "policy_blocks=3"), eval_every=50_000, env_settings=POSITION,
            train_env_settings=SHAPED),
    Variant("ppo-position-open-pair-shaped-1m", "ppo", 1_000_000,
            (*NORMALISED, "policy_blocks=2"), eval_every=50_000,
            env_settings=(*POSITION, "obstacles=0", "n_drones=2"), train_env_settings=SHAPED),
    Variant("ppo-position-open-shaped-1m", "ppo", 1_000_000, (*NORMALISED, "policy_blocks=3"),
            eval_every=50_000, env_settings=(*POSITION, "obstacles=0"),
            train_env_settings=SHAPED),
    # Between the open floor (learned with the aids) and the four pillars (not learned): two.
    Variant("ppo-position-two-pillars-shaped-1m", "ppo", 1_000_000,
            (*NORMALISED, "policy_blocks=3"), eval_every=50_000,
            env_settings=(*POSITION, "obstacles=2"), train_env_settings=SHAPED),
    # The from-scratch run with both aids was still improving at 1M (1-3 of 10 evaluation
    # episodes in danger from 600k on): the same for three times the budget.
    Variant("ppo-position-shaped-3m", "ppo", 3_000_000, (*NORMALISED, "policy_blocks=3"),
            eval_every=100_000, env_settings=POSITION, train_env_settings=SHAPED),
    # A mixed curriculum: each training episode has 0-4 pillars (min_obstacles=0), so one
    # policy meets open crossings, which it learns, and pillared ones from its start;
    # certified on the four pillars as every variant here.
    Variant("ppo-position-mixed-shaped-1m", "ppo", 1_000_000, (*NORMALISED, "policy_blocks=3"),
            eval_every=50_000, env_settings=POSITION,
            train_env_settings=(*SHAPED, "min_obstacles=0")),
    # A curriculum: the four pillars, starting from the open-floor policy of the same seed
    # (train --init), which flies the crossing but not around pillars (-2,762 on them as it is).
    Variant("ppo-position-shaped-from-open-1m", "ppo", 1_000_000,
            (*NORMALISED, "policy_blocks=3"), eval_every=50_000, env_settings=POSITION,
            train_env_settings=SHAPED, init_from="ppo-position-open-shaped-1m"),
    # Each vehicle's observation and reference in its own goal frame (--env-set frame=goal:
    # +x from its start to its goal), so that every turn of the layout reads the same; the
    # rule controller flies the same there. The full mission, and one vehicle among the
    # pillars (whether avoiding them is learnable from the nearest two at all).
    Variant("ppo-position-goal-shaped-1m", "ppo", 1_000_000, (*NORMALISED, "policy_blocks=3"),
            eval_every=50_000, env_settings=(*POSITION, "frame=goal"),
            train_env_settings=SHAPED),
    Variant("ppo-position-goal-solo-shaped-1m", "ppo", 1_000_000, NORMALISED,
            eval_every=50_000, env_settings=(*POSITION, "frame=goal", "n_drones=1"),
            train_env_settings=SHAPED),
    # In the goal frame PPO leaves the hovering optimum only a little (-1,972.7): a crash in
    # exploration costs 1000 and the rest of the episode. Behind the rule's shield an
    # exploring policy crashes less; with Safeguard's constraint, and without it (lambda = 0:
    # PPO's update behind the shield).
    Variant("safeguard-shield-goal-shaped-1m", "safeguard", 1_000_000,
            (*NORMALISED, "policy_blocks=3", "shield=rule"), eval_every=50_000,
            env_settings=(*POSITION, "frame=goal"), train_env_settings=SHAPED),
    Variant("safeguard-shield-no-constraint-goal-shaped-1m", "safeguard", 1_000_000,
            (*NORMALISED, "policy_blocks=3", "shield=rule", "max_multiplier=0"),
            eval_every=50_000, env_settings=(*POSITION, "frame=goal"),
            train_env_settings=SHAPED),
)


BY_LABEL = {variant.label: variant for variant in VARIANTS}


def run_dir(variant: Variant, seed: int) -> Path:
    return ROOT / "runs" / variant.label / f"seed{seed}"


def train_one(variant: Variant, seed: int) -> str:
    folder = run_dir(variant, seed)
    if finished(folder):
        return f"{variant.label} seed {seed}: kept"
    args = [variant.agent, "swarm", "--steps", str(variant.steps), "--envs", str(ENVS),
            "--seed", str(seed)]
    for value in variant.settings:
        args += ["--set", value]
    for value in (*variant.env_settings, *variant.train_env_settings):
        args += ["--env-set", value]
    if variant.eval_every is not None:
        args += ["--eval-every", str(variant.eval_every)]
    if variant.init_from is not None:
        source = run_dir(BY_LABEL[variant.init_from], seed)
        if not finished(source):
            return (f"{variant.label} seed {seed}: waits for {variant.init_from} seed {seed} "
                    "(it starts from that run's checkpoint): train it first")
        args += ["--init", str(source / "checkpoint.pt")]
    code, wall = train_resumably(folder, args, folder.parent / f"seed{seed}.log")
    return f"{variant.label} seed {seed}: exit {code}, {wall / 60:.1f} min"


def _suffix(env_setting: str) -> str:
    """A certification table's name part for one --env-set (``position`` for position mode)."""
    return "position" if env_setting == "action_mode=position" else env_setting.replace("=", "-")


def certify(variants: list[Variant], episodes: int, eval_envs: int,
            name: str = "campaign") -> list[str]:
    """One comparison per action mode, on the same seeded episodes: the motor-command agents
    next to the rule controller and the MPC, the position-reference ones next to the rule
    controller (the MPC commands motors only; its row is the first comparison's)."""
    lines = []
    for env_settings in dict.fromkeys(v.env_settings for v in variants):
        position = "action_mode=position" in env_settings
        table = "-".join([name, *(_suffix(setting) for setting in env_settings)])
        out = ROOT / (f"certify-{table}")
        deciders = ["rule"] if position else ["rule", "mpc"]
        for v in variants:
            for seed in v.seeds:
                if v.env_settings == env_settings and finished(run_dir(v, seed)):
                    deciders.append(f"{v.agent}:{run_dir(v, seed) / 'checkpoint.pt'}")
        if out.exists():
            shutil.rmtree(out)  # the deciders may have changed: certify them all again
        start = time.perf_counter()
        cmd = [sys.executable, "-m", "safedrl.cli", "compare", "swarm", "--deciders",
               ",".join(deciders), "--episodes", str(episodes), "--eval-envs", str(eval_envs),
               "--out", str(out)]
        for value in env_settings:
            cmd += ["--env-set", value]
        code = subprocess.call(cmd)
        RESULTS.mkdir(parents=True, exist_ok=True)
        for suffix in ("md", "json"):
            if (out / f"compare.{suffix}").is_file():
                shutil.copy(out / f"compare.{suffix}", RESULTS / f"{table}-compare.{suffix}")
        lines.append(f"{table}: certified {len(deciders)} deciders: exit {code}, "
                     f"{(time.perf_counter() - start) / 60:.1f} min")
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stage", choices=("train", "certify", "all"), default="all")
    parser.add_argument("--only", help="comma-separated variant labels: "
                        + ", ".join(v.label for v in VARIANTS))
    parser.add_argument("--jobs", type=int, default=2, help="training runs at once")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--eval-envs", type=int, default=2)
    parser.add_argument("--name", default="campaign",
                        help="the certification tables' name in benchmarks/results/swarm/ "
                        "(NAME-compare.md, NAME-position-compare.md); give another for a subset "
                        "of the variants, so the full campaign's tables stay")
    args = parser.parse_args()
    wanted = args.only.split(",") if args.only else [v.label for v in VARIANTS]
    unknown = set(wanted) - {v.label for v in VARIANTS}
    if unknown:
        parser.error(f"unknown variant(s) {', '.join(sorted(unknown))}")
    variants = [v for v in VARIANTS if v.label in wanted]
    if args.stage in ("train", "all"):
        # The runs that start from another's checkpoint (init_from) after all the others.
        for later in (False, True):
            todo = [(v, s) for v in variants for s in v.seeds
                    if (v.init_from is not None) == later]
            with ThreadPoolExecutor(args.jobs) as pool:
                for line in pool.map(lambda job: train_one(*job), todo):
                    print(line, flush=True)
    if args.stage in ("certify", "all"):
        for line in certify(variants, args.episodes, args.eval_envs, args.name):
            print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
