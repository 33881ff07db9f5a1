"""The run folder's logs, on rank 0: metrics.csv (training), val_metrics.csv (validation), TensorBoard
events and, optionally, a Weights & Biases run; the loggers are checked before anything is written."""
from __future__ import annotations

import csv
import json
import os
from pathlib import Path

from hope_data.errors import HopeError
from hope_model.config import Config

WANDB_MODES = ("online", "offline", "disabled")


def check_loggers(cfg: Config) -> None:
    """Refuse a logger that cannot start, before anything is written: a missing tensorboard or wandb
    package (each optional), an unknown wandb mode."""
    if cfg.train.tensorboard:
        try:
            import tensorboard  # noqa: F401
        except ImportError:
            raise HopeError("train.tensorboard: the tensorboard package is not installed "
                            "(pip install tensorboard, or set train.tensorboard=false)") from None
    if cfg.train.tb_figures_every is not None and cfg.train.tb_figures_every < 1:
        raise HopeError(f"train.tb_figures_every: {cfg.train.tb_figures_every}, expected a positive number of "
                        "validations or null")
    if not cfg.train.wandb:
        return
    if cfg.train.wandb_mode is not None and cfg.train.wandb_mode not in WANDB_MODES:
        raise HopeError(f"train.wandb_mode: {cfg.train.wandb_mode!r}, expected one of {', '.join(WANDB_MODES)} or null")
    try:
        import wandb  # noqa: F401
    except ImportError:
        raise HopeError("train.wandb: the wandb package is not installed (pip install wandb, or set "
                        "train.wandb=false)") from None


def flat_config(d: dict, prefix: str = "") -> dict:
    """{"model.dim": 64, "data.stores": "[...]", ...}: the config as TensorBoard hparams take it (numbers,
    booleans and strings; lists as JSON; null as "null")."""
    out = {}
    for key, value in d.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flat_config(value, name + "."))
        elif isinstance(value, (bool, int, float, str)):
            out[name] = value
        else:
            out[name] = json.dumps(value, default=str)
    return out


def _csv_value(v):
    return "n/a" if v is None else v


class RunLog:
    """metrics.csv (training), val_metrics.csv (validation), TensorBoard events and, optionally, a Weights &
    Biases run, on rank 0. A metric with nothing to measure (None) is "n/a" in the CSV files and is not
    logged to TensorBoard or W&B."""

    TRAIN_FIELDS = ["step", "epoch", "loss", "loss_contact", "loss_pressure", "lr", "clips_per_s",
                    "force_contact", "pressure_contact", "label_contact"]
    VAL_FIELDS = ["step", "store", "vertex_f1", "vertex_precision", "vertex_recall", "frame_f1", "haco_f1",
                  "mae_all", "mae_contact", "mae_non_contact", "rmse_all", "contact_samples", "pressure_vertices_all"]

    def __init__(self, out: Path, *, append: bool, tensorboard: bool, cfg: Config | None = None):
        self.out = out
        self.files, self.writers = [], {}
        for name, fields in (("metrics.csv", self.TRAIN_FIELDS), ("val_metrics.csv", self.VAL_FIELDS)):
            path = out / name
            fresh = not (append and path.exists())
            f = open(path, "w" if fresh else "a", newline="")
            writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
            if fresh:
                writer.writeheader()
            self.files.append(f)
            self.writers[name] = (writer, f)
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                raise HopeError("train.tensorboard: the tensorboard package is not installed "
                                "(pip install tensorboard, or set train.tensorboard=false)") from None
            self.tb = SummaryWriter(log_dir=str(out))
        self.wandb = None
        if cfg is not None and cfg.train.wandb:
            self.wandb = self._start_wandb(cfg, append)

    def _start_wandb(self, cfg: Config, append: bool):
        try:
            import wandb
        except ImportError:
            raise HopeError("train.wandb: the wandb package is not installed (pip install wandb, or set "
                            "train.wandb=false)") from None
        id_file = self.out / "wandb_run_id.txt"
        run_id = id_file.read_text().strip() if append and id_file.is_file() else None
        mode = cfg.train.wandb_mode or os.environ.get("WANDB_MODE") or "online"
        run = wandb.init(project=cfg.train.wandb_project, name=cfg.train.wandb_name or self.out.resolve().name,
                         dir=str(self.out), mode=mode, config=cfg.to_dict(), id=run_id,
                         resume="allow" if run_id else None)
        if getattr(run, "id", None):
            id_file.write_text(str(run.id))
        return run

    def _row(self, name: str, row: dict) -> None:
        writer, f = self.writers[name]
        writer.writerow({k: _csv_value(v) for k, v in row.items()})
        f.flush()

    def train(self, row: dict) -> None:
        self._row("metrics.csv", row)
        values = {f"train/{key}": row[key] for key in self.TRAIN_FIELDS[2:] if row.get(key) is not None}
        if self.tb is not None:
            for key, value in values.items():
                self.tb.add_scalar(key, value, row["step"])
        if self.wandb is not None:
            self.wandb.log({**values, "epoch": row["epoch"]}, step=row["step"])

    def validation(self, step: int, results: dict[str, dict]) -> None:
        values = {}
        for store, metrics in results.items():
            self._row("val_metrics.csv", {"step": step, "store": store, **metrics})
            values.update({f"val/{store}/{key}": metrics[key] for key in self.VAL_FIELDS[2:]
                           if metrics.get(key) is not None})
        if self.tb is not None:
            for key, value in values.items():
                self.tb.add_scalar(key, value, step)
            self.tb.flush()
        if self.wandb is not None and values:
            self.wandb.log(values, step=step)

    def figure(self, step: int, tag: str, path: Path) -> None:
        """A picture written by hope_data.render (PNG) as a TensorBoard image and a W&B image."""
        if self.tb is not None:
            import cv2

            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is not None:
                self.tb.add_image(tag, image[:, :, ::-1].copy(), step, dataformats="HWC")
                self.tb.flush()
        if self.wandb is not None:
            import wandb

            self.wandb.log({tag: wandb.Image(str(path))}, step=step)

    def finish(self, cfg: Config, step: int, final: dict[str, dict] | None, best: dict) -> None:
        """The run's config as hparams with the final validation metrics (TensorBoard's HPARAMS tab:
        `hparams/<store>/<metric>`), and the same in the W&B run's summary."""
        metrics = {f"hparams/{store}/{key}": float(m[key]) for store, m in (final or {}).items()
                   for key in self.VAL_FIELDS[2:] if m.get(key) is not None}
        if best.get("value") is not None:
            metrics[f"hparams/best_{best['metric']}"] = float(best["value"])
        if self.tb is not None:
            from torch.utils.tensorboard.summary import hparams

            experiment, start, end = hparams(flat_config(cfg.to_dict()), metrics)
            writer = self.tb._get_file_writer()
            for summary in (experiment, start, end):
                writer.add_summary(summary, step)
            for key, value in metrics.items():
                self.tb.add_scalar(key, value, step)
            self.tb.flush()
        if self.wandb is not None:
            self.wandb.summary.update({k.replace("hparams/", "final/", 1): v for k, v in metrics.items()})

    def close(self) -> None:
        for f in self.files:
            f.close()
        if self.tb is not None:
            self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()
