"""The training run: the schedule's loop, its logs, validations and checkpoints."""

from __future__ import annotations

import csv
import time
from pathlib import Path

import numpy as np

from ..io import atomic_path, write_text
from .config import TrainConfig
from .trainer import Trainer


def append_csv(path: Path, row: dict) -> None:
    """``row`` appended to the CSV file at ``path`` (its header first when new)."""
    new = not path.is_file()
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)


def plot_curve(out: Path) -> None:
    """curve.png: the training loss and EPE, and the validation EPEs, over the steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader((out / "train_log.csv").open()))
    if not rows:
        return
    steps = [int(r["step"]) for r in rows]

    def smooth(values, n=10):
        # Batches of a few crops make single values noisy: show a trailing mean over them.
        v = np.asarray(values, dtype=float)
        c = np.cumsum(np.insert(np.nan_to_num(v), 0, 0.0))
        k = np.minimum(np.arange(1, len(v) + 1), n)
        return (c[1:] - c[np.arange(len(v)) + 1 - k]) / k

    fig, ax = plt.subplots(1, 2, figsize=(11, 3.5))
    loss = [float(r["loss"]) for r in rows]
    ax[0].plot(steps, loss, alpha=0.3, color="C0")
    ax[0].plot(steps, smooth(loss), color="C0", label="loss (trailing mean)")
    ax[0].set_yscale("log")
    ax[0].set_xlabel("step")
    ax[0].set_title("training loss")
    ax[0].legend(fontsize=7)
    epe = [float(r["epe"]) for r in rows]
    ax[1].plot(steps, epe, alpha=0.25, color="grey")
    ax[1].plot(steps, smooth(epe), color="grey", label="train EPE (trailing mean)")
    vpath = out / "val_log.csv"
    if vpath.is_file():
        vrows = list(csv.DictReader(vpath.open()))
        for key in vrows[0] if vrows else []:
            if key.endswith("_all_epe"):
                ax[1].plot([int(r["step"]) for r in vrows],
                           [float(r[key]) if r[key] not in ("", "nan") else np.nan
                            for r in vrows], "o-", label=key)
    ax[1].set_yscale("log")
    ax[1].set_xlabel("step")
    ax[1].set_title("EPE (px)")
    ax[1].legend(fontsize=7)
    with atomic_path(out / "curve.png") as tmp:
        fig.savefig(tmp, dpi=100, bbox_inches="tight", format="png")
    plt.close(fig)


def train(cfg: TrainConfig, out: Path, resume: bool = False, console=None) -> dict:
    """Run the schedule; returns the last validation results."""
    import yaml

    from ..config import to_dict

    out = Path(out)
    if out.exists() and any(out.iterdir()) and not resume:
        from tsmap.core import OutputError

        raise OutputError(f"{out}: training folder exists and is not empty; pass --resume to "
                          "continue it or choose another --out")
    trainer = Trainer(cfg, out, console=console)
    if resume:
        trainer.restore()
    write_text(out / "train_config.yaml", yaml.safe_dump(to_dict(cfg), sort_keys=False))
    t0 = time.perf_counter()
    last_val: dict = {}
    while trainer.step < cfg.steps:
        row = trainer.train_step()
        row["elapsed_s"] = round(time.perf_counter() - t0, 2)
        if trainer.step % cfg.log_every == 0 or trainer.step == 1:
            append_csv(out / "train_log.csv", row)
            if console is not None:
                console.print(f"step {row['step']:6d} {row['phase']:8s} loss {row['loss']:.3f} "
                              f"epe {row['epe']:.2f} lr {row['lr']:.1e} "
                              f"({row['elapsed_s']:.0f} s)")
        if cfg.val_every and trainer.step % cfg.val_every == 0:
            last_val = trainer.evaluate()
            append_csv(out / "val_log.csv", last_val)
        if cfg.ckpt_every and trainer.step % cfg.ckpt_every == 0:
            trainer.save()
            plot_curve(out)
    if not last_val or last_val.get("step") != trainer.step:
        last_val = trainer.evaluate()
        append_csv(out / "val_log.csv", last_val)
    trainer.save(final=True)
    plot_curve(out)
    return last_val

