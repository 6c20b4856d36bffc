"""Curves of the committed CPU training run (docs/TRAINING-RUN.md) from its metrics CSVs.

    python docs/training-run/make_figures.py docs/training-run/dvgformer.csv docs/training-run/rt1.csv \
        --out docs/training-run/curves.png --reference median=0.580 --reference previous=0.0228
"""
from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("metrics", nargs="+", help="metrics.csv files; the name before .csv labels the curve")
    parser.add_argument("--out", required=True, help="PNG to write")
    parser.add_argument("--reference", action="append", default=[], metavar="NAME=L1",
                        help="a horizontal line on the validation plot (reference_l1.py's predictors)")
    args = parser.parse_args()
    fig, (train_ax, val_ax) = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for path in args.metrics:
        name = Path(path).stem
        m = pd.read_csv(path)
        train_ax.plot(m["step"], m["loss"], label=name, lw=1)
        val = m.dropna(subset=["val_loss"])
        val_ax.plot(val["step"], val["val_loss"], marker="o", ms=3, label=name)
    for ref in args.reference:
        name, value = ref.split("=")
        val_ax.axhline(float(value), ls="--", lw=1, color="grey")
        val_ax.annotate(f"{name} predictor", (0, float(value)), xycoords=("axes fraction", "data"),
                        xytext=(4, 3), textcoords="offset points", fontsize=8, color="grey")
    for ax, title in ((train_ax, "training L1 (normalised motions)"), (val_ax, "validation L1 (held-out videos)")):
        ax.set_title(title)
        ax.set_xlabel("optimizer step")
        ax.grid(alpha=0.3)
        ax.legend()
    train_ax.set_ylabel("L1")
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
