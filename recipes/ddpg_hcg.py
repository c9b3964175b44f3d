"""Train DDPG with HER, HCG, EBP or CHER replay on a goal task.

    python recipes/ddpg_hcg.py env.name=FetchPush-v4 replay.kind=her seed=3
    python recipes/ddpg_hcg.py resume=runs/FetchPush-v4/her/seed3_...   # continue a run
    python recipes/ddpg_hcg.py -m env.name=FetchPush-v4,FetchSlide-v4 replay.kind=her,hcg seed=0,1,2 \\
        resume=auto 'logger.run_dir=runs/grid/${env.name}/${replay.kind}/seed${seed}'  # a resumable grid

The recipe only wires library parts together; the algorithm lives in ``torchrl_hcg``.
"""
from __future__ import annotations

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig
from tqdm import tqdm

from torchrl_hcg.trainers.run import train_from_config  # importing the trainers registers the config schema
from torchrl_hcg.utils.signals import exit_on_termination


@hydra.main(config_path="config", config_name="ddpg_hcg", version_base=None)
def main(cfg: DictConfig) -> dict:
    state = {"bar": None, "success": float("nan"), "progress": bool(cfg.logger.progress)}

    def on_start(run_cfg: DictConfig, trainer) -> None:
        state["progress"] = bool(run_cfg.logger.progress)  # a resume's config is the saved one

    def on_cycle(trainer) -> None:
        c = trainer.counters
        per_epoch = trainer.config.cycles_per_epoch
        if state["bar"] is None:  # created at the first cycle, so a resumed run starts where it stopped
            state["bar"] = tqdm(total=trainer.config.epochs * per_epoch, initial=c.epoch * per_epoch + c.cycle - 1,
                                disable=not state["progress"], unit="cycle")
        bar = state["bar"]
        bar.update(1)
        bar.set_description(f"epoch {c.epoch + 1}/{trainer.config.epochs}")
        bar.set_postfix(env_steps=c.env_steps, success=f"{state['success']:.2f}")

    def on_epoch(trainer, metrics: dict) -> None:
        state["success"] = metrics["eval/success_rate"]

    try:
        with exit_on_termination():  # kill/SIGTERM: shut the env workers down, keep the last checkpoint
            history = train_from_config(cfg, cli_overrides=list(HydraConfig.get().overrides.task),
                                        on_start=on_start, on_cycle=on_cycle, on_epoch=on_epoch)
    finally:
        if state["bar"] is not None:
            state["bar"].close()
    return history[-1] if history else {}


if __name__ == "__main__":
    main()
