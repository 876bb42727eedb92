"""The survey campaign (benchmarks/survey_campaign.py): claims that let several processes split
its jobs, a stop that keeps what is done, two processes running the smoke plan's CartPole world
together (each job done once), and a resume that keeps everything."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))

import run_claims  # noqa: E402
import survey_campaign  # noqa: E402
from run_claims import TOKEN, heartbeat, owns, try_claim  # noqa: E402

JOBS = ["cartpole-controllers-rule", "cartpole-ppo-seed0", "cartpole-ppo-seed1",
        "cartpole-safeguard-seed0", "cartpole-safeguard-seed1"]


def _age(path: Path, seconds: float) -> None:
    old = time.time() - seconds
    os.utime(path, (old, old))


def test_a_live_claim_is_respected_and_a_dead_holders_is_taken_over(tmp_path):
    claim = tmp_path / "claims" / "job.claim"
    assert try_claim(claim, heartbeat_s=60) and owns(claim)
    assert claim.read_text() == f"{TOKEN} 60"
    assert not try_claim(claim, heartbeat_s=60)  # held (by us, but a claim is a claim)
    claim.write_text("elsewhere:1:x 60")
    _age(claim, 170)  # under three of its holder's beats: alive
    assert not try_claim(claim, heartbeat_s=1)  # our own shorter beat does not matter
    _age(claim, 181)
    assert try_claim(claim, heartbeat_s=60) and owns(claim)
    assert sorted(p.name for p in claim.parent.iterdir()) == ["job.claim"]
    claim.write_text("")  # a holder that died while writing its claim
    assert not try_claim(claim, heartbeat_s=60)  # judged by our interval: still young
    _age(claim, 181)
    assert try_claim(claim, heartbeat_s=60) and owns(claim)


def test_a_takeover_that_finds_a_fresh_claim_gives_it_back(tmp_path, monkeypatch):
    # Another process took the stale claim over between our look and our rename: what we moved
    # is its fresh claim, which goes back, and the job is not ours.
    claim = tmp_path / "job.claim"
    claim.write_text("other:2:y 60")
    _age(claim, 600)
    real = run_claims._read
    looks = iter([("dead:1:z", 60.0)])
    monkeypatch.setattr(run_claims, "_read", lambda path: next(looks, None) or real(path))
    assert not try_claim(claim, heartbeat_s=60)
    assert claim.read_text() == "other:2:y 60"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["job.claim"]
    # The same, but a third process claimed the empty path before we could give it back: its
    # claim stands (the one we moved learns on its next beat that it lost the job).
    real_rename = os.rename

    def rename_then_third_claims(src, dst):
        real_rename(src, dst)
        if Path(dst) != claim:
            claim.write_text("third:3:w 60")

    looks = iter([("dead:1:z", 60.0)])
    monkeypatch.setattr(run_claims.os, "rename", rename_then_third_claims)
    assert not try_claim(claim, heartbeat_s=60)
    assert claim.read_text() == "third:3:w 60"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["job.claim"]


def test_the_heartbeat_touches_its_claim_notices_a_takeover_and_releases_only_its_own(tmp_path):
    claim = tmp_path / "job.claim"
    assert try_claim(claim, heartbeat_s=60)
    with heartbeat(claim, every_s=0.05) as held:
        _age(claim, 600)
        time.sleep(0.5)
        assert time.time() - claim.stat().st_mtime < 5.0 and not held.lost.is_set()
    assert not claim.exists()  # released after the block
    assert try_claim(claim, heartbeat_s=60)
    with heartbeat(claim, every_s=0.05) as held:
        claim.write_text("other:2:y 60")  # taken over while we worked
        deadline = time.time() + 10
        while not held.lost.is_set() and time.time() < deadline:
            time.sleep(0.05)
        assert held.lost.is_set()
    assert claim.read_text() == "other:2:y 60"  # only its holder releases a claim


def _campaign(root: Path) -> list[str]:
    return [sys.executable, str(BENCHMARKS / "survey_campaign.py"), "--plan", "smoke",
            "--only", "cartpole", "--stage", "run", "--root", str(root), "--episodes", "3"]


def test_a_stopped_campaign_goes_on_split_over_two_processes_each_job_once(tmp_path):
    root = tmp_path / "c"
    cmd = _campaign(root)
    # SIGTERM (a scheduler's stop) while the first job runs: exit 130, claims released.
    first = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             cwd=tmp_path)
    deadline = time.time() + 120
    while not list((root / "claims").glob("*.claim")) and time.time() < deadline:
        time.sleep(0.2)
    first.send_signal(signal.SIGTERM)
    out = first.communicate(timeout=120)[0]
    assert first.returncode == 130, out
    assert "stopping" in out and not list((root / "claims").iterdir())
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              cwd=tmp_path) for _ in range(2)]
    outputs = [p.communicate(timeout=540)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outputs
    lines = [line for out in outputs for line in out.splitlines()]
    did = sorted(line.split(":")[0] for line in lines
                 if ": trained and certified," in line or ": certified," in line)
    kept_before = [line.split(":")[0] for line in outputs[0].splitlines()
                   if line.endswith(": kept")]
    assert len(did) == len(set(did)) and set(did) | set(kept_before) == set(JOBS), lines
    assert all(len(o.strip().splitlines()) == len(JOBS) for o in outputs)
    runs = root / "cartpole" / "runs"
    for agent in ("ppo", "safeguard"):
        for seed in (0, 1):
            assert '"episodes": 3' in (runs / agent / f"seed{seed}" / "certify.json").read_text()
    assert not list((root / "claims").iterdir())  # every claim released, no strays
    again = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert again.returncode == 0
    assert again.stdout.splitlines() == [f"{job}: kept" for job in JOBS]


def test_the_ablations_are_rows_and_folders_of_their_own_with_presets_that_exist():
    from safedrl.agents import AGENTS

    jobs = survey_campaign.jobs_of(survey_campaign.WORLDS)
    names = [job.name for job in jobs]
    folders = [survey_campaign.run_dir(Path("r"), job) for job in jobs]
    assert len(set(names)) == len(names) and len(set(folders)) == len(folders)
    assert "arm-safeguard-no-constraint-seed2" in names
    assert "drone-trace-no-trust-region-seed0" in names
    for job in jobs:
        if job.plan is not None and job.plan.preset:
            assert job.plan.preset in AGENTS[job.plan.agent].presets, job.name


def test_an_ablation_job_trains_with_its_preset(tmp_path, monkeypatch):
    calls = []

    def fake_train(folder, args, log, stop):
        calls.append(args)
        return 1, 0.0  # as a run that stopped: nothing to certify

    monkeypatch.setattr(survey_campaign, "train_resumably", fake_train)
    job = next(j for j in survey_campaign.jobs_of(survey_campaign.WORLDS)
               if j.name == "arm-safeguard-shielded-seed1")
    line, ok = survey_campaign.run_job(tmp_path, job, 3, None)
    assert not ok and "training stopped" in line
    args = calls[0]
    assert args[:2] == ["safeguard", "arm"] and args[args.index("--seed") + 1] == "1"
    assert args[args.index("--preset") + 1] == "shielded"
    assert survey_campaign.run_dir(tmp_path, job).parent.name == "safeguard-shielded"


def test_a_finished_run_without_its_checkpoint_is_trained_again(tmp_path, monkeypatch):
    # The campaign folder is committed without checkpoints: a run that finished on another
    # machine before its certification has nothing to certify, so it is trained from the start.
    calls = []

    def fake_train(folder, args, log, stop):
        calls.append((folder.exists(), args))
        return 1, 0.0

    monkeypatch.setattr(survey_campaign, "train_resumably", fake_train)
    job = next(j for j in survey_campaign.jobs_of(survey_campaign.WORLDS)
               if j.name == "drone-ppo-seed0")
    folder = survey_campaign.run_dir(tmp_path, job)
    folder.mkdir(parents=True)
    (folder / "summary.json").write_text('{"status": "finished"}')
    line, ok = survey_campaign.run_job(tmp_path, job, 3, None)
    assert calls and calls[0][0] is False  # the old folder went before training started
    assert not ok and "training stopped" in line


def test_the_default_campaign_folder_keeps_runs_but_not_checkpoints():
    import shutil

    repo = Path(__file__).resolve().parents[1]
    if shutil.which("git") is None or not (repo / ".git").exists():
        pytest.skip("not a git checkout")
    run = survey_campaign.CAMPAIGN / "drone" / "runs" / "ppo" / "seed0"
    paths = [str(run / n) for n in ("summary.json", "certify.json", "metrics.csv",
                                    "learning_curve.png", "certification/compare.md",
                                    "checkpoint.pt", "resume.pt", "tb/events",
                                    "certification/compare.png")]
    paths.append(str(survey_campaign.CAMPAIGN / "claims" / "drone-ppo-seed0.claim"))
    ignored = subprocess.run(["git", "check-ignore", "--no-index", *paths], cwd=repo,
                             capture_output=True, text=True).stdout.split()
    assert ignored == paths[5:]
