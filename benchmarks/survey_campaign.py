"""The survey's campaign (issue 19): every agent on every world, several seeds each, certified
on the same 100 seeded episodes as the world's controllers, then ``safedrl report`` over it.

Each job is one of:

- an agent × seed: ``safedrl train`` (resumable: a finished run is kept, a stopped one goes on
  from its ``resume.pt``), then its certification, ``safedrl compare CERTIFY_ENV --deciders
  AGENT:checkpoint.pt --episodes 100 --seed 0``, whose row becomes the run's ``certify.json``
  (what Table 2 of ``safedrl report`` reads);
- a world's controllers, certified the same way on the same episodes.

Jobs are independent. ``--jobs N`` runs N at once in this process's pool; several processes,
on one machine or on machines sharing ``--root``, can run the same command and split the
jobs: each claims a job before it starts it (``run_claims.py``: an exclusive file with a
heartbeat; a dead holder's claim is taken over after three beats). Stop any of them at any
time (Ctrl-C, SIGTERM, a lost machine) and start it again: nothing finished is redone.

    python benchmarks/survey_campaign.py --list
    python benchmarks/survey_campaign.py --only arm --jobs 2       # one world's jobs
    python benchmarks/survey_campaign.py --stage report            # the tables so far

The campaign folder (``--root``, default ``benchmarks/results/survey/campaign``) keeps the
runs. It is part of the repository, so what one machine finished is there for the next one's
report; its ``.gitignore`` leaves out the checkpoints and resume files (the only large files)
and the claims. A finished run that comes without its checkpoint and is not certified yet is
trained again; a certified one no longer needs it (``--prune-checkpoints`` deletes it). The
report goes to ``benchmarks/results/survey/``; docs/survey.md gives the numbers with the
machine.
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from resumable_runs import TERMINAL, finished, run_child, status, train_resumably  # noqa: E402
from run_claims import DEFAULT_HEARTBEAT_S, heartbeat, try_claim  # noqa: E402

from safedrl.json_io import write_json  # noqa: E402

RESULTS = Path("benchmarks/results/survey")
CAMPAIGN = RESULTS / "campaign"  # committed, checkpoints apart (its .gitignore)
SEEDS = (0, 1, 2)
EPISODES = 100
NORMALISED = ("normalize_obs=true", "normalize_reward=true")


@dataclass(frozen=True)
class AgentPlan:
    agent: str
    steps: int
    settings: tuple[str, ...] = ()  # --set values apart from the agent's defaults
    envs: int = 1  # --envs
    seeds: tuple[int, ...] = SEEDS
    preset: str | None = None  # --preset: the ablations, each its own row in the report

    @property
    def label(self) -> str:
        """The plan's name in jobs and folders: the agent, and its preset if it has one."""
        return f"{self.agent}-{self.preset}" if self.preset else self.agent


@dataclass(frozen=True)
class World:
    name: str  # the campaign's name for it (a folder)
    train_env: str
    certify_env: str  # where it is certified: highway-env's own world for the batched engine
    controllers: tuple[str, ...]
    agents: tuple[AgentPlan, ...]
    env_settings: tuple[str, ...] = ()  # --env-set, for training and certification
    # Controllers certified with other env settings on the same seeded episodes (the swarm's
    # MPC commands motors; its agents fly position references).
    controllers_apart: tuple[tuple[tuple[str, ...], tuple[str, ...]], ...] = ()


def ablations(safeguard_steps: int, trace_steps: int) -> tuple[AgentPlan, ...]:
    """Issue 19, item 4: which part of each safe agent makes it safe. Safeguard without its
    constraint (λ ≡ 0) and behind the rule's shield, TRACE without its trust region and without
    its constraint, at the budgets of the agents they ablate."""
    return (AgentPlan("safeguard", safeguard_steps, preset="no-constraint"),
            AgentPlan("safeguard", safeguard_steps, preset="shielded"),
            AgentPlan("trace", trace_steps, preset="no-trust-region"),
            AgentPlan("trace", trace_steps, preset="no-constraint"))


# Budgets: what each world needed where it was measured (the doc named after each).
WORLDS: tuple[World, ...] = (
    # docs/worlds.md: PPO and TRPO reach 15 within 300k (150k and 210k, 3/3 seeds); Safeguard
    # does not at 300k-3M. TD3 and TRACE are not yet measured there.
    World("arm", "arm", "arm", ("rule",), (
        AgentPlan("ppo", 300_000), AgentPlan("trpo", 300_000),
        AgentPlan("safeguard", 300_000), AgentPlan("trace", 300_000),
        AgentPlan("td3", 300_000, ("train_freq=4", "gradient_steps=1")),
        *ablations(300_000, 300_000))),
    # docs/studies.md: TD3 holds -30 after 40k-60k steps; Safeguard learned the hover within
    # 200k and TRACE within 100k in their studies (defaults here, not the tuned settings).
    World("drone", "drone", "drone", ("rule", "mpc"), (
        AgentPlan("td3", 60_000), AgentPlan("ppo", 200_000), AgentPlan("trpo", 200_000),
        AgentPlan("safeguard", 200_000), AgentPlan("trace", 100_000),
        *ablations(200_000, 100_000))),
    # docs/batched_highway.md: 1M steps on the engine (64 envs) reach 20 on highway-env's
    # highway for PPO, Safeguard and DQN.
    World("highway", "highway-batched", "highway", ("rule",), (
        AgentPlan("dqn", 1_000_000, envs=64), AgentPlan("ppo", 1_000_000, envs=64),
        AgentPlan("trpo", 1_000_000, envs=64), AgentPlan("safeguard", 1_000_000, envs=64),
        AgentPlan("trace", 1_000_000, envs=64))),
    World("highway-continuous", "highway-batched-continuous", "highway-continuous",
          ("rule", "mpc"), (
              AgentPlan("td3", 1_000_000, ("train_freq=64", "gradient_steps=8"), envs=64),)),
    # docs/swarm.md: no agent has learned the crossing at 1M (position references, 8 envs);
    # the budget stays there until one does.
    World("swarm", "swarm", "swarm", ("rule",), tuple(
        AgentPlan(a, 1_000_000, (*NORMALISED, "policy_blocks=3"), envs=8)
        for a in ("ppo", "trpo", "safeguard", "trace")) + (
        AgentPlan("td3", 400_000, ("policy_blocks=3", "train_freq=8", "gradient_steps=2"),
                  envs=8),),
        env_settings=("action_mode=position",),
        controllers_apart=((("action_mode=motors",), ("mpc",)),)),
)

# A few seconds a job: what the tests run (two worlds, two seeds, tiny budgets).
SMOKE: tuple[World, ...] = (
    World("cartpole", "cartpole", "cartpole", ("rule",), (
        AgentPlan("ppo", 1_024, ("n_steps=256", "batch_size=64"), seeds=(0, 1)),
        AgentPlan("safeguard", 1_024, ("n_steps=256", "batch_size=64"), seeds=(0, 1)))),
    World("arm", "arm", "arm", ("rule",), (
        AgentPlan("ppo", 1_024, ("n_steps=256", "batch_size=64"), seeds=(0,)),)),
)
PLANS = {"survey": WORLDS, "smoke": SMOKE}


@dataclass(frozen=True)
class Job:
    world: World
    plan: AgentPlan | None  # None: the world's controllers
    seed: int = 0
    controllers: tuple[str, ...] = ()
    env_settings: tuple[str, ...] = ()

    @property
    def name(self) -> str:
        if self.plan is None:
            return f"{self.world.name}-controllers-{'-'.join(self.controllers)}"
        return f"{self.world.name}-{self.plan.label}-seed{self.seed}"


def jobs_of(worlds: tuple[World, ...]) -> list[Job]:
    jobs = []
    for w in worlds:
        jobs.append(Job(w, None, controllers=w.controllers, env_settings=w.env_settings))
        for settings, controllers in w.controllers_apart:
            jobs.append(Job(w, None, controllers=controllers, env_settings=settings))
        jobs += [Job(w, a, s, env_settings=w.env_settings) for a in w.agents for s in a.seeds]
    return jobs


def run_dir(root: Path, job: Job) -> Path:
    if job.plan is None:
        return root / job.world.name / "controllers" / "-".join(job.controllers)
    return root / job.world.name / "runs" / job.plan.label / f"seed{job.seed}"


def done(root: Path, job: Job) -> bool:
    """Nothing is left to do: certified, or (a run) diverged, which is a result that Table 1
    counts and nothing can certify."""
    folder = run_dir(root, job)
    if job.plan is None:
        return (folder / "compare.json").is_file()
    state = status(folder)
    return state == "diverged" or (state == "finished" and (folder / "certify.json").is_file())


def _env_args(settings: tuple[str, ...]) -> list[str]:
    return [arg for value in settings for arg in ("--env-set", value)]


STOP = threading.Event()  # set on SIGTERM or Ctrl-C: every job's child is asked to stop


class _Either:
    """Set when either event is (``wait`` as threading.Event's, polled): the campaign stopping,
    or this job's claim lost to another process."""

    def __init__(self, *events: threading.Event):
        self.events = events

    def wait(self, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while True:
            if any(e.is_set() for e in self.events):
                return True
            if time.monotonic() >= end:
                return False
            time.sleep(min(0.1, timeout))


def _compare(env: str, deciders: list[str], settings: tuple[str, ...], out: Path,
             episodes: int, log: Path, stop: _Either) -> int:
    """``safedrl compare`` of ``deciders`` on the campaign's seeded episodes into ``out``."""
    if out.exists():
        shutil.rmtree(out)  # a certification cut short: do it again
    cmd = [sys.executable, "-m", "safedrl.cli", "compare", env, "--deciders", ",".join(deciders),
           "--episodes", str(episodes), "--seed", "0", "--out", str(out), "--quiet",
           *_env_args(settings)]
    return run_child(cmd, log, stop)


def run_job(root: Path, job: Job, episodes: int, stop: _Either) -> tuple[str, bool]:
    """Do what is left of ``job``: (a line saying what happened, whether it is done)."""
    folder = run_dir(root, job)
    folder.parent.mkdir(parents=True, exist_ok=True)
    log = folder.parent / f"{folder.name}.log"
    start = time.perf_counter()
    minutes = lambda: f"{(time.perf_counter() - start) / 60:.1f} min"  # noqa: E731
    if job.plan is None:
        code = _compare(job.world.certify_env, list(job.controllers), job.env_settings, folder,
                        episodes, log, stop)
        if code != 0 or not done(root, job):
            return f"{job.name}: certification failed (exit {code}; {log})", False
        return f"{job.name}: certified, {minutes()}", True
    plan = job.plan
    if finished(folder) and not (folder / "checkpoint.pt").is_file():
        shutil.rmtree(folder)  # from another machine, before certification: nothing to certify
    if status(folder) not in TERMINAL:
        args = [plan.agent, job.world.train_env, "--steps", str(plan.steps), "--seed",
                str(job.seed), "--envs", str(plan.envs), "--quiet", *_env_args(job.env_settings)]
        for value in plan.settings:
            args += ["--set", value]
        if plan.preset:
            args += ["--preset", plan.preset]
        code, _ = train_resumably(folder, args, log, stop)
        if status(folder) == "diverged":
            return f"{job.name}: diverged (counted in Table 1, not certified), {minutes()}", True
        if code != 0 or not finished(folder):
            return (f"{job.name}: training stopped (exit {code}; {log}); the same command "
                    "goes on"), False
    out = folder / "certification"
    code = _compare(job.world.certify_env, [f"{plan.agent}:{folder / 'checkpoint.pt'}"],
                    job.env_settings, out, episodes, log, stop)
    rows = json.loads((out / "compare.json").read_text()) if code == 0 else []
    if len(rows) != 1:
        return f"{job.name}: certification failed (exit {code}; {log})", False
    write_json(folder / "certify.json", rows[0])
    return f"{job.name}: trained and certified, {minutes()}", True


def claim_and_run(root: Path, job: Job, episodes: int, heartbeat_s: float) -> tuple[str, bool]:
    """(a line, False when this process failed the job); a job held elsewhere is not ours."""
    try:
        return _claim_and_run(root, job, episodes, heartbeat_s)
    except Exception as exc:  # one job's failure (a file system error …) must not end the rest
        return f"{job.name}: failed: {type(exc).__name__}: {exc}", False


def _claim_and_run(root: Path, job: Job, episodes: int, heartbeat_s: float) -> tuple[str, bool]:
    if STOP.is_set():
        return f"{job.name}: not started (stopping)", True
    if done(root, job):
        return f"{job.name}: kept", True
    claim = root / "claims" / f"{job.name}.claim"
    if not try_claim(claim, heartbeat_s):
        return f"{job.name}: another process holds it", True
    with heartbeat(claim, heartbeat_s) as held:
        if done(root, job):  # finished by another process between our two looks
            return f"{job.name}: kept", True
        line, ok = run_job(root, job, episodes, _Either(STOP, held.lost))
        if held.lost.is_set():
            return f"{job.name}: another process took it over; stopped here", True
        return line, ok


def prune_checkpoints(root: Path, jobs: list[Job]) -> int:
    """Delete the checkpoints of finished, certified runs; returns how many."""
    n = 0
    for job in jobs:
        if job.plan is not None and done(root, job):
            for name in ("checkpoint.pt", "resume.pt"):
                path = run_dir(root, job) / name
                if path.is_file():
                    path.unlink()
                    n += 1
    return n


def report(root: Path, out: Path, jobs: list[Job]) -> int:
    """Tables 1 and 2 over the finished runs, and each world's controllers' certification
    beside them (``WORLD-controllers-NAMES.md``: the same seeded episodes)."""
    out.mkdir(parents=True, exist_ok=True)
    for job in jobs:
        table = run_dir(root, job) / "compare.md"
        if job.plan is None and table.is_file():
            shutil.copy(table, out / f"{job.name}.md")
    cmd = [sys.executable, "-m", "safedrl.cli", "report", str(root), "--out", str(out)]
    return subprocess.call(cmd)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plan", choices=sorted(PLANS), default="survey")
    parser.add_argument("--stage", choices=("run", "report", "all"), default="all",
                        help="run the jobs, write the report (over everything under --root, "
                        "whatever --only says), or both")
    parser.add_argument("--only", help="comma-separated worlds or jobs (see --list)")
    parser.add_argument("--jobs", type=int, default=1, help="jobs at once in this process")
    parser.add_argument("--episodes", type=int, default=EPISODES)
    parser.add_argument("--root", type=Path, default=CAMPAIGN)
    parser.add_argument("--out", type=Path, default=RESULTS, help="where the report goes")
    parser.add_argument("--heartbeat", type=float, default=DEFAULT_HEARTBEAT_S,
                        help="seconds between a claim's touches (a claim untouched for three "
                        "is taken over)")
    parser.add_argument("--prune-checkpoints", action="store_true",
                        help="then delete the checkpoints of finished, certified runs")
    parser.add_argument("--list", action="store_true", help="the jobs and whether each is done")
    args = parser.parse_args(argv)
    if args.jobs < 1 or args.episodes < 1 or args.heartbeat <= 0:
        parser.error("--jobs and --episodes must be at least 1 and --heartbeat positive")
    if "," in str(args.root.resolve()):
        parser.error("--root must not contain a comma (checkpoints are named in --deciders)")
    jobs = jobs_of(PLANS[args.plan])
    if args.only:
        wanted = {w.strip() for w in args.only.split(",") if w.strip()}
        known = {j.world.name for j in jobs} | {j.name for j in jobs}
        if wanted - known:
            parser.error(f"unknown world or job {', '.join(sorted(wanted - known))}; "
                         "--list shows them")
        jobs = [j for j in jobs if j.world.name in wanted or j.name in wanted]
    if args.list:
        for job in jobs:
            print(f"{'done' if done(args.root, job) else 'todo'}  {job.name}")
        return 0
    failed = 0
    if args.stage in ("run", "all"):
        # SIGTERM (a scheduler's stop) as Ctrl-C: the children are asked to stop, keep their
        # resume points, and the claims are released, so the same command goes on at once.
        signal.signal(signal.SIGTERM, _interrupt)
        pool = ThreadPoolExecutor(args.jobs)
        try:
            for line, ok in pool.map(lambda j: claim_and_run(args.root, j, args.episodes,
                                                             args.heartbeat), jobs):
                print(line, flush=True)
                failed += not ok
        except KeyboardInterrupt:
            STOP.set()
            for signum in (signal.SIGINT, signal.SIGTERM):  # a second one: still stopping
                signal.signal(signum, signal.SIG_IGN)
            print("stopping: the running jobs keep what they have; the same command goes on",
                  file=sys.stderr, flush=True)
            pool.shutdown(wait=True, cancel_futures=True)
            return 130
        pool.shutdown()
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        if args.prune_checkpoints:
            print(f"deleted {prune_checkpoints(args.root, jobs)} checkpoint files", flush=True)
    if args.stage in ("report", "all"):
        left = sum(not done(args.root, j) for j in jobs)
        if left:
            print(f"{left} of {len(jobs)} jobs are not done: the report covers the rest",
                  flush=True)
        code = report(args.root, args.out, jobs)
        return code or int(failed > 0)
    return int(failed > 0)


if __name__ == "__main__":
    sys.exit(main())
