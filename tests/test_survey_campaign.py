"""The survey campaign (benchmarks/survey_campaign.py): claims that let several processes split
its jobs, and two processes running the smoke plan's CartPole world together, each job done
once, then a resume that keeps everything."""

import os
import subprocess
import sys
import time
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))

from run_claims import heartbeat, holder_name, try_claim  # noqa: E402


def test_a_claim_is_held_until_released_and_a_dead_holders_claim_is_taken_over(tmp_path):
    claim = tmp_path / "claims" / "job.claim"
    assert try_claim(claim, heartbeat_s=60)
    assert claim.read_text() == holder_name()
    assert not try_claim(claim, heartbeat_s=60)  # held (by us, but a claim is a claim)
    claim.write_text("elsewhere:1")
    old = time.time() - 181  # three heartbeats of 60 s and a second: its holder is dead
    os.utime(claim, (old, old))
    assert try_claim(claim, heartbeat_s=60, settle_s=0.0)
    assert claim.read_text() == holder_name()
    with heartbeat(claim, every_s=0.05):
        os.utime(claim, (old, old))
        time.sleep(0.3)
        assert time.time() - claim.stat().st_mtime < 1.0  # touched while held
    assert not claim.exists()  # released after the block
    claim.write_text("elsewhere:1")
    with heartbeat(claim, every_s=60):
        pass
    assert claim.exists()  # only its holder releases a claim


def test_two_processes_split_the_campaign_and_a_resume_keeps_it(tmp_path):
    cmd = [sys.executable, str(BENCHMARKS / "survey_campaign.py"), "--plan", "smoke",
           "--only", "cartpole", "--stage", "run", "--root", str(tmp_path / "c"),
           "--episodes", "3"]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              cwd=tmp_path) for _ in range(2)]
    outputs = [p.communicate(timeout=540)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outputs
    jobs = ["cartpole-controllers-rule", "cartpole-ppo-seed0", "cartpole-ppo-seed1",
            "cartpole-safeguard-seed0", "cartpole-safeguard-seed1"]
    lines = [line for out in outputs for line in out.splitlines()]
    did = [line.split(":")[0] for line in lines if "certified" in line]
    assert sorted(did) == jobs, lines  # every job done once, by one of the two
    assert all(len(out.strip().splitlines()) == len(jobs) for out in outputs)
    runs = tmp_path / "c" / "cartpole" / "runs"
    for agent in ("ppo", "safeguard"):
        for seed in (0, 1):
            certify = (runs / agent / f"seed{seed}" / "certify.json").read_text()
            assert '"episodes": 3' in certify
    assert not list((tmp_path / "c" / "claims").iterdir())  # every claim released
    again = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert again.returncode == 0
    assert again.stdout.splitlines() == [f"{job}: kept" for job in jobs]
