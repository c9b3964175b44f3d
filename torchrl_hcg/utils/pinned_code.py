"""A grid's code pinned to one commit: a clean clone that every run and every resume uses.

A comparison that runs for days (the paper-scale grid: one run a session, resumed across
sessions and machines) must run one code from its first epoch to its last, while the working
tree moves on. ``recipes/run_grid.py --code REF`` resolves ``REF`` (a tag, branch or hash of
this repository) to its commit, makes a clean clone of it once in ``ROOT/.code/<hash>``, and
runs every recipe process from that clone (its ``recipes/ddpg_hcg.py``, with the clone first on
``PYTHONPATH`` so that its ``torchrl_hcg`` is the one imported, under the same interpreter
and libraries). Each run folder remembers the commit it started with in ``CODE.json``;
:func:`check_run_code` refuses to resume it with other code (another ``--code``, or none),
so one run never mixes two codes.
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from torchrl_hcg.utils.provenance import code_revision

logger = logging.getLogger(__name__)

#: the file of a run folder naming the commit the run was started with (``--code``)
CODE = "CODE.json"
#: where under a grid root the pinned clones live (one folder per commit)
CODE_DIR = ".code"
_REPO = Path(__file__).resolve().parents[2]  # the checkout holding this package


def _git(*args: str, cwd: str | os.PathLike) -> str:
    try:
        return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True).stdout.strip()
    except FileNotFoundError as err:
        raise RuntimeError("--code needs git on PATH") from err


def resolve_commit(ref: str, repo: str | os.PathLike = _REPO) -> str:
    """The full hash of ``ref`` (a tag, branch, hash or ``HEAD``) in the git repository ``repo``.

    Raises:
        ValueError: ``ref`` names no commit there (the message lists the repository's tags).
    """
    try:
        return _git("rev-parse", "--verify", "--quiet", f"{ref}^{{commit}}", cwd=repo)
    except subprocess.CalledProcessError:
        try:
            tags = _git("tag", "--list", cwd=repo).split()
        except subprocess.CalledProcessError as err:
            raise ValueError(f"--code {ref!r}: {repo} is not a git repository ({err.stderr.strip()})") from None
        raise ValueError(f"--code {ref!r}: no such commit, tag or branch in {repo}; allowed: a commit hash, a "
                         f"branch, or one of the tags {tags or '(none)'}") from None


@dataclass(frozen=True)
class PinnedCode:
    """A clean clone of one commit that a grid's runs execute.

    Examples:
        >>> code = PinnedCode(commit="a9855c3" + "0" * 33, ref="paper-23", path=Path("runs/.code/a9855c300000"))
        >>> code.recipe.as_posix()
        'runs/.code/a9855c300000/recipes/ddpg_hcg.py'
        >>> first, rest = code.env({"PYTHONPATH": "x"})["PYTHONPATH"].split(os.pathsep)
        >>> Path(first) == code.path.resolve(), rest
        (True, 'x')
    """

    commit: str
    ref: str
    path: Path

    @property
    def recipe(self) -> Path:
        """The clone's training recipe."""
        return self.path / "recipes" / "ddpg_hcg.py"

    def env(self, base: Mapping[str, str] | None = None) -> dict[str, str]:
        """``base`` (default: this process's environment) with the clone (absolute) first on
        ``PYTHONPATH``."""
        env = dict(os.environ if base is None else base)
        env["PYTHONPATH"] = os.pathsep.join([str(self.path.resolve()), *filter(None, [env.get("PYTHONPATH")])])
        return env


def _verify_clone(path: Path, commit: str) -> None:
    rev = code_revision(path)  # the same reading of HEAD and of changed tracked files as provenance.jsonl's
    if rev is None or rev["commit"] != commit or rev["dirty"]:
        what = ("it is not a git checkout" if rev is None else f"its HEAD is {rev['commit']}"
                if rev["commit"] != commit else "its tracked files were changed since that commit")
        raise RuntimeError(f"{path} should be a clean clone of {commit}, but {what}: remove it and run the grid "
                           "again to have it made afresh")


def pin_code(ref: str, root: str | os.PathLike, repo: str | os.PathLike = _REPO) -> PinnedCode:
    """Resolves ``ref`` in ``repo`` and returns the clean clone of that commit under
    ``root/.code/<hash[:12]>``, cloning it first if it is not there. The clone is made in a
    temporary folder and renamed into place, so an interrupted clone is never used; an
    existing clone is checked to still be that commit with no tracked file changed.

    Raises:
        ValueError: ``ref`` names no commit of ``repo``.
        RuntimeError: an existing clone is no longer that commit, clean.
    """
    commit = resolve_commit(ref, repo)
    base = Path(root) / CODE_DIR
    dest = base / commit[:12]
    if not dest.exists():
        base.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{commit[:12]}-", dir=base))
        try:
            # a local clone copies the whole object store, so any commit of repo can be checked out
            _git("clone", "--quiet", "--no-checkout", str(Path(repo).resolve()), str(tmp), cwd=base)
            _git("checkout", "--quiet", "--detach", commit, cwd=tmp)
            try:
                tmp.rename(dest)
            except OSError:
                if not dest.exists():  # not another grid that made it first
                    raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        logger.info("--code %s: commit %s cloned to %s", ref, commit, dest)
    _verify_clone(dest, commit)
    return PinnedCode(commit=commit, ref=ref, path=dest)


def _code_record(run_dir: str | os.PathLike) -> dict | None:
    """``run_dir/CODE.json`` read and checked (``None`` when there is none)."""
    path = Path(run_dir) / CODE
    if not path.exists():
        return None
    try:
        info = json.loads(path.read_text())
        commit = info["commit"]
        if not isinstance(commit, str) or not commit:
            raise TypeError(commit)
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path}: not a code record ({{\"commit\": \"<hash>\", ...}}): {err!r}") from None
    return info


def run_code(run_dir: str | os.PathLike) -> str | None:
    """The commit recorded in ``run_dir/CODE.json``, or ``None`` when there is none.

    Raises:
        ValueError: the file exists but is not a JSON object with a ``commit`` string.
    """
    record = _code_record(run_dir)
    return None if record is None else record["commit"]


def check_run_code(run_dir: str | os.PathLike, commit: str | None) -> str | None:
    """Why a run may not be started or resumed by a grid pinned to ``commit`` (``None``: the
    working tree's code), or ``None`` when it may. A run that recorded a commit resumes
    only with that commit; a run already started without one (metrics or a checkpoint, no
    ``CODE.json``) is not adopted by a pinned grid, since its first epochs ran other code.

    Examples:
        >>> import tempfile
        >>> run = Path(tempfile.mkdtemp())
        >>> check_run_code(run, "b" * 40) is None  # a fresh run folder
        True
        >>> record_run_code(run, PinnedCode("b" * 40, "v1", Path("clone")))
        >>> check_run_code(run, "b" * 40) is None
        True
        >>> msg = check_run_code(run, "c" * 40)
        >>> "started from commit bbbbbbbbbbbb" in msg and "pass --code bbbbbbbbbbbb" in msg
        True
    """
    run_dir = Path(run_dir)
    try:
        record = _code_record(run_dir)
    except ValueError as err:
        return str(err)
    if record is not None:
        recorded = record["commit"]
        if recorded == commit:
            return None
        ref = record.get("ref") or recorded[:12]
        now = f"this grid pins {commit[:12]}" if commit else "this grid runs the working tree's code"
        return (f"{run_dir}: it was started from commit {recorded[:12]} (--code {ref}) and {now}; resuming would mix "
                f"two codes in one run: pass --code {recorded[:12]}")
    started = (run_dir / "metrics.jsonl").exists() or (run_dir / "checkpoint").exists()
    if commit is not None and started:
        return (f"{run_dir}: it was started without --code (its first epochs ran other code than {commit[:12]}); "
                f"resume it without --code, or, if it did run that commit, write "
                f"{{\"commit\": \"{commit}\"}} into {run_dir / CODE}")
    return None


def record_run_code(run_dir: str | os.PathLike, code: PinnedCode) -> None:
    """Writes ``run_dir/CODE.json`` (the commit and the ref it was given as) if it is not there."""
    path = Path(run_dir) / CODE
    if not path.exists():
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps({"commit": code.commit, "ref": code.ref}) + "\n")
        os.replace(tmp, path)
