"""One run folder, several sinks: TorchRL's CSV and wandb loggers plus wide CSV/JSONL copies."""
from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import shutil
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

#: the sinks :class:`RunLogger` knows (``logger.backends``)
BACKENDS = ("csv", "wandb")
#: ``logger.wandb_mode``
WANDB_MODES = ("offline", "online", "disabled")
#: what :class:`RunLogger` writes in a run folder (removed by ``overwrite=True``)
LOG_FILES = ("metrics.jsonl", "metrics.csv", "torchrl_csv")


def console_logs_to_stderr(name: str = "torchrl") -> None:
    """Moves logger ``name``'s console handlers from stdout to stderr.

    TorchRL logs to stdout by default (``TORCHRL_CONSOLE_STREAM`` unset), which mixes its
    messages into a recipe's ``--json`` output; the inspection recipes call this first, so
    that their stdout holds only JSON lines.

    Example:
        >>> console_logs_to_stderr()
        >>> all(getattr(h, "stream", None) is not sys.stdout for h in logging.getLogger("torchrl").handlers)
        True
    """
    for handler in logging.getLogger(name).handlers:
        if isinstance(handler, logging.StreamHandler) and handler.stream is sys.stdout:
            handler.setStream(sys.stderr)


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w", newline="") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class RunLogger:
    """Logs scalar metrics of a run to every configured backend and to plain files.

    Every call of :meth:`log` appends one row to ``metrics.jsonl`` and ``metrics.csv``
    in ``run_dir`` (the CSV header grows when new metrics appear), and forwards each
    scalar to TorchRL's ``CSVLogger`` and, if enabled, ``WandbLogger`` (offline by
    default: no account needed, ``wandb sync`` uploads later).

    A fresh logger (``resume=False``) refuses a folder that already holds logged metrics
    unless ``overwrite=True`` (which removes them); ``resume=True`` continues them, and
    :meth:`truncate` drops the rows (TorchRL CSV copies included) logged after the
    checkpoint a resumed run continues from, so no step appears twice.

    Args:
        run_dir: the run folder.
        backends: any of ``"csv"``, ``"wandb"``.

    Keyword Args:
        project, exp_name: wandb project and run name.
        wandb_mode: ``"offline"`` (default), ``"online"`` or ``"disabled"``.
        config: hyperparameters recorded by each backend.
        resume: continue the metrics in ``run_dir``.
        overwrite: a fresh logger may remove metrics already in ``run_dir``.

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
        overwrite: bool = False,
    ) -> None:
        unknown = sorted(set(backends) - set(BACKENDS))
        if unknown:
            raise ValueError(f"Unknown logger backends {unknown}; expected any of {list(BACKENDS)}.")
        if wandb_mode not in WANDB_MODES:
            raise ValueError(f"Unknown wandb_mode {wandb_mode!r}; expected one of {list(WANDB_MODES)}.")
        self.run_dir = Path(run_dir)
        self.jsonl_path = self.run_dir / "metrics.jsonl"
        self.csv_path = self.run_dir / "metrics.csv"
        self.torchrl_csv_dir = self.run_dir / "torchrl_csv"
        if not resume and self.has_metrics(self.run_dir):
            if not overwrite:
                raise FileExistsError(
                    f"{self.run_dir} already holds logged metrics; resume the run (resume=...) or pass "
                    "overwrite=True to replace them."
                )
            logger.warning("overwrite: removing the metrics already in %s", self.run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._fields: list[str] = []
        self._rows: list[dict] = []
        if resume and self.jsonl_path.exists():
            self._rows = self.read()
            for row in self._rows:
                self._add_fields(row)
        elif not resume:
            for name in LOG_FILES:
                p = self.run_dir / name
                if p.is_dir():
                    shutil.rmtree(p)
                elif p.exists():
                    p.unlink()
        self.backends = []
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

    @staticmethod
    def has_metrics(run_dir: str | os.PathLike) -> bool:
        """Whether ``run_dir`` holds logged metrics (a non-empty ``metrics.jsonl`` or
        ``metrics.csv``)."""
        run_dir = Path(run_dir)
        return any((run_dir / n).is_file() and (run_dir / n).stat().st_size > 0 for n in LOG_FILES[:2])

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
            f.flush()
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
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=self._fields)
        w.writeheader()
        w.writerows(self._rows)
        _atomic_write(self.csv_path, buf.getvalue())

    def read(self) -> list[dict]:
        """The rows of ``metrics.jsonl``; a last line cut short by a kill is skipped."""
        if not self.jsonl_path.exists():
            return []
        rows = []
        lines = [line for line in self.jsonl_path.read_text().splitlines() if line.strip()]
        for i, line in enumerate(lines):
            try:
                rows.append(json.loads(line))
            except ValueError:
                if i < len(lines) - 1:
                    raise
                logger.warning("%s: skipping an incomplete last line (a run killed while logging)", self.jsonl_path)
        return rows

    def truncate(self, max_step: int) -> None:
        """Drops rows logged after ``max_step`` (a resumed run replays them), in
        ``metrics.jsonl``, ``metrics.csv`` and TorchRL's CSV files; each file is replaced
        atomically, so a kill here loses nothing."""
        self._rows = [r for r in self._rows if r["step"] <= max_step]
        _atomic_write(self.jsonl_path, "".join(json.dumps(r) + "\n" for r in self._rows))
        self._rewrite_csv()
        for path in sorted(self.torchrl_csv_dir.glob("*/scalars/**/*.csv")) if self.torchrl_csv_dir.is_dir() else []:
            kept = []
            for line in path.read_text().splitlines():
                step, _, _ = line.partition(",")
                try:
                    if int(float(step)) <= max_step:
                        kept.append(line + "\n")
                except ValueError:  # a line cut short by a kill
                    continue
            _atomic_write(path, "".join(kept))

    def log_image(self, name: str, path: str | os.PathLike, step: int) -> None:
        for backend in self.backends:
            if type(backend).__name__ == "WandbLogger":
                import wandb

                backend.experiment.log({name: wandb.Image(str(path))}, step=int(step))

    def close(self) -> None:
        for backend in self.backends:
            if type(backend).__name__ == "WandbLogger":
                backend.experiment.finish()
