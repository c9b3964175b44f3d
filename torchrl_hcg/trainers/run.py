"""One training run from a resolved config: run folder, resume, logging, trainer, train.

This is the body of ``recipes/ddpg_hcg.py``; it lives in the library so that hydra launchers
that pickle the task function (submitit, Ray) pickle a reference to it, and so that any
script can start a run from a config.

What a run folder guarantees (``docs/architecture.md``, "The run folder"):

* the whole config is validated before any file is touched;
* a fresh run never replaces a run already in its folder, unless ``overwrite=true``;
* one process at a time writes a run folder (:class:`~torchrl_hcg.trainers.runlock.RunLock`);
* a resume accepts only overrides that can change safely (:data:`RESUME_SAFE_FIELDS`) and
  writes nothing before its checkpoint is loaded;
* checkpoints are crash-safe and pickle-free (:mod:`torchrl_hcg.trainers.checkpoint`);
* a NaN or inf stops the run without touching the last checkpoint
  (:mod:`torchrl_hcg.trainers.finite`).
"""
from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import faiss
import torch
from omegaconf import DictConfig, ListConfig, OmegaConf

from torchrl_hcg.trainers.builder import build_trainer, validate_config
from torchrl_hcg.trainers.checkpoint import GENERATIONS, POINTER, CheckpointDir, atomic_write_text
from torchrl_hcg.trainers.config import RecipeConfig
from torchrl_hcg.trainers.ddpg import GoalDDPGTrainer
from torchrl_hcg.trainers.runlock import RunLock
from torchrl_hcg.utils.provenance import PROVENANCE, record_segment
from torchrl_hcg.utils.run_logger import RunLogger

logger = logging.getLogger("ddpg_hcg")

#: config fields a resume may change (a field, or every field below a section); any other
#: override that differs from the run's saved config is refused
RESUME_SAFE_FIELDS = (
    "trainer.epochs",
    "trainer.test_episodes",
    "trainer.eval_envs",
    "trainer.checkpoint_every",
    "logger",
    "threads",
    # the learner's device: checkpoints load on any device (a run saved on a GPU resumes on a
    # machine without one with device=cpu); the numbers after the resume then differ from an
    # uninterrupted run's by the devices' rounding
    "device",
    # how the episodes are gathered, not which: a run may continue overlapped, or on a Ray cluster
    # (the training envs are rewound when the collector has the saved one's layout, else reseeded)
    "env.collection",
    "env.backend",
    "env.ray_address",
)
#: :func:`load_run`'s default overrides: one in-process collector worker, no Ray
INSPECT_OVERRIDES = ("env.num_workers=1", "env.collection=sync", "env.backend=local", "env.ray_address=null")
#: command-line keys that select the run rather than configure it
_RUN_SELECTORS = ("resume", "overwrite")
#: files a run writes in its folder; ``overwrite=true`` removes them before the new run starts
RUN_FILES = (
    "metrics.jsonl", "metrics.csv", "torchrl_csv", "success_rate.png", "DONE.json", "replay_memmap",
    POINTER, GENERATIONS, PROVENANCE,
)


def _strip(run_dir: Path) -> Path:
    """The run folder of a path that may name its ``checkpoint`` pointer or a generation."""
    if run_dir.name == POINTER or run_dir.name == GENERATIONS:
        return run_dir.parent
    if run_dir.parent.name == GENERATIONS:
        return run_dir.parent.parent
    return run_dir


def run_folder(cfg: DictConfig) -> Path:
    """The folder a config's run writes: ``resume`` when it names a path, else ``logger.run_dir``."""
    resume = cfg.get("resume")
    if resume and resume != "auto":
        return _strip(Path(str(resume)))
    return Path(str(cfg.logger.run_dir))


def holds_run(run_dir: str | os.PathLike) -> bool:
    """Whether ``run_dir`` holds a run a fresh run would destroy: a checkpoint or logged metrics.

    Examples:
        >>> import tempfile
        >>> holds_run(tempfile.mkdtemp())
        False
    """
    run_dir = Path(run_dir)
    return CheckpointDir(run_dir).exists() or RunLogger.has_metrics(run_dir)


def _override_key(item: str) -> tuple[str, str]:
    """``(key, form)`` of a hydra override ``key=value``, ``+key=value``, ``++key=value``, ``~key``."""
    form = "~" if item.startswith("~") else "+" if item.startswith("+") else ""
    key = item.lstrip("+~").split("=", 1)[0].strip()
    return key, form


def _parse_overrides(items: Sequence[str]) -> list[tuple[str, str, Any]]:
    """``(key, form, value)`` of each override, parsed as hydra parses a command line
    (``[16,16]``, ``{a: 1}``, quoted strings, ``null``); OmegaConf's dotlist if hydra
    cannot parse one."""
    try:
        from hydra.core.override_parser.overrides_parser import OverridesParser

        out = []
        for o in OverridesParser.create().parse_overrides(list(items)):
            form = "~" if o.is_delete() else "+" if (o.is_add() or o.is_force_add()) else ""
            out.append((o.key_or_group, form, None if o.is_delete() else o.value()))
        return out
    except Exception:  # not hydra's grammar: the dotlist reading
        out = []
        for item in items:
            key, form = _override_key(item)
            value = None if form == "~" else OmegaConf.select(OmegaConf.from_dotlist([item.lstrip("+")]), key)
            out.append((key, form, _plain(value)))
        return out


def _is_safe(key: str) -> bool:
    return any(key == f or key.startswith(f + ".") for f in RESUME_SAFE_FIELDS)


def _plain(node: Any) -> Any:
    if isinstance(node, (DictConfig, ListConfig)):
        return OmegaConf.to_container(node, resolve=True)
    return node


def _leaves(node: Any, prefix: str = "") -> dict[str, Any]:
    """Dotted leaf keys of a (plain) nested dict and their values."""
    if isinstance(node, dict):
        out: dict[str, Any] = {}
        for k, v in node.items():
            out.update(_leaves(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: node}


def check_resume_overrides(
    saved: DictConfig, overrides: Sequence[str], composed: DictConfig | None = None
) -> DictConfig:
    """The command-line ``overrides`` of a resume as a config, once each either sets a field
    of :data:`RESUME_SAFE_FIELDS` or repeats the run's ``saved`` value (a relaunched sweep
    passes its whole command line again).

    A config-group choice on the command line (``scale=w2``) is no field: what it sets is
    checked in ``composed``, the config the command composed, where every field that differs
    from the schema's default without an explicit override of its own came from the chosen
    presets; each must equal the run's saved value. So the run's own command, presets
    included, resumes it, and a preset that would change the run is refused. (A preset whose
    fields are all overridden or at their defaults changes nothing and passes; the resumed run
    is the saved one either way.)

    Raises:
        ValueError: listing every override that would change another field (the env, the
            replay kind, network sizes...), which would mix two setups in one run folder.

    Examples:
        >>> saved = OmegaConf.create({"seed": 0, "env": {"name": "A"}, "trainer": {"epochs": 2}})
        >>> check_resume_overrides(saved, ["trainer.epochs=5", "seed=0"]).trainer.epochs
        5
        >>> try:
        ...     check_resume_overrides(saved, ["env.name=B", "seed=1"])
        ... except ValueError as err:
        ...     print(str(err).splitlines()[1:3])
        ['  env.name: B (the run has A)', '  seed: 1 (the run has 0)']
    """
    schema = OmegaConf.structured(RecipeConfig)
    items = [o for o in overrides if _override_key(o)[0].split(".")[0] not in (*_RUN_SELECTORS, "hydra")]
    # a group choice ("scale=w2": no dot, not a field of the schema) selects presets: checked below
    groups = [o for o in items if "." not in _override_key(o)[0] and _override_key(o)[0] not in schema]
    items = [o for o in items if o not in groups]
    parsed = _parse_overrides(items)
    cli = OmegaConf.create({})
    for key, form, value in parsed:
        if form != "~":
            OmegaConf.update(cli, key, value, force_add=True)
    merged = OmegaConf.merge(saved, cli)
    refused = []
    missing = object()
    for key, form, _ in parsed:
        if _is_safe(key):
            continue
        old = _plain(OmegaConf.select(saved, key, default=missing))
        if form == "~":
            if old is not missing:
                refused.append(f"  {key}: removed (the run has {old!r})")
            continue
        new = _plain(OmegaConf.select(merged, key, default=missing))
        if old is missing:
            refused.append(f"  {key}: {new!r} (not in the run's config)")
        elif new != old:
            refused.append(f"  {key}: {new} (the run has {old})")
    if composed is not None and groups:
        explicit = {key for key, _, _ in parsed}
        defaults = _leaves(OmegaConf.to_container(schema, resolve=False))
        for key, new in _leaves(OmegaConf.to_container(composed, resolve=False)).items():
            if key in explicit or _is_safe(key) or key.split(".")[0] in (*_RUN_SELECTORS, "hydra"):
                continue
            if key in defaults and new == defaults[key]:
                continue
            old = _plain(OmegaConf.select(saved, key, default=missing))
            if old is missing or new != old:
                what = "not in the run's config" if old is missing else f"the run has {old}"
                refused.append(f"  {key}: {new} (from {', '.join(groups)}) ({what})")
    if refused:
        raise ValueError(
            "A resume continues the run as it was configured; these overrides would change it:\n"
            + "\n".join(refused)
            + "\nOn resume only these may change: "
            + ", ".join(f + ".*" if f == "logger" else f for f in RESUME_SAFE_FIELDS)
            + ". Start a new run (another logger.run_dir) to change the others."
        )
    return cli


def resolve_run(cfg: DictConfig, cli_overrides: Sequence[str] = ()) -> tuple[DictConfig, Path]:
    """The config and folder of a run, after ``resume`` is applied. Writes nothing.

    * ``resume=null``: a fresh run in ``logger.run_dir``; refused if that folder holds a
      run (a checkpoint or logged metrics) unless ``overwrite=true``.
    * ``resume=PATH`` (a run folder or its ``checkpoint``): the config saved in that
      folder, with ``cli_overrides`` (the command line's ``key=value`` list) on top; only
      :data:`RESUME_SAFE_FIELDS` may differ from the saved values
      (:func:`check_resume_overrides`).
    * ``resume=auto``: ``resume=logger.run_dir`` if that folder holds a checkpoint, else a
      fresh run there; a re-launched sweep thereby continues where it stopped.

    The whole config is validated first (:func:`~torchrl_hcg.trainers.validate_config`).

    Raises:
        ValueError: an invalid config, ``overwrite`` with ``resume``, or a refused override.
        FileExistsError: a fresh run into a folder holding a run.
        FileNotFoundError: ``resume=PATH`` names no run folder or one without a checkpoint.
    """
    cfg = validate_config(cfg)
    overwrite = bool(cfg.get("overwrite") or False)
    resume = cfg.get("resume")
    if overwrite and resume:
        raise ValueError(f"overwrite=true starts the run again; it cannot be combined with resume={resume}.")
    run_dir = run_folder(cfg)
    if resume == "auto":
        resume = str(run_dir) if CheckpointDir(run_dir).exists() else None
    if not resume:
        if holds_run(run_dir) and not overwrite:
            how = (
                f"Continue it with resume={run_dir} (or resume=auto), replace it"
                if CheckpointDir(run_dir).exists()
                else "It has logged metrics but no checkpoint to continue from; replace it"
            )
            raise FileExistsError(
                f"{run_dir} already holds a run. {how} with overwrite=true, or choose another logger.run_dir."
            )
        cfg = cfg.copy()
        cfg.resume = None
        return cfg, run_dir
    if not (run_dir / "config.yaml").exists():
        raise FileNotFoundError(f"resume={resume}: no config.yaml in {run_dir} (not a run folder)")
    if not CheckpointDir(run_dir).exists():
        raise FileNotFoundError(f"resume={resume}: {run_dir} holds no checkpoint to continue from")
    saved = OmegaConf.load(run_dir / "config.yaml")
    cli = check_resume_overrides(saved, cli_overrides, composed=cfg)
    cfg = OmegaConf.merge(saved, cli, {"resume": str(run_dir), "overwrite": False, "logger": {"run_dir": str(run_dir)}})
    return validate_config(cfg), run_dir


def _clear_run(run_dir: Path) -> None:
    for name in RUN_FILES:
        p = run_dir / name
        if p.is_symlink() or p.is_file():
            p.unlink()
        elif p.is_dir():
            shutil.rmtree(p)


def _log_into(run_dir: Path) -> None:
    """Under a single hydra run, moves this process's log file into ``run_dir`` when hydra
    opened it elsewhere (``resume=PATH`` resolves ``hydra.run.dir`` from the default
    ``logger.run_dir``), and removes the folder hydra made for it if nothing else is in it."""
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        if not HydraConfig.initialized() or HydraConfig.get().mode == RunMode.MULTIRUN:
            return  # a sweep's job folders are where the user asked for them (hydra.sweep.dir)
        out = Path(HydraConfig.get().runtime.output_dir).resolve()
    except Exception:  # no hydra run
        return
    if out == run_dir.resolve():
        return
    root = logging.getLogger()
    moved = set()
    for h in list(root.handlers):
        if isinstance(h, logging.FileHandler) and Path(h.baseFilename).resolve().parent == out:
            name = Path(h.baseFilename).name
            h.flush()
            with open(run_dir / name, "a") as dst, open(h.baseFilename) as src:
                dst.write(src.read())  # what this process logged so far
            new = logging.FileHandler(run_dir / name, mode="a")
            new.setFormatter(h.formatter)
            new.setLevel(h.level)
            root.removeHandler(h)
            h.close()
            root.addHandler(new)
            moved.add(name)
    if moved and out.is_dir() and {p.name for p in out.iterdir()} <= {".hydra", *moved}:
        shutil.rmtree(out, ignore_errors=True)
        cwd = Path.cwd().resolve()
        parent = out.parent
        while parent != cwd and cwd in parent.parents and parent.is_dir() and not any(parent.iterdir()):
            parent.rmdir()
            parent = parent.parent
        logger.info("log file moved into the run folder %s", run_dir)


def train_from_config(
    cfg: DictConfig,
    *,
    cli_overrides: Sequence[str] = (),
    on_start: Callable[[DictConfig, GoalDDPGTrainer], None] | None = None,
    on_cycle: Callable | None = None,
    on_epoch: Callable | None = None,
) -> list[dict]:
    """Trains one run as ``cfg`` says (the schema: :mod:`torchrl_hcg.trainers.config`) and returns the
    per-epoch metrics. ``on_start(run_cfg, trainer)`` is called once the run's config is
    resolved and its checkpoint loaded (a resume's config is the saved one: drive progress
    bars from it), ``on_cycle(trainer)`` and ``on_epoch(trainer, metrics)`` after every
    cycle and epoch.

    Every epoch is logged to ``run_dir`` (metrics.csv, metrics.jsonl, TorchRL CSV, offline
    wandb, success_rate.png) and checkpointed to ``run_dir/checkpoints`` (``checkpoint``
    points at the last one); see :func:`resolve_run` for ``resume`` and ``overwrite``. The
    run holds ``run_dir/run.lock`` throughout: a second process on the folder fails at once.
    Files are written in this order: lock (and, under hydra, the process's log file),
    (resume: checkpoint loaded), ``config.yaml``, a line of ``provenance.jsonl`` (the commit,
    CPU and library versions of this process: :mod:`torchrl_hcg.utils.provenance`), metrics;
    an error before that leaves the run's files as they were.

    Raises:
        ~torchrl_hcg.trainers.runlock.RunLockedError: another process holds the folder.
        ~torchrl_hcg.trainers.finite.NonFiniteError: a NaN/inf stopped the run.
    """
    cfg = validate_config(cfg)  # the schema's defaults, types and choices (torchrl_hcg/trainers/config.py)
    resolve_run(cfg, cli_overrides)  # every refusal before the folder is created
    auto = cfg.get("resume") == "auto"
    with RunLock(run_folder(cfg)):
        cfg, run_dir = resolve_run(cfg, cli_overrides)  # again under the lock: nothing changed since
        resuming = bool(cfg.resume)
        _log_into(run_dir)
        if auto:
            logger.info("resume=auto: %s %s", "continuing" if resuming else "starting", run_dir)
        torch.set_num_threads(int(cfg.threads))
        faiss.omp_set_num_threads(int(cfg.threads))  # OpenMP waiting on a busy core costs 5x in queries

        def epoch_done(trainer, metrics: dict) -> None:
            logger.info(
                "epoch %d  env_steps %d  success %.3f  updates/s %.1f",
                metrics["epoch"], metrics["env_steps"], metrics["eval/success_rate"], metrics["time/updates_per_s"],
            )
            if on_epoch is not None:
                on_epoch(trainer, metrics)

        run_logger = None
        trainer = build_trainer(cfg, run_dir=run_dir, on_cycle=on_cycle, on_epoch=epoch_done)
        try:
            if resuming:
                trainer.load_checkpoint(run_dir)
            else:
                if cfg.get("overwrite"):
                    logger.warning("overwrite=true: removing the run in %s", run_dir)
                _clear_run(run_dir)  # nothing of a run is left here (checked above): stale scratch only
            atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
            record_segment(
                run_dir, "resume" if resuming else "start", env_steps=int(trainer.counters.env_steps),
                threads=int(cfg.threads), device=str(cfg.device),
            )
            if resuming:
                logger.info("resuming %s with overrides %s", run_dir, list(cli_overrides))
            run_logger = RunLogger(
                run_dir,
                backends=list(cfg.logger.backends),
                project=cfg.logger.project,
                exp_name=f"{cfg.env.name}_{cfg.replay.kind}_seed{cfg.seed}_{run_dir.name}",
                wandb_mode=cfg.logger.wandb_mode,
                config=OmegaConf.to_container(cfg, resolve=True),
                resume=resuming,
            )
            if resuming:
                run_logger.truncate(trainer.counters.env_steps)
            trainer.run_logger = run_logger
            if on_start is not None:
                on_start(cfg, trainer)
            history = trainer.train()
        finally:
            trainer.collector.shutdown()
            if run_logger is not None:
                run_logger.close()
    logger.info("run folder: %s (metrics.csv, metrics.jsonl, success_rate.png, checkpoint/)", run_dir)
    return history


def load_run(
    run_dir: str | Path,
    overrides: Sequence[str] = INSPECT_OVERRIDES,
    *,
    rebuild_index: bool = True,
) -> GoalDDPGTrainer:
    """The trainer of a finished or interrupted run, restored from its last checkpoint, to
    evaluate or inspect (its actor, critic, buffer, sampler and counters).

    The run's saved ``config.yaml`` is used with ``overrides`` (``key=value``) on top: by
    default one in-process collector worker (``sync``, no Ray), since inspecting a run does not
    need the workers it trained with. Nothing is logged or checkpointed to ``run_dir``, and nothing in it is
    unpickled: a run folder received from someone else can be opened (its checkpoint is
    read as JSON, memmaps and ``weights_only`` tensors, its manifest checked). With
    ``rebuild_index``, hooks that hold derived data (the HCG neighbour index) rebuild it
    from the restored buffer, so the loss's bound can be evaluated at once: the index the
    run held at its checkpoint (from the rows its last build read, as a resume does), or a
    fresh build for a checkpoint without that record. Call
    ``trainer.collector.shutdown()`` when done.

    Raises:
        FileNotFoundError: if ``run_dir`` (or its ``checkpoint``) has no ``config.yaml``
            or no checkpoint.
        ~torchrl_hcg.trainers.checkpoint.CheckpointError: if every checkpoint generation is
            damaged, or the checkpoint is of the old pickle format.

    Examples:
        >>> import tempfile
        >>> from omegaconf import OmegaConf
        >>> d = tempfile.mkdtemp()
        >>> cfg = OmegaConf.create({"env": {"name": "PointMassGoal-v0"}, "replay": {"size": 2000},
        ...     "model": {"hidden": [16]}, "trainer": {"epochs": 1, "cycles_per_epoch": 1, "updates_per_cycle": 2,
        ...     "batch_size": 16, "test_episodes": 1}})
        >>> OmegaConf.save(cfg, f"{d}/config.yaml")
        >>> build_trainer(cfg, run_dir=d).train()[-1]["env_steps"]
        50
        >>> trainer = load_run(d)
        >>> trainer.counters.env_steps, trainer.evaluate()["eval/success_rate"] >= 0.0
        (50, True)
        >>> trainer.collector.shutdown()
    """
    run_dir = _strip(Path(run_dir))
    if not (run_dir / "config.yaml").exists():
        raise FileNotFoundError(f"load_run: no config.yaml in {run_dir} (not a run folder)")
    cfg = OmegaConf.merge(OmegaConf.load(run_dir / "config.yaml"), OmegaConf.from_dotlist(list(overrides)))
    cfg.resume = None
    cfg.overwrite = False
    trainer = build_trainer(validate_config(cfg))
    try:
        trainer.load_checkpoint(run_dir)
    except Exception:
        trainer.collector.shutdown()
        raise
    if rebuild_index:
        for hook in trainer.hooks:
            if hasattr(hook, "rebuild"):
                hook.rebuild(trainer)
    return trainer
