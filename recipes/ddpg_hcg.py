"""Train DDPG with HER (and, with later replay kinds, HCG) on a goal task.

    python recipes/ddpg_hcg.py env.name=FetchPush-v4 replay.kind=her seed=3
    python recipes/ddpg_hcg.py resume=runs/FetchPush-v4/her/seed3_...   # continue a run

The recipe only wires library parts together; the algorithm lives in ``torchrl_hcg``.
"""
from __future__ import annotations

import logging
from pathlib import Path

import faiss
import hydra
from hydra.core.hydra_config import HydraConfig
import torch
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

from torchrl_hcg.trainers import build_trainer, validate_config
from torchrl_hcg.utils import RunLogger

log = logging.getLogger("ddpg_hcg")


@hydra.main(config_path="config", config_name="ddpg_hcg", version_base=None)
def main(cfg: DictConfig) -> dict:
    validate_config(cfg)
    torch.set_num_threads(int(cfg.threads))
    faiss.omp_set_num_threads(int(cfg.threads))  # OpenMP waiting on a busy core costs 5x in queries
    run_dir = Path(cfg.resume) if cfg.resume else Path(cfg.logger.run_dir)
    if run_dir.name == "checkpoint":
        run_dir = run_dir.parent
    run_dir.mkdir(parents=True, exist_ok=True)
    if cfg.resume:
        # the saved config, with this command line's overrides on top (e.g. more epochs)
        saved = OmegaConf.load(run_dir / "config.yaml")
        cli = OmegaConf.from_dotlist(list(HydraConfig.get().overrides.task))
        cfg = OmegaConf.merge(saved, cli, {"resume": str(run_dir), "logger": {"run_dir": str(run_dir)}})
        validate_config(cfg)
    OmegaConf.save(cfg, run_dir / "config.yaml", resolve=True)
    exp_name = f"{cfg.env.name}_{cfg.replay.kind}_seed{cfg.seed}_{run_dir.name}"
    run_logger = RunLogger(
        run_dir,
        backends=list(cfg.logger.backends),
        project=cfg.logger.project,
        exp_name=exp_name,
        wandb_mode=cfg.logger.wandb_mode,
        config=OmegaConf.to_container(cfg, resolve=True),
        resume=bool(cfg.resume),
    )
    bar = tqdm(total=cfg.trainer.epochs * cfg.trainer.cycles_per_epoch, disable=not cfg.logger.progress, unit="cycle")
    last = {"eval/success_rate": float("nan")}

    def on_cycle(trainer) -> None:
        c = trainer.counters
        bar.update(1)
        bar.set_description(f"epoch {c.epoch + 1}/{cfg.trainer.epochs}")
        bar.set_postfix(env_steps=c.env_steps, success=f"{last['eval/success_rate']:.2f}")

    def on_epoch(trainer, metrics: dict) -> None:
        last.update(metrics)
        log.info(
            "epoch %d  env_steps %d  success %.3f  updates/s %.1f",
            metrics["epoch"], metrics["env_steps"], metrics["eval/success_rate"], metrics["time/updates_per_s"],
        )

    trainer = build_trainer(cfg, run_dir=run_dir, run_logger=run_logger, on_cycle=on_cycle, on_epoch=on_epoch)
    if cfg.resume:
        trainer.load_checkpoint(run_dir)
        run_logger.truncate(trainer.counters.env_steps)
        bar.update(trainer.counters.epoch * cfg.trainer.cycles_per_epoch)
    try:
        history = trainer.train()
    finally:
        bar.close()
        trainer.collector.shutdown()
        run_logger.close()
    final = history[-1] if history else {}
    log.info("run folder: %s (metrics.csv, metrics.jsonl, success_rate.png, checkpoint/)", run_dir)
    return final


if __name__ == "__main__":
    main()
