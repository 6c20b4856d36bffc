"""Curves of the committed CPU training run (docs/TRAINING-RUN.md) from its metrics CSVs.

    python docs/training-run/make_figures.py docs/training-run/dvgformer.csv docs/training-run/rt1.csv \
        docs/training-run/dvgformer-rendered-depth.csv --out docs/training-run/curves.png \
        --references docs/training-run/reference_l1.json

The reference predictors (``reference_l1.json`` of ``pipeline train`` / ``pipeline
reference-l1``: constant, copy-previous, linear extrapolation) are drawn as horizontal
lines on the validation plot; ``--reference NAME=L1`` adds one by hand. The L1 axis is
logarithmic: the constant predictor and linear extrapolation are ~50x apart.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

REFERENCE_NAMES = {"constant": "constant (median)", "copy_previous": "copy-previous", "linear": "linear extrapolation"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("metrics", nargs="+", help="metrics.csv files; the name before .csv labels the curve")
    parser.add_argument("--out", required=True, help="PNG to write")
    parser.add_argument("--references", help="a reference_l1.json: its predictors as lines on the validation plot")
    parser.add_argument("--reference", action="append", default=[], metavar="NAME=L1",
                        help="one more horizontal line on the validation plot")
    args = parser.parse_args()
    refs = []
    if args.references:
        report = json.loads(Path(args.references).read_text())
        refs += [(label, report[key]["l1"]) for key, label in REFERENCE_NAMES.items() if key in report]
    refs += [(name, float(value)) for name, value in (r.split("=", 1) for r in args.reference)]
    fig, (train_ax, val_ax) = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for path in args.metrics:
        name = Path(path).stem
        m = pd.read_csv(path)
        train_ax.plot(m["step"], m["loss"], label=name, lw=1)
        val = m.dropna(subset=["val_loss"])
        val_ax.plot(val["step"], val["val_loss"], marker="o", ms=3, label=name)
    for name, value in refs:
        for ax in (train_ax, val_ax):
            ax.axhline(value, ls="--", lw=1, color="grey")
        val_ax.annotate(f"{name} {value:.4f}", (1, value), xycoords=("axes fraction", "data"),
                        xytext=(-4, 3), textcoords="offset points", fontsize=8, color="grey", ha="right")
    for ax, title in ((train_ax, "training L1 (normalised motions)"),
                      (val_ax, "validation L1 (held-out scenes; dashed: reference predictors)")):
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("optimizer step")
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    train_ax.set_ylabel("L1")
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
