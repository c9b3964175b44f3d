"""Provenance: the CPU, the code's revision and the versions, recorded per training process."""
from __future__ import annotations

import json
import logging
import shutil
import subprocess
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from torchrl_hcg.utils import provenance as prov
from torchrl_hcg.utils.provenance import PROVENANCE, code_revision, cpu_info, read_segments, record_segment

ROOT = Path(__file__).resolve().parents[1]
XEON_AMX = """processor\t: 0
vendor_id\t: GenuineIntel
model name\t: Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz
flags\t\t: fpu sse sse2 avx avx2 fma avx512f avx512dq avx512_bf16 amx_bf16 amx_tile amx_int8

processor\t: 1
vendor_id\t: GenuineIntel
model name\t: some other name
flags\t\t: fpu
"""
EPYC = "vendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 7B13\nflags\t\t: fpu sse avx avx2 fma\n"
needs_git = pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")


def test_cpu_info_reads_the_first_processor_and_the_kernel_deciding_flags():
    xeon = cpu_info(XEON_AMX)
    assert xeon["model"] == "Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz"
    assert xeon["vendor"] == "GenuineIntel"
    assert xeon["isa"] == ["avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile"]
    assert xeon["level"] == "avx512"
    epyc = cpu_info(EPYC)
    got = (epyc["model"], epyc["vendor"], epyc["isa"], epyc["level"])
    assert got == ("AMD EPYC 7B13", "AuthenticAMD", ["avx2"], "avx2")
    bare = cpu_info("")  # no /proc/cpuinfo (macOS, Windows)
    assert bare["level"] == "other" and bare["isa"] == [] and bare["vendor"] == "unknown" and bare["model"]
    assert bare["cores"] >= 1 and 1 <= bare["usable_cores"] <= bare["cores"]


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, check=True).stdout.strip()


@needs_git
def test_code_revision_names_the_commit_the_tag_and_uncommitted_changes(tmp_path):
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    _git(repo, "config", "user.email", "t@example.org")
    _git(repo, "config", "user.name", "t")
    (repo / "a.py").write_text("x = 1\n")
    _git(repo, "add", "a.py")
    _git(repo, "commit", "-q", "-m", "one")
    _git(repo, "tag", "paper-1")
    head = _git(repo, "rev-parse", "HEAD")
    assert code_revision(repo) == {"commit": head, "describe": "paper-1", "dirty": False}
    (repo / "new.py").write_text("untracked\n")  # untracked files do not run unless imported: not dirty
    assert code_revision(repo)["dirty"] is False
    (repo / "a.py").write_text("x = 2\n")
    assert code_revision(repo) == {"commit": head, "describe": "paper-1", "dirty": True}
    _git(repo, "commit", "-q", "-am", "two")
    rev = code_revision(repo)
    assert rev["commit"] != head and rev["describe"].startswith("paper-1-1-g") and not rev["dirty"]
    plain = tmp_path / "plain"
    plain.mkdir()
    assert code_revision(plain) is None  # not a checkout (an installed wheel): no revision


def test_package_versions_are_the_installed_ones():
    import faiss
    import torch

    got = prov.package_versions()
    assert got["torch"] == torch.__version__.split("+")[0]  # the build tag (+cu130, +cpu) is in machine_info
    assert prov.machine_info()["torch"] == torch.__version__
    assert got["faiss-cpu"].split("+")[0] == faiss.__version__.split("+")[0]
    assert prov.package_versions(["no-such-distribution-x"]) == {"no-such-distribution-x": None}


def test_segments_append_survive_a_cut_line_and_warn_on_other_code(tmp_path, monkeypatch, caplog):
    revs = iter([{"commit": "a" * 40, "describe": "paper-1", "dirty": False},
                 {"commit": "a" * 40, "describe": "paper-1", "dirty": False},
                 {"commit": "b" * 40, "describe": "paper-1-3-gbbbb", "dirty": True}])
    monkeypatch.setattr(prov, "code_revision", lambda path=None: next(revs))
    record_segment(tmp_path, "start", env_steps=0)
    with open(tmp_path / PROVENANCE, "a") as f:
        f.write('{"event": "resume", "env_st')  # a process killed while appending its line
    with caplog.at_level(logging.WARNING, logger=prov.__name__):
        record_segment(tmp_path, "resume", env_steps=100)
    assert "not JSON" in caplog.text  # the cut line is skipped
    assert "mixes code" not in caplog.text and "uncommitted" not in caplog.text  # same commit, clean checkout
    segs = read_segments(tmp_path)
    assert [(s["event"], s["env_steps"]) for s in segs] == [("start", 0), ("resume", 100)]
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger=prov.__name__):
        record_segment(tmp_path, "resume", env_steps=200)
    assert "mixes code" in caplog.text and "bbbbbbbbbb" in caplog.text and "aaaaaaaaaa" in caplog.text
    assert "uncommitted changes" in caplog.text
    lines = (tmp_path / PROVENANCE).read_text().splitlines()
    assert len(lines) == 4 and json.loads(lines[-1])["code"]["commit"] == "b" * 40


TINY = [
    "env.name=PointMassGoal-v0", "replay.kind=her", "replay.size=250", "model.hidden=[16]",
    "trainer.cycles_per_epoch=1", "trainer.episodes_per_cycle=2", "trainer.updates_per_cycle=2",
    "trainer.batch_size=16", "trainer.test_episodes=1", "logger.backends=[csv]", "logger.progress=false",
]


def test_a_run_records_each_process_that_trained_it(tmp_path):
    from torchrl_hcg.trainers.run import train_from_config

    run_dir = tmp_path / "run"

    def train(*overrides: str) -> None:
        with initialize_config_dir(config_dir=str(ROOT / "recipes" / "config"), version_base=None):
            cfg = compose("ddpg_hcg", overrides=[*TINY, f"logger.run_dir={run_dir}", *overrides])
        train_from_config(cfg, cli_overrides=list(overrides))

    train("trainer.epochs=1", "threads=1")
    train(f"resume={run_dir}", "trainer.epochs=2", "threads=2")
    segs = read_segments(run_dir)
    assert [(s["event"], s["env_steps"], s["threads"]) for s in segs] == [("start", 0, 1), ("resume", 50, 2)]
    import torch

    for s in segs:
        assert s["machine"]["cpu"] == cpu_info()
        assert s["machine"]["torch"] == torch.__version__ and s["device"] == "cpu"
    if shutil.which("git") and (ROOT / ".git").exists():  # a checkout: the commit it runs
        assert segs[0]["code"]["commit"] == _git(ROOT, "-c", "safe.directory=*", "rev-parse", "HEAD")
    # overwrite=true starts a new run: the old run's provenance goes with its metrics
    train("trainer.epochs=1", "overwrite=true")
    assert [s["event"] for s in read_segments(run_dir)] == ["start"]
