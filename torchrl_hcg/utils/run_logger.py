"""One run folder, several sinks: TorchRL's CSV and wandb loggers plus wide CSV/JSONL copies."""
from __future__ import annotations

import csv
import json
import logging
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)


class RunLogger:
    """Logs scalar metrics of a run to every configured backend and to plain files.

    Every call of :meth:`log` appends one row to ``metrics.jsonl`` and ``metrics.csv``
    in ``run_dir`` (the CSV header grows when new metrics appear), and forwards each
    scalar to TorchRL's ``CSVLogger`` and, if enabled, ``WandbLogger`` (offline by
    default: no account needed, ``wandb sync`` uploads later).

    Args:
        run_dir: the run folder.
        backends: any of ``"csv"``, ``"wandb"``.

    Keyword Args:
        project, exp_name: wandb project and run name.
        wandb_mode: ``"offline"`` (default), ``"online"`` or ``"disabled"``.
        config: hyperparameters recorded by each backend.

    Examples:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> log = RunLogger(d, backends=("csv",))
        >>> log.log({"eval/success_rate": 0.5}, step=100)
        >>> log.read()[0]["eval/success_rate"]
        0.5
    """

    def __init__(
        self,
        run_dir: str | os.PathLike,
        backends: Sequence[str] = ("csv", "wandb"),
        *,
        project: str = "torchrl-hcg",
        exp_name: str = "run",
        wandb_mode: str = "offline",
        config: Mapping[str, Any] | None = None,
        resume: bool = False,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.jsonl_path = self.run_dir / "metrics.jsonl"
        self.csv_path = self.run_dir / "metrics.csv"
        self._fields: list[str] = []
        self._rows: list[dict] = []
        if resume and self.jsonl_path.exists():
            self._rows = self.read()
            for row in self._rows:
                self._add_fields(row)
        elif not resume:
            for p in (self.jsonl_path, self.csv_path):
                if p.exists():
                    p.unlink()
        self.backends = []
        unknown = set(backends) - {"csv", "wandb"}
        if unknown:
            raise ValueError(f"Unknown logger backends {sorted(unknown)}; expected any of ['csv', 'wandb'].")
        if "csv" in backends:
            from torchrl.record.loggers.csv import CSVLogger

            self.backends.append(CSVLogger(exp_name=exp_name, log_dir=str(self.run_dir / "torchrl_csv")))
        if "wandb" in backends and wandb_mode != "disabled":
            os.environ.setdefault("WANDB_SILENT", "true")
            from torchrl.record.loggers.wandb import WandbLogger

            self.backends.append(
                WandbLogger(
                    exp_name=exp_name,
                    offline=wandb_mode == "offline",
                    save_dir=str(self.run_dir),
                    project=project,
                    config=dict(config or {}),
                    resume="allow" if resume else None,
                    id=exp_name if resume else None,
                )
            )
        if config is not None:
            for backend in self.backends:
                try:
                    backend.log_hparams(dict(config))
                except Exception as err:  # a backend that cannot record hparams must not stop the run
                    logger.warning("%s could not log hyperparameters: %s", type(backend).__name__, err)

    def _add_fields(self, row: Mapping[str, Any]) -> bool:
        new = [k for k in row if k not in self._fields]
        self._fields.extend(new)
        return bool(new)

    def log(self, metrics: Mapping[str, float], step: int) -> None:
        row = {"step": int(step)}
        for k, v in metrics.items():
            v = float(v)
            row[k] = v if math.isfinite(v) else None
        self._rows.append(row)
        with open(self.jsonl_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        if self._add_fields(row) or not self.csv_path.exists():
            self._rewrite_csv()
        else:
            with open(self.csv_path, "a", newline="") as f:
                csv.DictWriter(f, fieldnames=self._fields).writerow(row)
        for backend in self.backends:
            for k, v in row.items():
                if k != "step" and v is not None:
                    backend.log_scalar(k, v, step=int(step))

    def _rewrite_csv(self) -> None:
        with open(self.csv_path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self._fields)
            w.writeheader()
            w.writerows(self._rows)

    def read(self) -> list[dict]:
        if not self.jsonl_path.exists():
            return []
        return [json.loads(line) for line in self.jsonl_path.read_text().splitlines() if line.strip()]

    def truncate(self, max_step: int) -> None:
        """Drops rows logged after ``max_step`` (a resumed run replays them)."""
        self._rows = [r for r in self._rows if r["step"] <= max_step]
        self.jsonl_path.write_text("".join(json.dumps(r) + "\n" for r in self._rows))
        self._rewrite_csv()

    def log_image(self, name: str, path: str | os.PathLike, step: int) -> None:
        for backend in self.backends:
            if type(backend).__name__ == "WandbLogger":
                import wandb

                backend.experiment.log({name: wandb.Image(str(path))}, step=int(step))

    def close(self) -> None:
        for backend in self.backends:
            if type(backend).__name__ == "WandbLogger":
                backend.experiment.finish()
