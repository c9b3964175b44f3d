"""Where a number came from: the code's revision, the CPU, the libraries and the load.

A run folder keeps one line of :data:`PROVENANCE` per process that trained it (the fresh
start and every resume, :func:`record_segment`), so a curve that spans sessions still says
which commit, which CPU (fp32 kernels, and so floats, differ between AVX2 and AVX-512
machines) and which library versions made each part of it, and a resume on other code is
logged as a warning. ``benchmarks/throughput.py`` prints the same :func:`machine_info` next
to its ratios, the other benchmarks :func:`cpu_info`'s model.

The records hold no path of the machine except what the command line held (``argv``);
:func:`torchrl_hcg.utils.grid.export_runs` makes those relative when a run goes to
``docs/runs/``.
"""
from __future__ import annotations

import datetime as _dt
import importlib.metadata
import json
import logging
import os
import platform
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

#: the file of a run folder that holds one JSON line per training process
PROVENANCE = "provenance.jsonl"
#: the distributions whose versions a run records (import names differ: ``faiss-cpu`` is ``faiss``)
PACKAGES = (
    "torch", "torchrl", "tensordict", "numpy", "gymnasium", "gymnasium-robotics", "mujoco", "faiss-cpu",
    "hydra-core", "wandb",
)
#: the CPU flags that decide the kernels a run uses (fp32 FMA width, native bf16, AMX tiles)
ISA_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
_ROOT = Path(__file__).resolve().parents[2]  # the checkout (or site-packages) holding the package


def _cpuinfo_fields(text: str) -> dict[str, str]:
    """The first value of each ``key : value`` line of ``/proc/cpuinfo`` (one processor's)."""
    out: dict[str, str] = {}
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() and key.strip() not in out:
            out[key.strip()] = value.strip()
    return out


def cpu_info(cpuinfo: str | None = None) -> dict[str, Any]:
    """This CPU: ``model``, ``vendor``, the kernel-deciding ``isa`` flags it has (of
    :data:`ISA_FLAGS`), ``level`` (``avx512``, ``avx2`` or ``other``), ``cores`` and
    ``usable_cores`` (the process's affinity). ``cpuinfo`` is the text of ``/proc/cpuinfo``
    (read when omitted; ``platform.processor()`` stands in where there is none).

    Examples:
        >>> text = "vendor_id : AuthenticAMD\\nmodel name : AMD EPYC\\nflags : fpu sse avx2 fma\\n"
        >>> info = cpu_info(text)
        >>> info["model"], info["vendor"], info["isa"], info["level"]
        ('AMD EPYC', 'AuthenticAMD', ['avx2'], 'avx2')
    """
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = ""
    fields = _cpuinfo_fields(cpuinfo)
    flags = set(fields.get("flags", "").split())
    isa = [f for f in ISA_FLAGS if f in flags]
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count()
    return {
        "model": fields.get("model name") or platform.processor() or "unknown",
        "vendor": fields.get("vendor_id", "unknown"),
        "isa": isa,
        "level": "avx512" if "avx512f" in flags else "avx2" if "avx2" in flags else "other",
        "cores": os.cpu_count(),
        "usable_cores": usable,
    }


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (``None`` where the OS has none)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def package_versions(names: Sequence[str] = PACKAGES) -> dict[str, str | None]:
    """The installed version of each distribution in ``names`` (``None``: not installed).

    Examples:
        >>> package_versions(["torch", "no-such-distribution"])["no-such-distribution"] is None
        True
    """
    out: dict[str, str | None] = {}
    for name in names:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def code_revision(path: str | os.PathLike | None = None) -> dict[str, Any] | None:
    """The git revision of the checkout at ``path`` (this package's checkout by default):
    ``commit``, ``describe`` (the nearest tag, ``git describe --tags --always``) and ``dirty``
    (tracked files changed since the commit; untracked files do not count). ``None`` when
    ``path`` is not in a git checkout (an installed wheel) or git is missing.

    Examples:
        >>> import tempfile
        >>> code_revision(tempfile.mkdtemp()) is None
        True
    """
    where = Path(path) if path is not None else _ROOT

    def git(*args: str) -> str:
        cmd = ["git", "-c", "safe.directory=*", "-C", str(where), *args]
        return subprocess.run(cmd, capture_output=True, text=True, check=True, timeout=10).stdout.strip()

    try:
        if Path(git("rev-parse", "--show-toplevel")).resolve() != where.resolve() and path is None:
            return None  # the package sits in some other repository (site-packages of a project)
        commit = git("rev-parse", "HEAD")
        describe = git("describe", "--tags", "--always")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit, "describe": describe, "dirty": dirty}


def machine_info(threads: int | None = None) -> dict[str, Any]:
    """What a timing depends on: :func:`cpu_info`, torch's build (``2.14.1+cpu``) and thread
    count (and ``threads`` asked for, when given), the load average, the Python version and
    the CUDA device, if any."""
    import torch

    info: dict[str, Any] = {"cpu": cpu_info(), "torch": torch.__version__, "torch_threads": torch.get_num_threads()}
    if threads is not None:
        info["requested_threads"] = threads
    info["loadavg"] = load_average()
    info["python"] = platform.python_version()
    info["cuda"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    return info


def provenance(path: str | os.PathLike | None = None, **extra: Any) -> dict[str, Any]:
    """One record: the UTC ``time``, the ``code`` revision (:func:`code_revision` of ``path``),
    the package version of ``torchrl_hcg``, :func:`machine_info`, :func:`package_versions`, the
    command's arguments (``argv``, as given: relative where the command was) and ``extra``.

    Examples:
        >>> rec = provenance(event="start")
        >>> sorted(k for k in rec if k in ("time", "code", "machine", "packages", "event"))
        ['code', 'event', 'machine', 'packages', 'time']
    """
    from torchrl_hcg import __version__

    return {
        "time": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "code": code_revision(path),
        "torchrl_hcg": __version__,
        "machine": machine_info(),
        "packages": package_versions(),
        "argv": [Path(sys.argv[0]).name, *sys.argv[1:]] if sys.argv and sys.argv[0] else [],
        **extra,
    }


def read_segments(run_dir: str | os.PathLike) -> list[dict[str, Any]]:
    """The records of ``run_dir``'s :data:`PROVENANCE`, oldest first. A line that does not
    parse (a process killed while appending it) is skipped with a warning; no file: ``[]``."""
    path = Path(run_dir) / PROVENANCE
    if not path.exists():
        return []
    out = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            logger.warning("%s line %d is not JSON (cut short?): skipped", path, i)
            continue
        if isinstance(rec, dict):
            out.append(rec)
    return out


def record_segment(run_dir: str | os.PathLike, event: str, **extra: Any) -> dict[str, Any]:
    """Appends one :func:`provenance` record (``event``: ``start`` or ``resume``, plus
    ``extra``, e.g. the env steps it starts from) to ``run_dir``'s :data:`PROVENANCE` and
    returns it. A resume on another commit, or on a checkout with uncommitted changes, than
    the run's first segment is logged as a warning: the run then mixes code, and its folder
    says from which step on.

    Examples:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> _ = record_segment(d, "start", env_steps=0)
        >>> _ = record_segment(d, "resume", env_steps=100)
        >>> [(r["event"], r["env_steps"]) for r in read_segments(d)]
        [('start', 0), ('resume', 100)]
    """
    run_dir = Path(run_dir)
    rec = provenance(event=event, **extra)
    before = read_segments(run_dir)
    first = next((r.get("code") for r in before if r.get("code")), None)
    now = rec["code"]
    if first and now and first.get("commit") != now.get("commit"):
        logger.warning(
            "%s: this %s runs commit %s (%s); the run started on %s (%s): its folder now mixes code",
            run_dir, event, now["commit"][:10], now["describe"], first["commit"][:10], first.get("describe"),
        )
    if now and now.get("dirty"):
        logger.warning("%s: the checkout has uncommitted changes; %s records commit %s as dirty",
                       run_dir, PROVENANCE, now["commit"][:10])
    line = json.dumps(rec, sort_keys=True) + "\n"
    path = run_dir / PROVENANCE
    if path.exists() and path.stat().st_size and not path.read_bytes().endswith(b"\n"):
        line = "\n" + line  # a line cut short by a kill stays alone (and is skipped when read)
    with open(path, "a") as f:  # one write of one line: a kill leaves whole lines or a cut last one
        f.write(line)
        f.flush()
        os.fsync(f.fileno())
    return rec
