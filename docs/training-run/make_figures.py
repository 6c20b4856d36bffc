"""Curves of the committed CPU training run (docs/TRAINING-RUN.md) from its metrics CSVs.

    python docs/training-run/make_figures.py docs/training-run/dvgformer.csv docs/training-run/rt1.csv \
        docs/training-run/dvgformer-rendered-depth.csv --out docs/training-run/curves.png \
        --references docs/training-run/reference_l1.json

The reference predictors (``reference_l1.json`` of ``pipeline train`` / ``pipeline
reference-l1``: constant, copy-previous, linear extrapolation) are drawn as horizontal
lines on the validation plots; ``--reference NAME=L1`` adds one by hand. The first two L1
axes are logarithmic (the constant predictor is ~10x the others); the third zooms, on a
linear axis, on the curves and references within 3x of the best reference.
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
    fig, (train_ax, val_ax, zoom_ax) = plt.subplots(1, 3, figsize=(15, 4.2))
    low = min((v for _, v in refs), default=None)
    styles = ["-", "-", "--", ":"]
    for i, path in enumerate(args.metrics):
        name = Path(path).stem
        m = pd.read_csv(path)
        train_ax.plot(m["step"], m["loss"], label=name, lw=1, ls=styles[i % 4], color=f"C{i}")
        val = m.dropna(subset=["val_loss"])
        val_ax.plot(val["step"], val["val_loss"], marker="o", ms=3, label=name, ls=styles[i % 4], color=f"C{i}")
        if low is not None and val["val_loss"].min() < 3 * low:  # the curves near the best predictors
            zoom_ax.plot(val["step"], val["val_loss"], marker="o", ms=3, label=name, ls=styles[i % 4], color=f"C{i}")
    for k, (name, value) in enumerate(sorted(refs, key=lambda r: r[1])):
        axes = (train_ax, val_ax) + ((zoom_ax,) if value < 3 * low else ())
        for ax in axes:
            ax.axhline(value, ls="--", lw=1, color="grey")
        for ax in axes[1:]:  # labels alternate below / above their lines so that close ones stay apart
            ax.annotate(f"{name} {value:.4f}", (1, value), xycoords=("axes fraction", "data"),
                        xytext=(-4, -10 if k % 2 == 0 else 3), textcoords="offset points", fontsize=8,
                        color="grey", ha="right")
    for ax, title in ((train_ax, "training L1 (normalised motions)"),
                      (val_ax, "validation L1 (held-out scenes; dashed: reference predictors)"),
                      (zoom_ax, "validation L1 near the best references (linear axis)")):
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("optimizer step")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    for ax in (train_ax, val_ax):
        ax.set_yscale("log")
    train_ax.set_ylabel("L1")
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
