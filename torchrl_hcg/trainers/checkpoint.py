"""Crash-safe, pickle-free checkpoints of a run folder.

A run folder holds its checkpoints as *generations*::

    run_dir/
      checkpoint -> checkpoints/gen-000007   the atomic pointer (a relative symlink)
      checkpoints/
        gen-000007/                          the current generation
          MANIFEST.json                      size and sha256 of every file below, written last
          trainer.pt                         tensors, numbers and strings (torch.load(weights_only=True))
          replay_buffer/
            buffer.json                      storage length, filled rows, writer cursor, batch size
            state.pt                         buffer generator, writer stamps (weights_only)
            rows/                            the filled rows only, a TensorDict memmap (no pickle)
            sampler/                         the sampler's own state (JSON or weights_only .pt)
        gen-000006/                          the previous good generation, kept

:meth:`CheckpointDir.save` writes a new generation next to the others (never over one),
fsyncs every file and folder, writes the manifest, then switches the pointer with one
``rename``, and only then removes generations older than the previous one. A kill at any
step leaves the pointer on a complete generation. :meth:`CheckpointDir.find` checks the
manifest of the pointer's generation (sizes and checksums, memmaps included) and falls
back, with a warning, to the newest older generation that passes.

Nothing on the load path unpickles: state files load with ``torch.load(weights_only=True)``
and the buffer's rows with ``TensorDict.load_memmap(allow_pickle=False)``, after their file
sizes are checked. (:func:`convert_legacy`, an explicit call for trusted checkpoints of the
old format, is the one exception.)
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import re
import shutil
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

logger = logging.getLogger(__name__)

FORMAT = "torchrl-hcg-checkpoint/1"
BUFFER_FORMAT = "torchrl-hcg-replay-buffer/1"
MANIFEST = "MANIFEST.json"
POINTER = "checkpoint"  # the symlink in the run folder
POINTER_FILE = "LATEST"  # in checkpoints/, where the filesystem has no symlinks
GENERATIONS = "checkpoints"
_GEN_RE = re.compile(r"^gen-(\d{6,})$")

#: the steps of :meth:`CheckpointDir.save`, in order; :func:`fault_point` is called after each
SAVE_STEPS = (
    "generation_created",
    "state_written",
    "files_synced",
    "manifest_written",
    "pointer_switched",
    "old_generation_renamed",
    "pruned",
)


def fault_point(step: str) -> None:
    """Called after each step of a save (``SAVE_STEPS``); a no-op. Fault-injection tests
    replace it to stop a save there, as a kill would."""


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be loaded."""


class CorruptCheckpointError(CheckpointError):
    """A generation whose files do not match its manifest, or hold non-finite weights."""


class LegacyCheckpointError(CheckpointError):
    """A checkpoint of the pickle-based format of torchrl-hcg before this one."""


# ---------------------------------------------------------------------- files
def fsync_path(path: str | os.PathLike) -> None:
    """Flushes a file or a folder to disk (folders: their entries, e.g. after a rename)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError:  # some filesystems refuse fsync on folders
        if not Path(path).is_dir():
            raise
    finally:
        os.close(fd)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Writes ``text`` to ``path`` so that a reader (or a crash) sees the old or the new
    content, never a part: a temporary file in the same folder, fsync, ``os.replace``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_path(path.parent)


def file_sha256(path: str | os.PathLike) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file() and p.name != MANIFEST)


def write_manifest(gen_dir: Path, info: dict[str, Any]) -> dict[str, Any]:
    """Syncs every file under ``gen_dir`` to disk and writes ``MANIFEST.json`` (size and
    sha256 of each, plus ``info``) atomically. Returns the manifest."""
    files = {}
    for p in _files(gen_dir):
        fsync_path(p)
        files[p.relative_to(gen_dir).as_posix()] = {"size": p.stat().st_size, "sha256": file_sha256(p)}
    for d in sorted({p.parent for p in gen_dir.rglob("*")} | {gen_dir}, key=lambda q: -len(q.parts)):
        fsync_path(d)
    fault_point("files_synced")
    manifest = {"format": FORMAT, **info, "files": files}
    atomic_write_text(gen_dir / MANIFEST, json.dumps(manifest, indent=1))
    return manifest


def verify_generation(gen_dir: str | os.PathLike) -> dict[str, Any]:
    """The manifest of ``gen_dir`` once every listed file exists with its size and
    checksum; raises :class:`CorruptCheckpointError` naming the first mismatch."""
    gen_dir = Path(gen_dir)
    try:
        manifest = json.loads((gen_dir / MANIFEST).read_text())
    except FileNotFoundError:
        raise CorruptCheckpointError(f"{gen_dir}: no {MANIFEST} (the save did not finish)") from None
    except (OSError, ValueError) as err:
        raise CorruptCheckpointError(f"{gen_dir}: unreadable {MANIFEST}: {err}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT or not isinstance(
        manifest.get("files"), dict
    ):
        raise CorruptCheckpointError(f"{gen_dir}: {MANIFEST} is not a {FORMAT} manifest")
    for rel, want in manifest["files"].items():
        p = gen_dir / rel
        if ".." in Path(rel).parts or Path(rel).is_absolute():
            raise CorruptCheckpointError(f"{gen_dir}: manifest names a file outside the generation: {rel!r}")
        if not p.is_file():
            raise CorruptCheckpointError(f"{gen_dir}: {rel} is missing")
        size = p.stat().st_size
        if size != want.get("size"):
            raise CorruptCheckpointError(f"{gen_dir}: {rel} has {size} bytes, the manifest says {want.get('size')}")
        if file_sha256(p) != want.get("sha256"):
            raise CorruptCheckpointError(f"{gen_dir}: {rel} does not match its checksum (corrupted)")
    return manifest


# ---------------------------------------------------------------------- safe state
def to_safe(obj: Any) -> Any:
    """``obj`` with numpy arrays and scalars replaced by tensors and Python numbers, so that
    ``torch.load(weights_only=True)`` reads it back (:func:`from_safe` inverts it).

    Examples:
        >>> import numpy as np
        >>> state = np.random.RandomState(0).get_state()
        >>> back = from_safe(to_safe(state))
        >>> back[0], bool((back[1] == state[1]).all()), back[1].dtype
        ('MT19937', True, dtype('uint32'))
    """
    if isinstance(obj, np.ndarray):
        return {"__ndarray__": torch.from_numpy(np.ascontiguousarray(obj).astype(np.int64, copy=False))
                if obj.dtype.kind in "iub" else torch.from_numpy(np.ascontiguousarray(obj)),
                "dtype": obj.dtype.str}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: to_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_safe(v) for v in obj)
    return obj


def from_safe(obj: Any) -> Any:
    """Inverse of :func:`to_safe`."""
    if isinstance(obj, dict):
        if set(obj) == {"__ndarray__", "dtype"}:
            return obj["__ndarray__"].numpy().astype(np.dtype(obj["dtype"]))
        return {k: from_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(from_safe(v) for v in obj)
    return obj


def save_state(obj: Any, path: str | os.PathLike) -> None:
    """``torch.save`` of :func:`to_safe` ``(obj)``, readable with ``weights_only=True``."""
    torch.save(to_safe(obj), path)


def load_state(path: str | os.PathLike) -> Any:
    """Reads a file of :func:`save_state` without running code from it
    (``torch.load(weights_only=True)``: tensors, numbers, strings, containers only)."""
    try:
        return from_safe(torch.load(path, weights_only=True, map_location="cpu"))
    except Exception as err:  # weights_only refuses anything but plain data, by raising
        first = str(err).strip().splitlines()[0] if str(err).strip() else ""
        detail = next((ln.strip() for ln in str(err).splitlines() if "Unsupported global" in ln), first)
        raise CorruptCheckpointError(f"{path}: not a plain-data state file ({type(err).__name__}: {detail})") from err


def non_finite_tensors(state: Any, prefix: str = "") -> list[str]:
    """Names of the floating-point tensors in a nested state that hold NaN or inf."""
    bad = []
    if isinstance(state, torch.Tensor):
        if state.is_floating_point() and state.numel() and not bool(torch.isfinite(state).all()):
            bad.append(prefix or "<tensor>")
    elif isinstance(state, dict):
        for k, v in state.items():
            bad += non_finite_tensors(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(state, (list, tuple)):
        for i, v in enumerate(state):
            bad += non_finite_tensors(v, f"{prefix}[{i}]")
    return bad


# ---------------------------------------------------------------------- replay buffer
def dump_replay_buffer(rb: Any, path: str | os.PathLike) -> None:
    """Writes a TorchRL ``TensorDictReplayBuffer`` (tensor or memmap storage, round-robin
    writer) to ``path``: only the filled rows, as a TensorDict memmap copied leaf by leaf
    (no dense copy of a memmap storage), plus JSON of the length and writer cursor, the
    generator and writer stamps in a ``weights_only`` file and the sampler's ``dumps``.
    Nothing is pickled (TorchRL's ``rb.dumps`` writes the whole capacity and a pickle).

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from torchrl_hcg.data import make_episode_buffer
        >>> rb = make_episode_buffer(capacity=1000, horizon=5)
        >>> _ = rb.extend(TensorDict({"x": torch.ones(3, 5)}, [3, 5]))
        >>> d = tempfile.mkdtemp()
        >>> dump_replay_buffer(rb, d)
        >>> rb2 = make_episode_buffer(capacity=1000, horizon=5)
        >>> load_replay_buffer(rb2, d)
        >>> len(rb2), rb2.storage._storage.shape  # 3 rows written, the full capacity restored
        (15, torch.Size([200, 5]))
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    storage = rb.storage
    writer = rb._writer.state_dict()
    meta: dict[str, Any] = {
        "format": BUFFER_FORMAT,
        "storage": type(storage).__name__,
        "initialized": bool(storage.initialized),
        "len": int(len(storage)),
        "rows": 0,
        "total_shape": None,
        "writer": {"cursor": int(writer["_cursor"]), "write_count": int(writer.get("_write_count", 0))},
        "batch_size": rb._batch_size,
    }
    tensors: dict[str, Any] = {}
    if storage.initialized:
        rows = int(storage._len_along_dim0)
        meta["rows"] = rows
        meta["total_shape"] = list(storage._total_shape)
        if rows:
            # a view of the filled rows; memmap() copies it file by file
            filled = storage._storage[:rows]
            if filled.device is not None and filled.device.type != "cpu":
                # a GPU storage is written from a cpu copy: the files (and their meta.json) are the
                # same whatever the device, and load into a cpu or a GPU buffer
                filled = filled.cpu()
            filled.memmap(path / "rows", copy_existing=True, robust_key=True)
    if writer.get("_generation") is not None:
        tensors["writer_generation"] = writer["_generation"]
    if getattr(rb, "_rng", None) is not None:
        tensors["rng_state"] = rb._rng.get_state()
    transform_state = rb._transform.state_dict() if rb._transform is not None else {}
    if transform_state:
        tensors["transform"] = transform_state
    save_state(tensors, path / "state.pt")
    rb.sampler.dumps(path / "sampler")
    (path / "buffer.json").write_text(json.dumps(meta, indent=1))


def check_memmap_files(root: Path) -> None:
    """Checks, before anything maps them, that the memmap files of a TensorDict memmap folder
    have exactly the bytes their ``meta.json`` shapes and dtypes need. (Mapping a short or
    missing file extends or creates it with zeros: a truncated buffer would load as zeros.)"""
    metas = sorted(root.rglob("meta.json"))
    if not metas:
        raise CorruptCheckpointError(f"{root}: no meta.json (not a TensorDict memmap)")
    for meta_path in metas:
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, ValueError) as err:
            raise CorruptCheckpointError(f"{meta_path}: unreadable: {err}") from err
        for key, leaf in meta.items():
            if not (isinstance(leaf, dict) and "dtype" in leaf and "shape" in leaf):
                continue
            dtype = getattr(torch, str(leaf["dtype"]).removeprefix("torch."), None)
            if not isinstance(dtype, torch.dtype):
                raise CorruptCheckpointError(f"{meta_path}: leaf {key!r} has an unknown dtype {leaf['dtype']!r}")
            need = int(np.prod(leaf["shape"], dtype=np.int64)) * torch.empty((), dtype=dtype).element_size()
            f = meta_path.parent / f"{key}.memmap"
            have = f.stat().st_size if f.is_file() else None
            if have != need:
                state = "missing" if have is None else f"{have} bytes"
                raise CorruptCheckpointError(
                    f"{f}: memmap of {key!r} is {state}, its shape {list(leaf['shape'])} needs {need} bytes"
                )


def load_replay_buffer(rb: Any, path: str | os.PathLike) -> None:
    """Restores a buffer written by :func:`dump_replay_buffer` into ``rb`` (built with the
    same capacity, horizon and sampler): rows, length, the writer's cursor (wrap-around
    included), generator, sampler state. Reads JSON, memmaps and ``weights_only`` files only."""
    path = Path(path)
    try:
        meta = json.loads((path / "buffer.json").read_text())
    except (OSError, ValueError) as err:
        raise CorruptCheckpointError(f"{path}: unreadable buffer.json: {err}") from err
    if meta.get("format") != BUFFER_FORMAT:
        raise CorruptCheckpointError(f"{path}: buffer.json is not a {BUFFER_FORMAT} file")
    storage = rb.storage
    if meta["storage"] != type(storage).__name__:
        logger.info("replay buffer saved from a %s, loaded into a %s", meta["storage"], type(storage).__name__)
    n = int(meta["rows"])
    if n:
        check_memmap_files(path / "rows")
        try:
            rows = TensorDict.load_memmap(path / "rows", allow_pickle=False, robust_key=True)
        except Exception as err:  # a pickled field refused, a malformed meta.json
            raise CorruptCheckpointError(f"{path / 'rows'}: unreadable memmap: {err}") from err
        total = meta["total_shape"]
        if list(rows.batch_size) != [n, *total[1:]]:
            raise CorruptCheckpointError(f"{path}: rows of shape {list(rows.batch_size)}, buffer.json says {n} rows")
        if not storage.initialized:
            if hasattr(storage, "existsok"):
                # a memmap storage's scratch files of the process that wrote the checkpoint:
                # reused and overwritten with the checkpoint's rows below
                existsok, storage.existsok = storage.existsok, True
                try:
                    storage._init(rows[0])
                finally:
                    storage.existsok = existsok
            else:
                storage._init(rows[0])
        if list(storage._total_shape) != total:
            raise CheckpointError(
                f"{path}: the saved buffer has shape {total}, this run's buffer {list(storage._total_shape)} "
                "(replay.size or the env changed)"
            )
        storage._storage[:n].update_(rows)
    storage._len = int(meta["len"])
    state = load_state(path / "state.pt")
    rb._writer.load_state_dict(
        {"_cursor": meta["writer"]["cursor"], "_write_count": meta["writer"]["write_count"],
         "_generation": state.get("writer_generation")}
    )
    if state.get("rng_state") is not None and getattr(rb, "_rng", None) is not None:
        rb._rng.set_state(state["rng_state"])
    if state.get("transform") and rb._transform is not None:
        rb._transform.load_state_dict(state["transform"])
    rb._batch_size = meta["batch_size"]
    try:
        rb.sampler.loads(path / "sampler")
    except Exception as err:  # weights_only refusing a pickle, a malformed state
        raise CorruptCheckpointError(f"{path / 'sampler'}: {type(err).__name__}: {err}") from err
    bump = getattr(storage, "_bump_mutation_revision", None)
    if bump is not None:
        bump()


# ---------------------------------------------------------------------- generations
class CheckpointDir:
    """The checkpoint generations of one run folder (see the module docstring).

    Args:
        run_dir: the run folder (``checkpoint``, ``checkpoints/`` inside it).

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> ckpt = CheckpointDir(tempfile.mkdtemp())
        >>> for epoch in (1, 2, 3):
        ...     _ = ckpt.save(lambda d: (d / "x.txt").write_text(str(epoch)), info={"epoch": epoch})
        >>> gen, manifest = ckpt.find()
        >>> gen.name, manifest["epoch"], [g.name for g in ckpt.generations()]  # the previous one is kept
        ('gen-000003', 3, ['gen-000002', 'gen-000003'])
        >>> (Path(ckpt.run_dir) / "checkpoint" / "x.txt").read_text()
        '3'
    """

    def __init__(self, run_dir: str | os.PathLike) -> None:
        self.run_dir = Path(run_dir)
        self.root = self.run_dir / GENERATIONS
        self.pointer = self.run_dir / POINTER

    # ------------------------------------------------------------------ reading
    def generations(self) -> list[Path]:
        """Generation folders, oldest first (complete or not)."""
        if not self.root.is_dir():
            return []
        gens = [p for p in self.root.iterdir() if p.is_dir() and _GEN_RE.match(p.name)]
        return sorted(gens, key=lambda p: int(_GEN_RE.match(p.name).group(1)))

    def current(self) -> Path | None:
        """The generation the pointer names (``None`` if there is no pointer)."""
        if self.pointer.is_symlink():
            name = Path(os.readlink(self.pointer)).name
        elif (self.root / POINTER_FILE).is_file():
            name = (self.root / POINTER_FILE).read_text().strip()
        else:
            return None
        return self.root / name if _GEN_RE.match(name) else None

    def is_legacy(self) -> bool:
        """Whether the folder holds a checkpoint of the old pickle format (a real folder
        ``checkpoint/`` with ``trainer.pt`` and no manifest)."""
        return (
            self.pointer.is_dir() and not self.pointer.is_symlink() and (self.pointer / "trainer.pt").exists()
        )

    def exists(self) -> bool:
        """Whether there is anything to resume from (a pointer, a generation with a manifest,
        or a legacy checkpoint)."""
        return (
            self.current() is not None
            or any((g / MANIFEST).exists() for g in self.generations())
            or self.is_legacy()
        )

    def candidates(self) -> list[Path]:
        """The pointer's generation first, then the others with a manifest, newest first."""
        cur = self.current()
        rest = [g for g in reversed(self.generations()) if g != cur and (g / MANIFEST).exists()]
        return ([cur] if cur is not None else []) + rest

    def find(self, check: Callable[[Path], None] | None = None) -> tuple[Path, dict[str, Any]]:
        """The newest loadable generation and its manifest: the pointer's if its files match
        the manifest (and ``check(gen)`` passes), else the newest older one that does, with
        a warning per generation skipped.

        Raises:
            FileNotFoundError: no checkpoint at all.
            LegacyCheckpointError: only a checkpoint of the old (pickle) format.
            CorruptCheckpointError: every generation is damaged (the reasons listed).
        """
        cands = self.candidates()
        if not cands:
            if self.is_legacy():
                raise LegacyCheckpointError(
                    f"{self.pointer} was written by an older torchrl-hcg in a pickle-based format, which "
                    "can run code when opened; it is not loaded. Start the run again (overwrite=true), or "
                    "convert it with torchrl_hcg.trainers.checkpoint.convert_legacy(trainer, run_dir) if "
                    "you trust its origin."
                )
            raise FileNotFoundError(
                f"No checkpoint in {self.run_dir}: expected {self.pointer} -> {GENERATIONS}/gen-NNNNNN."
            )
        reasons = []
        for gen in cands:
            try:
                if not gen.is_dir():
                    raise CorruptCheckpointError(f"{gen} is missing")
                manifest = verify_generation(gen)
                if check is not None:
                    check(gen)
            except CorruptCheckpointError as err:
                reasons.append(str(err))
                logger.warning("checkpoint %s is damaged (%s); trying the previous generation", gen.name, err)
                warnings.warn(f"checkpoint generation {gen.name} is damaged: {err}", RuntimeWarning, stacklevel=2)
                continue
            if reasons:
                logger.warning("falling back to checkpoint %s (epoch %s)", gen.name, manifest.get("epoch"))
            return gen, manifest
        raise CorruptCheckpointError(
            f"No loadable checkpoint in {self.run_dir}; every generation is damaged:\n  " + "\n  ".join(reasons)
        )

    # ------------------------------------------------------------------ writing
    def _next_name(self) -> str:
        used = [int(_GEN_RE.match(g.name).group(1)) for g in self.generations()]
        trash = [int(m.group(1)) for p in (self.root.iterdir() if self.root.is_dir() else [])
                 if (m := re.match(r"^\.trash-gen-(\d+)", p.name))]
        return f"gen-{max(used + trash, default=0) + 1:06d}"

    def _switch_pointer(self, gen: Path) -> None:
        tmp = self.run_dir / f".{POINTER}.tmp-{os.getpid()}"
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        try:
            os.symlink(f"{GENERATIONS}/{gen.name}", tmp)
        except OSError:  # no symlinks on this filesystem: a pointer file
            atomic_write_text(self.root / POINTER_FILE, gen.name + "\n")
            return
        if self.pointer.is_dir() and not self.pointer.is_symlink():  # an old-format checkpoint: kept aside
            os.rename(self.pointer, self.root / f"legacy-{time.strftime('%Y%m%d-%H%M%S')}")
        os.replace(tmp, self.pointer)
        fsync_path(self.run_dir)

    def clean(self, keep: set[Path] = frozenset()) -> None:
        """Removes leftovers of interrupted saves and generations not in ``keep`` (or named
        by the pointer): each is renamed to ``.trash-*`` in one step, then deleted."""
        if not self.root.is_dir():
            return
        cur = self.current()
        keep = {Path(k).name for k in keep} | ({cur.name} if cur is not None else set())
        for gen in self.generations():
            if gen.name not in keep:
                trash = self.root / f".trash-{gen.name}-{time.time_ns()}"
                os.rename(gen, trash)
                fault_point("old_generation_renamed")
        for p in self.root.iterdir():
            if p.name.startswith(".trash-"):
                shutil.rmtree(p, ignore_errors=True)
            elif p.name.startswith(f".{MANIFEST}.tmp-") or p.name.startswith(f".{POINTER_FILE}.tmp-"):
                p.unlink(missing_ok=True)
        for p in self.run_dir.glob(f".{POINTER}.tmp-*"):
            p.unlink(missing_ok=True)
        fsync_path(self.root)

    def save(self, write: Callable[[Path], Any], info: dict[str, Any], *, keep: Path | None = None) -> Path:
        """Writes a new generation with ``write(folder)``, commits it and returns its folder.

        ``keep`` is the last generation known to be good (the one loaded or saved before);
        it and the new one remain, older ones are removed. By default the generation the
        pointer named before this save is kept.
        """
        self.root.mkdir(parents=True, exist_ok=True)
        previous = keep if keep is not None else self.current()
        gen = self.root / self._next_name()
        gen.mkdir()
        fsync_path(self.root)
        fault_point("generation_created")
        write(gen)
        fault_point("state_written")
        write_manifest(gen, {**info, "created": time.time()})
        fault_point("manifest_written")
        self._switch_pointer(gen)
        fault_point("pointer_switched")
        self.clean({gen} | ({previous} if previous is not None else set()))
        fault_point("pruned")
        return gen

    def remove_all(self) -> None:
        """Deletes every generation and the pointer (``overwrite=true``)."""
        if self.pointer.is_symlink() or self.pointer.is_file():
            self.pointer.unlink()
        elif self.pointer.is_dir():
            shutil.rmtree(self.pointer)
        if self.root.is_dir():
            shutil.rmtree(self.root)


def has_checkpoint(run_dir: str | os.PathLike) -> bool:
    """Whether ``run_dir`` holds a checkpoint to resume from (any format).

    Examples:
        >>> import tempfile
        >>> has_checkpoint(tempfile.mkdtemp())
        False
    """
    return CheckpointDir(run_dir).exists()


def convert_legacy(trainer: Any, run_dir: str | os.PathLike) -> Path:
    """Converts a checkpoint of the old pickle-based format (``run_dir/checkpoint/`` with
    ``trainer.pt`` and TorchRL's ``rb.dumps``) into a generation of this format.

    **This unpickles the old files, which can run any code they hold: call it only on a
    run folder you trust** (never on one you received). Neither ``resume=`` nor
    :func:`~torchrl_hcg.trainers.run.load_run` ever calls it. ``trainer`` must be built
    from the run's config; it is loaded, and the old folder is moved to
    ``checkpoints/legacy-<time>`` (kept, not deleted). Returns the new generation.
    """
    ckpt = CheckpointDir(run_dir)
    if not ckpt.is_legacy():
        raise CheckpointError(f"{ckpt.pointer} is not a legacy checkpoint.")
    old = ckpt.pointer
    trainer.replay_buffer.loads(old / "replay_buffer")
    trainer.load_state_dict(torch.load(old / "trainer.pt", weights_only=False))  # trusted by the caller
    ckpt.root.mkdir(parents=True, exist_ok=True)
    os.rename(old, ckpt.root / f"legacy-{time.strftime('%Y%m%d-%H%M%S')}")
    return trainer.save_checkpoint(ckpt.run_dir)
