"""``pipeline train`` (DVGFormer and the RT-1-style baseline; docs/TRAINING.md).

    pipeline train --dataset W/dataset --model dvgformer|rt1 [--config train.toml]
                   [--out runs/NAME] [--resume] [--set KEY=VALUE ...] [--features-only]
                   [--init-from-release CKPT]

The same command runs under ``torchrun --nproc_per_node N $(which pipeline) train ...``
(DistributedDataParallel). ``pipeline train --show-config`` prints every setting with its
documentation.
"""
from __future__ import annotations

import dataclasses
import json


def add_parsers(sub) -> None:
    p = sub.add_parser("train", help="train DVGFormer or the RT-1 baseline on a final manifest",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", help="the final manifest folder (WORKDIR/dataset)")
    p.add_argument("--model", help="a registered model (train.registry: dvgformer, rt1, ...); default: the "
                                    "config's (dvgformer)")
    p.add_argument("--config", help="TOML file: TrainConfig fields, [data], [dvgformer], [rt1] tables")
    p.add_argument("--preset", choices=["paper", "cpu"], default=None,
                   help="cpu: the committed CPU run's sizes for 300 steps (minutes on 2 cores; README walk-through); "
                        "paper: the paper's model and batch (the defaults; hours per epoch without a GPU)")
    p.add_argument("--out", help="run folder for checkpoint/, metrics.csv, config.json (default: runs/MODEL)")
    p.add_argument("--resume", action="store_true", help="continue OUT/checkpoint exactly (same dataset and config)")
    p.add_argument("--force", action="store_true",
                   help="start over in an --out that already holds a run (its checkpoint and metrics are replaced)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a setting, e.g. --set backbones=tiny --set data.flip_prob=0")
    p.add_argument("--features-only", action="store_true",
                   help="fill the feature cache and stop (before a multi-GPU run)")
    p.add_argument("--show-config", action="store_true", help="print the settings with their docs and exit")
    p.add_argument("--init-from-release", metavar="CKPT",
                   help="start DVGFormer from the authors' released weights (a yunzhong-hou/DVGFormer snapshot "
                        "folder or weights file with its config.json), mapped by train/release.py and folded "
                        "into this dataset's normalisation; the report goes to OUT/release_init.json")
    p.set_defaults(func=cmd_train)

    c = sub.add_parser("convert-checkpoint", help="a pickled checkpoint.pt of older versions → a checkpoint folder",
                       description="Read OLD.pt with torch.load(weights_only=True) (tensors and plain containers "
                                   "only: no code from the file runs) and write it as a checkpoint folder "
                                   "(model.safetensors, training.safetensors, checkpoint.json) that `pipeline "
                                   "train --resume` and `pipeline evaluate --policy KIND:FOLDER` read.")
    c.add_argument("checkpoint", metavar="OLD.pt", help="the pickled checkpoint")
    c.add_argument("--out", help="the folder to write (default: OLD.pt without its suffix; for a run's "
                                 "checkpoint.pt, RUN/checkpoint)")
    c.add_argument("--dataset", help="the dataset it was trained on (old checkpoints did not record it; "
                                     "`--resume` then checks it)")
    c.set_defaults(func=cmd_convert_checkpoint)


def _describe(config, prefix: str = "") -> list[str]:
    from pipeline.config import field_docs

    docs = field_docs(type(config))
    lines = []
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            lines.append(f"[{f.name}]")
            lines += _describe(value, prefix + "  ")
        else:
            lines.append(f"{prefix}{f.name} = {json.dumps(value)}    # {docs.get(f.name, '')}")
    return lines


def cmd_train(args) -> int:
    from pipeline.threads import use_thread_budget
    from train.trainer import Trainer, load_config

    use_thread_budget()  # training and the features pass: this process's cores (LOCAL_WORLD_SIZE under torchrun)

    overrides = list(args.set) + ([f"model={args.model}"] if args.model else [])
    config = load_config(args.config, overrides, preset=args.preset)
    if args.show_config:
        print("\n".join(_describe(config)))
        return 0
    if not args.dataset:
        raise ValueError("give --dataset WORKDIR/dataset")
    if args.resume and args.force:
        raise ValueError("--resume continues OUT's run, --force starts it over: give one of them")
    out = args.out or f"runs/{config.model}"
    if args.init_from_release:
        from train.release import release_init_trainer

        if args.resume:
            raise ValueError("--init-from-release starts a new run; --resume continues OUT/checkpoint.pt "
                             "(which already holds the loaded weights): give one of them")
        if config.model != "dvgformer":
            raise ValueError(f"--init-from-release loads a DVGFormer; --model is {config.model}")
        trainer = release_init_trainer(args.dataset, out, config, args.init_from_release)
    else:
        trainer = Trainer(args.dataset, out, config, resume=args.resume)
    trainer.force = args.force
    try:
        if args.features_only:
            trainer.fill_feature_cache()
            return 0
        summary = trainer.run()
        if trainer.rank == 0:
            print(json.dumps(summary, indent=1))
        return 0
    finally:
        import torch.distributed as dist

        if dist.is_initialized():  # under torchrun
            dist.destroy_process_group()


def cmd_convert_checkpoint(args) -> int:
    from pathlib import Path

    from train.checkpoint import convert_pickle

    src = Path(args.checkpoint)
    out = Path(args.out) if args.out else src.with_suffix("")
    version = None
    if args.dataset:
        from dataset.reader import Manifest

        version = Manifest(args.dataset).version
    folder = convert_pickle(src, out, version)
    print(f"{src} → {folder} (kind {json.loads((folder / 'checkpoint.json').read_text())['model_kind']}); "
          f"the pickle is left as it was")
    return 0
