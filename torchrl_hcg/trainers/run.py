"""One training run from a resolved config: run folder, resume, logging, trainer, train.

This is the body of ``recipes/ddpg_hcg.py``; it lives in the library so that hydra launchers
that pickle the task function (submitit, Ray) pickle a reference to it, and so that any
script can start a run from a config.
"""
from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path

import faiss
import torch
from omegaconf import DictConfig, OmegaConf

from torchrl_hcg.trainers.builder import build_trainer, validate_config
from torchrl_hcg.trainers.ddpg import GoalDDPGTrainer
from torchrl_hcg.utils.run_logger import RunLogger

logger = logging.getLogger("ddpg_hcg")


def resolve_run(cfg: DictConfig, cli_overrides: Sequence[str] = ()) -> tuple[DictConfig, Path]:
    """The config and folder of a run, after ``resume`` is applied.

    * ``resume=null``: a fresh run in ``logger.run_dir``.
    * ``resume=PATH`` (a run folder or its ``checkpoint/``): the config saved in that folder,
      with ``cli_overrides`` (the command line's ``key=value`` list, e.g. more epochs) on top.
    * ``resume=auto``: ``resume=logger.run_dir`` if that folder holds a checkpoint, else a
      fresh run there; a re-launched sweep thereby continues where it stopped.

    The returned config is saved (resolved) to ``run_dir/config.yaml``.
    """
    validate_config(cfg)
    if cfg.resume == "auto":
        found = (Path(cfg.logger.run_dir) / "checkpoint" / "trainer.pt").exists()
        cfg.resume = str(cfg.logger.run_dir) if found else None
        logger.info("resume=auto: %s %s", "continuing" if found else "starting", cfg.logger.run_dir)
    run_dir = Path(cfg.resume) if cfg.resume else Path(cfg.logger.run_dir)
    if run_dir.name == "checkpoint":
        run_dir = run_dir.parent
    if cfg.resume:
        if not (run_dir / "config.yaml").exists():
            raise FileNotFoundError(f"resume={cfg.resume}: no config.yaml in {run_dir} (not a run folder)")
        saved = OmegaConf.load(run_dir / "config.yaml")
        cli = OmegaConf.from_dotlist([o for o in cli_overrides if not o.lstrip("+~").startswith("resume=")])
        cfg = OmegaConf.merge(saved, cli, {"resume": str(run_dir), "logger": {"run_dir": str(run_dir)}})
        validate_config(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(cfg, run_dir / "config.yaml", resolve=True)
    return cfg, run_dir


def train_from_config(
    cfg: DictConfig,
    *,
    cli_overrides: Sequence[str] = (),
    on_cycle: Callable | None = None,
    on_epoch: Callable | None = None,
) -> list[dict]:
    """Trains one run as ``cfg`` says (see ``recipes/config/ddpg_hcg.yaml``) and returns the
    per-epoch metrics. ``on_cycle(trainer)`` and ``on_epoch(trainer, metrics)`` are called
    after every cycle and epoch (the recipe drives its progress bar with them).

    Every epoch is logged to ``run_dir`` (metrics.csv, metrics.jsonl, TorchRL CSV, offline
    wandb, success_rate.png) and checkpointed to ``run_dir/checkpoint``; see
    :func:`resolve_run` for ``resume``.
    """
    cfg, run_dir = resolve_run(cfg, cli_overrides)
    torch.set_num_threads(int(cfg.threads))
    faiss.omp_set_num_threads(int(cfg.threads))  # OpenMP waiting on a busy core costs 5x in queries
    run_logger = RunLogger(
        run_dir,
        backends=list(cfg.logger.backends),
        project=cfg.logger.project,
        exp_name=f"{cfg.env.name}_{cfg.replay.kind}_seed{cfg.seed}_{run_dir.name}",
        wandb_mode=cfg.logger.wandb_mode,
        config=OmegaConf.to_container(cfg, resolve=True),
        resume=bool(cfg.resume),
    )

    def epoch_done(trainer, metrics: dict) -> None:
        logger.info(
            "epoch %d  env_steps %d  success %.3f  updates/s %.1f",
            metrics["epoch"], metrics["env_steps"], metrics["eval/success_rate"], metrics["time/updates_per_s"],
        )
        if on_epoch is not None:
            on_epoch(trainer, metrics)

    trainer = build_trainer(cfg, run_dir=run_dir, run_logger=run_logger, on_cycle=on_cycle, on_epoch=epoch_done)
    try:
        if cfg.resume:
            trainer.load_checkpoint(run_dir)
            run_logger.truncate(trainer.counters.env_steps)
        history = trainer.train()
    finally:
        trainer.collector.shutdown()
        run_logger.close()
    logger.info("run folder: %s (metrics.csv, metrics.jsonl, success_rate.png, checkpoint/)", run_dir)
    return history


def load_run(
    run_dir: str | Path,
    overrides: Sequence[str] = ("env.num_workers=1",),
    *,
    rebuild_index: bool = True,
) -> GoalDDPGTrainer:
    """The trainer of a finished or interrupted run, restored from its last checkpoint, to
    evaluate or inspect (its actor, critic, buffer, sampler and counters).

    The run's saved ``config.yaml`` is used with ``overrides`` (``key=value``) on top: by
    default one collector worker, since inspecting a run does not need the workers it
    trained with. Nothing is logged or checkpointed to ``run_dir``. With
    ``rebuild_index``, hooks that hold derived data (the HCG neighbour index) rebuild it
    from the restored buffer, so the loss's bound can be evaluated at once. Call
    ``trainer.collector.shutdown()`` when done.

    Raises:
        FileNotFoundError: if ``run_dir`` (or its ``checkpoint/``) has no ``config.yaml``
            or no checkpoint.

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
    run_dir = Path(run_dir)
    if run_dir.name == "checkpoint":
        run_dir = run_dir.parent
    if not (run_dir / "config.yaml").exists():
        raise FileNotFoundError(f"load_run: no config.yaml in {run_dir} (not a run folder)")
    cfg = OmegaConf.merge(OmegaConf.load(run_dir / "config.yaml"), OmegaConf.from_dotlist(list(overrides)))
    cfg.resume = None
    validate_config(cfg)
    trainer = build_trainer(cfg)
    try:
        trainer.load_checkpoint(run_dir)
    except FileNotFoundError:
        trainer.collector.shutdown()
        raise
    if rebuild_index:
        for hook in trainer.hooks:
            if hasattr(hook, "rebuild"):
                hook.rebuild(trainer)
    return trainer
