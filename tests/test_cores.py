"""The usable cores: the process's affinity, no more than a container's CPU quota."""

import safedrl.cores as cores


def test_a_cpu_quota_caps_the_cores(tmp_path, monkeypatch):
    cpu_max = tmp_path / "cpu.max"
    monkeypatch.setattr(cores, "CGROUP_CPU_MAX", cpu_max)
    monkeypatch.setattr(cores.os, "sched_getaffinity", lambda pid: set(range(64)), raising=False)
    cpu_max.write_text("max 100000\n")
    assert cores.usable_cores() == 64
    cpu_max.write_text("200000 100000\n")  # 2 CPUs' worth
    assert cores.usable_cores() == 2
    cpu_max.write_text("150000 100000\n")  # 1.5 CPUs: 2 processes can still use it
    assert cores.usable_cores() == 2
    cpu_max.unlink()  # no cgroup v2 file: the affinity
    assert cores.usable_cores() == 64


def test_never_less_than_one(tmp_path, monkeypatch):
    monkeypatch.setattr(cores, "CGROUP_CPU_MAX", tmp_path / "none")
    monkeypatch.setattr(cores.os, "sched_getaffinity", lambda pid: set(), raising=False)
    assert cores.usable_cores() == 1
