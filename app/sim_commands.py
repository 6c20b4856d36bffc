"""``pipeline synth`` and ``pipeline evaluate``: the flight simulator's commands (docs/SIMULATOR.md).

    pipeline synth --flights N --workdir W [--seed S] [--seconds 10] [--jobs 2]
    pipeline synth --via-pipeline --flights N --workdir W [--video-size 720x1280] [--video-fps 30]
    pipeline evaluate --policy straight --policy orbit [--scenes 11] [--starts 3]
                      [--seconds 10] [--out DIR] [--jobs 2] [--video] [--fpv]
                      [--executor dask [--scheduler ADDR]] [--batch N]

``--policy`` takes ``name[:arg]`` from ``sim.evaluate.POLICIES`` (``straight``, ``orbit``;
and the learned ``dvgformer:CKPT`` / ``rt1:CKPT`` and ``dvgformer-foresight[-ramp]:CKPT[@BLEND]``,
registered here).
"""
from __future__ import annotations

import shlex
import sys
from dataclasses import dataclass
from functools import partial
from pathlib import Path

from pipeline.config import bounded, check_arguments


def learned_factory(kind: str, arg: str | None):
    """``dvgformer:CKPT`` / ``rt1:CKPT``: a checkpoint folder of ``pipeline train`` (it
    records which model it holds, which must be ``kind``, and which backbones made its
    features)."""
    from train.infer import LearnedPolicy

    if not arg:
        raise ValueError(f"a learned policy needs its checkpoint: {kind}:runs/NAME/checkpoint")
    return LearnedPolicy.from_checkpoint(arg, kind=kind)


def foresight_factory(arg: str | None, ramp: bool = False):
    """``dvgformer-foresight:CKPT[@BLEND]``: a DVGFormer checkpoint with an anticipation head,
    flying BLEND (default 1) × the head's guess of the next frames' mean motion plus the
    rest × its own motions; ``dvgformer-foresight-ramp:CKPT[@BLEND]`` ramps each frame into
    that blend (``train.infer.DVGFormerDecoder._fly_foresight``)."""
    from train.infer import LearnedPolicy

    path, foresight = foresight_spec(arg)
    return LearnedPolicy.from_checkpoint(path, kind="dvgformer", foresight=foresight, ramp=ramp)


def foresight_spec(arg: str | None) -> tuple[str, float]:
    """``CKPT[@BLEND]`` → (CKPT, BLEND), BLEND 1 when not given."""
    if not arg:
        raise ValueError("dvgformer-foresight needs its checkpoint: dvgformer-foresight:runs/NAME/checkpoint[@BLEND]")
    path, at, blend = arg.rpartition("@") if "@" in arg else (arg, "", "")
    try:
        foresight = float(blend) if at else 1.0
    except ValueError:
        raise ValueError(f"BLEND after @ must be a number in (0, 1], got {blend!r}") from None
    if not 0.0 < foresight <= 1.0:
        raise ValueError(f"BLEND must be in (0, 1], got {foresight}")
    return path, foresight


def checkpoint_motion_mean(arg: str) -> tuple:
    """The mean motion of the data a checkpoint was trained on (its normaliser statistics):
    what the report's ``constant`` row flies beside it."""
    from train.infer import load_checkpoint

    return tuple(float(x) for x in load_checkpoint(arg)[1].motion_mean)


def add_parsers(sub) -> None:
    from sim.evaluate import POLICIES, register_policy
    from train.registry import model_names

    # the app is where the simulator meets the model half (neither imports the other)
    for kind in model_names():  # every registered model flies as NAME:CKPT (a policy of that name stays)
        if kind not in POLICIES:
            register_policy(kind, partial(learned_factory, kind), motion_mean=checkpoint_motion_mean)
    for name, ramp in (("dvgformer-foresight", False), ("dvgformer-foresight-ramp", True)):
        if name not in POLICIES:
            register_policy(name, partial(foresight_factory, ramp=ramp),
                            motion_mean=lambda arg: checkpoint_motion_mean(foresight_spec(arg)[0]))
    r = sub.add_parser("reaction", help="did each policy react to the block? obstacle-ahead vs training, start by start",
                       description="Pair each obstacle-ahead episode with the same start flown without the block "
                                   "(a training-set evaluation of the same policies, scenes and starts) and report "
                                   "how far apart the two paths are before contact (sim/reaction.py).")
    r.add_argument("blocked", help="report.json of `pipeline evaluate --start-set obstacle-ahead`")
    r.add_argument("clear", help="report.json of the same evaluation with --start-set training")
    r.add_argument("--out", help="also write the JSON report to this file")
    r.set_defaults(func=cmd_reaction)
    s = sub.add_parser("synth", help="render synthetic cinematic flights as a final manifest (WORKDIR/dataset)",
                       description="Cinematic flights (flyover, orbit, reveal, pan, follow-terrain, FPV dive) "
                                   "through training-only procedural scenes, written as the final manifest "
                                   "with ground-truth poses and source = 'synthetic'.")
    s.add_argument("--flights", type=int, required=True, help="number of flights")
    s.add_argument("--workdir", required=True, help="workdir; the export goes to WORKDIR/dataset")
    s.add_argument("--seed", type=int, default=0, help="picks the training scenes and every random draw (default 0)")
    s.add_argument("--seconds", type=float, default=10.0, help="length of each flight (default 10)")
    s.add_argument("--per-scene", type=int, default=10, help="flights per scene (default 10)")
    s.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    s.add_argument("--obstacle-share", type=float, default=0.0, metavar="P",
                   help="share of flights with a block placed 10-40 m ahead of their start (the obstacle-ahead "
                        "evaluation's block, in training scenes) that they must fly past (default 0)")
    s.add_argument("--wall-share", type=float, default=0.0, metavar="Q",
                   help="of those blocked flights, the share whose block is the wall-ahead evaluation's wall (too "
                        "tall to climb, open at one end, left or right), so which way to turn is in the training "
                        "data (default 0)")
    s.add_argument("--scene-size", type=float, default=None, help="scene side in metres (default 480)")
    s.add_argument("--types", help="comma-separated flight types (default: all of "
                                   "flyover,orbit,reveal,pan,follow_terrain,fpv_dive)")
    s.add_argument("--via-pipeline", action="store_true",
                   help="render each flight as an mp4 and send the videos through scrape → … → normalize "
                        "(in WORKDIR/pipeline): SfM poses instead of ground truth, source = 'synthetic-sfm', "
                        "the truth in WORKDIR/synth_truth and each flight's ATE in WORKDIR/synth_report.json")
    s.add_argument("--video-size", default="720x1280", metavar="HxW",
                   help="with --via-pipeline: size of the rendered videos (default 720x1280)")
    s.add_argument("--video-fps", type=int, default=30, help="with --via-pipeline: their frame rate (default 30)")
    s.add_argument("--set", action="append", default=[], metavar="STAGE.FIELD=VALUE",
                   help="with --via-pipeline: a stage parameter (see `pipeline params`), e.g. sfm.preset=paper")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_synth)

    e = sub.add_parser("evaluate", help="fly policies in the simulator from the same starts; Markdown + JSON report",
                       description="Closed-loop evaluation over procedural evaluation scenes (10 natural types "
                                   "and a city): collision rate, Δv, Δω, flight time, distance, with bootstrap "
                                   "intervals; a plot per start, optionally an mp4 per episode.")
    e.add_argument("--policy", action="append", required=True, metavar="[LABEL=]NAME[:ARG]",
                   help="a registered policy (repeatable; comma-separated lists too): straight[:SPEED], orbit[:RADIUS], "
                        "constant[:STATS.json], dvgformer:CKPT; LABEL= names its row (default: the checkpoint's run "
                        "folder)")
    e.add_argument("--start-set", choices=["training", "obstacle-ahead", "wall-ahead"], default="training",
                   help="training: the training flights' start distribution (default); obstacle-ahead: the same "
                        "starts with a block 10-40 m ahead; wall-ahead: the same starts with a wall too tall to "
                        "climb, open at one end (left or right at random): which way to turn must be seen")
    e.add_argument("--constant-stats", metavar="STATS", default=None,
                   help="a dataset's stats.json (or its folder) for the constant row's mean motion (default: the "
                        "first learned policy's checkpoint statistics)")
    e.add_argument("--no-constant", action="store_true", help="no constant row (the training set's mean motion)")
    e.add_argument("--scenes", type=int, default=11, help="evaluation scenes, kinds in turn (default 11: one of each)")
    e.add_argument("--starts", type=int, default=3, help="starts per scene (default 3)")
    e.add_argument("--seconds", type=float, default=10.0, help="episode length (default 10)")
    e.add_argument("--out", default="runs/evaluate", help="report folder (default runs/evaluate)")
    e.add_argument("--jobs", type=int, default=2,
                   help="worker processes (default 2; with --executor dask and no --scheduler: LocalCluster workers)")
    e.add_argument("--batch", type=int, default=1, metavar="N",
                   help="a learned policy flies N episodes at once per worker: one decoder call per token and one "
                        "backbone call per frame for all of them, the same episodes as one at a time (default 1; "
                        "local executor)")
    e.add_argument("--executor", choices=["local", "dask"], default="local",
                   help="local: joblib processes on this machine (default); dask: dask.distributed tasks, "
                        "on --scheduler's cluster or a LocalCluster on 127.0.0.1")
    e.add_argument("--scheduler", metavar="ADDR",
                   help="with --executor dask: an existing Dask scheduler, e.g. tcp://10.0.0.5:8786 (its workers "
                        "write plots and videos under --out: a shared filesystem, or --no-plots)")
    e.add_argument("--kinds", help="comma-separated scene kinds (default: all 11)")
    e.add_argument("--resolution", default="168x294", help="HxW of rendered frames (default 168x294, the release's and the exports' image size; a learned policy needs its training images' size)")
    e.add_argument("--fpv", action="store_true", help="fly as FPV: 1.0 m per unit, 12-mm lens")
    e.add_argument("--video", action="store_true", help="an mp4 per episode (every 15-fps pose rendered)")
    e.add_argument("--no-plots", action="store_true", help="no trajectory plots")
    e.add_argument("--backend", choices=["embree", "blender"], default="embree",
                   help="RGB renderer: embree (default) or blender (Cycles CPU; needs bpy, see docs/SIMULATOR.md)")
    e.add_argument("--samples", type=int, default=1, help="Cycles samples per pixel with --backend blender (default 1)")
    e.add_argument("--scene-size", type=float, default=None, help="scene side in metres (default 480)")
    e.add_argument("--scene-offset", type=int, default=0,
                   help="index of the first evaluation scene (default 0; pipeline select-checkpoint flies from 11)")
    e.add_argument("--no-progress", action="store_true", help="no progress bar")
    e.set_defaults(func=cmd_evaluate)
    c = sub.add_parser("select-checkpoint", help="fly a run's kept checkpoints on held-out scenes, both start sets; "
                                                 "choose the fewest collisions",
                       description="Closed-loop checkpoint selection (sim/selection.py): every candidate flies the "
                                   "training and obstacle-ahead start sets on selection scenes (eval scenes from "
                                   "--scene-offset, after the ones reports fly) and the lowest mean of its two "
                                   "collision rates is chosen. Writes OUT/training/, OUT/obstacle-ahead/ (the two "
                                   "evaluations) and OUT/selection.json.")
    c.add_argument("candidates", nargs="+", metavar="[LABEL=]CKPT",
                   help="checkpoint folders, or a run folder (or its steps/) whose kept checkpoints "
                        "(train keep_checkpoints=true) are the candidates, in step order")
    c.add_argument("--out", required=True, help="selection folder")
    c.add_argument("--blind-twins", action="store_true",
                   help="also fly each candidate's own mean motion from the clear starts blind (constant:, "
                        "OUT/blind/), on the same starts; only a candidate whose score is below its twin's is "
                        "then eligible (a checkpoint its own mean motion beats shows no use of its eyes)")
    c.add_argument("--walls", action="store_true",
                   help="also fly the wall-ahead start set (OUT/wall-ahead/, with orbit; with --blind-twins the twins "
                        "too): only a candidate that passes more walls than each of those blind rows is then eligible")
    c.add_argument("--dataset", help="also score each candidate's validation L1 on this final manifest (the one "
                   "it was trained on) against linear extrapolation's (pipeline reference-l1 --checkpoint, "
                   "OUT/reference_l1/LABEL.json); only a candidate measurably below linear is then eligible")
    c.add_argument("--fly-as", metavar="POLICY[@ARG]", default=None,
                   help="fly every candidate as this checkpoint policy, POLICY:CKPT[@ARG] (e.g. "
                        "dvgformer-foresight-ramp@0.5, the form the checkpoint will be flown in); default: "
                        "as its own model kind (dvgformer:CKPT, rt1:CKPT)")
    c.add_argument("--scenes", type=int, default=11, help="selection scenes (default 11: one of each kind)")
    c.add_argument("--starts", type=int, default=5, help="starts per scene (default 5)")
    c.add_argument("--scene-offset", type=int, default=None,
                   help="first selection scene (default 11: after the 11 scenes a default report flies)")
    c.add_argument("--seconds", type=float, default=10.0, help="episode length (default 10)")
    c.add_argument("--kinds", help="comma-separated scene kinds (default: all 11)")
    c.add_argument("--resolution", default="168x294", help="HxW of rendered frames (default 168x294)")
    c.add_argument("--fpv", action="store_true", help="fly as FPV: 1.0 m per unit, 12-mm lens")
    c.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    c.add_argument("--batch", type=int, default=1, metavar="N", help="episodes a policy flies at once per worker")
    c.add_argument("--scene-size", type=float, default=None, help="scene side in metres (default 480)")
    c.add_argument("--no-progress", action="store_true", help="no progress bar")
    c.set_defaults(func=cmd_select_checkpoint)


@dataclass
class SimArgs:
    """What both simulator commands check before they start (types and bounds, with the
    same strict rules as stage params: no NaN, no inf)."""
    seconds: float = bounded(10.0, gt=0, le=600)
    jobs: int = bounded(2, ge=1, le=1024)
    scene_size: float = bounded(480.0, ge=50, le=20_000)


@dataclass
class SynthArgs(SimArgs):
    flights: int = bounded(1, ge=1, le=10_000_000)
    per_scene: int = bounded(10, ge=1, le=100_000)
    video_fps: int = bounded(30, ge=1, le=240)
    obstacle_share: float = bounded(0.0, ge=0, le=1)
    wall_share: float = bounded(0.0, ge=0, le=1)


@dataclass
class EvaluateArgs(SimArgs):
    scenes: int = bounded(11, ge=1, le=100_000)
    scene_offset: int = bounded(0, ge=0, le=999_999)
    starts: int = bounded(3, ge=1, le=10_000)
    samples: int = bounded(1, ge=1, le=4096)
    batch: int = bounded(1, ge=1, le=4096)


def _check_resolution(text: str, flag: str, minimum: int = 16) -> tuple[int, int]:
    from sim.render import parse_resolution

    try:
        height, width = parse_resolution(text)
    except ValueError:
        height = width = 0
    if not (minimum <= height <= 4320 and minimum <= width <= 7680):
        raise ValueError(f"{flag} {text!r}: must be HxW with both sides {minimum}–4320/7680 pixels, e.g. 225x400")
    return height, width


def _check_policies(specs: list[str], resolution: tuple[int, int], flag: str = "--policy") -> None:
    """Every policy builds (a learned one loads its checkpoint, and must have been trained
    on images of the render size): a bad argument or file is exit 2 naming it (as
    ``flag``: the argument the user gave it with), before any worker starts."""
    from sim.evaluate import make_policy

    if not specs:
        raise ValueError(f"{flag}: no policy given (an empty list)")
    for spec in specs:
        try:
            policy = make_policy(spec)
        except KeyError as exc:
            raise ValueError(f"{flag} {spec}: {exc.args[0]}") from None
        except (ValueError, FileNotFoundError) as exc:
            raise ValueError(f"{flag} {spec}: {exc}") from None
        size = getattr(policy, "image_size", None)
        if size is not None and tuple(size) != tuple(resolution):
            raise ValueError(f"{flag} {spec}: trained on {size[0]}x{size[1]} images; --resolution is "
                             f"{resolution[0]}x{resolution[1]} (render at {size[0]}x{size[1]})")


def _check_scene_range(offset: int, scenes: int) -> None:
    from sim.scenes import SPLIT_SIZE

    if offset + scenes > SPLIT_SIZE:
        raise ValueError(f"--scene-offset {offset} + --scenes {scenes}: past the evaluation split's "
                         f"{SPLIT_SIZE:,} scenes")


def _scene_config(size):
    from sim.scenes import SceneConfig

    return SceneConfig() if size is None else SceneConfig(size_m=size)


def cmd_synth(args) -> int:
    from sim.render import parse_resolution
    from sim.synth import FLIGHT_TYPES, SynthConfig, synthesize

    check_arguments(SynthArgs, {"flights": args.flights, "seconds": args.seconds, "per_scene": args.per_scene,
                                "jobs": args.jobs, "scene_size": args.scene_size, "video_fps": args.video_fps,
                                "obstacle_share": args.obstacle_share, "wall_share": args.wall_share})
    types = tuple(t.strip() for t in args.types.split(",") if t.strip()) if args.types else FLIGHT_TYPES
    unknown = [t for t in types if t not in FLIGHT_TYPES]
    if unknown or not types:
        print(f"pipeline synth: unknown flight types {unknown}; known: {', '.join(FLIGHT_TYPES)}", file=sys.stderr)
        return 2
    if not args.via_pipeline and (args.set or args.video_size != "720x1280" or args.video_fps != 30):
        print("pipeline synth: --set, --video-size and --video-fps need --via-pipeline", file=sys.stderr)
        return 2
    try:
        height, width = parse_resolution(args.video_size)
    except ValueError:
        height = width = 0
    if height < 16 or width < 16 or height % 2 or width % 2 or not 1 <= args.video_fps <= 240:
        print(f"pipeline synth: --video-size {args.video_size!r} must be HxW, even and ≥ 16 "
              f"(H.264), and --video-fps 1–240", file=sys.stderr)
        return 2
    config = SynthConfig(flights=args.flights, seconds=args.seconds, seed=args.seed, flights_per_scene=args.per_scene,
                         jobs=args.jobs, types=types, scene=_scene_config(args.scene_size),
                         video_resolution=f"{height}x{width}", video_fps=args.video_fps,
                         obstacle_share=args.obstacle_share, wall_share=args.wall_share)
    if args.wall_share and not args.obstacle_share:
        print("pipeline synth: --wall-share needs --obstacle-share (it is a share of the blocked flights)",
              file=sys.stderr)
        return 2
    if not args.via_pipeline:
        from dataset.export import check_export_target
        from pipeline.lock import RunLock

        check_export_target(args.workdir)  # before rendering for minutes
        Path(args.workdir).mkdir(parents=True, exist_ok=True)
        with RunLock(Path(args.workdir)):  # a live `pipeline run` (or synth) there keeps its dataset
            synthesize(args.workdir, config, progress=not args.no_progress)
        return 0
    from app.synth_pipeline import synthesize_via_pipeline
    from pipeline.config import RunConfig, apply_overrides, validate_config
    from pipeline.lock import LockedError
    from stages import default_stages

    overrides = RunConfig()
    try:
        apply_overrides(overrides, args.set)
        validate_config(overrides, default_stages())
    except ValueError as exc:
        print(f"pipeline synth: {exc}", file=sys.stderr)
        return 2
    try:
        synthesize_via_pipeline(args.workdir, config, stages=overrides.stages, progress=not args.no_progress)
    except LockedError as exc:
        print(f"pipeline synth: {exc}", file=sys.stderr)
        return 3
    return 0


def cmd_reaction(args) -> int:
    import json

    from sim.reaction import reaction_report, summary_lines

    reports = []
    for name in (args.blocked, args.clear):
        try:
            reports.append(json.loads(Path(name).read_text()))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{name}: not a readable evaluation report ({exc})") from None
        if not isinstance(reports[-1], dict) or "episodes" not in reports[-1] or "config" not in reports[-1]:
            raise ValueError(f"{name}: not a `pipeline evaluate` report.json (no config or episodes)")
    report = reaction_report(*reports)
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=1))
    print("\n".join(summary_lines(report)))
    return 0


def split_policies(item: str) -> list[str]:
    """One ``--policy`` value → its specs: a comma separates policies, except before a
    number, which continues the spec before it (``constant:0,-0.2,0.8,0,0,0``)."""
    import re

    specs: list[str] = []
    for part in (p.strip() for p in item.split(",")):
        if specs and re.fullmatch(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?", part):
            specs[-1] += "," + part
        elif part:
            specs.append(part)
    return specs


def cmd_evaluate(args) -> int:
    from sim.evaluate import EvalConfig
    from sim.scenes import SCENE_TYPES

    specs = [p for item in args.policy for p in split_policies(item)]
    check_arguments(EvaluateArgs, {"scenes": args.scenes, "starts": args.starts, "seconds": args.seconds,
                                   "jobs": args.jobs, "samples": args.samples, "scene_size": args.scene_size,
                                   "batch": args.batch, "scene_offset": args.scene_offset})
    _check_scene_range(args.scene_offset, args.scenes)
    _check_policies(specs, _check_resolution(args.resolution, "--resolution"))
    kinds = tuple(k.strip() for k in args.kinds.split(",")) if args.kinds else SCENE_TYPES
    unknown = [k for k in kinds if k not in SCENE_TYPES]
    if unknown or args.scenes < 1 or args.starts < 1 or args.seconds <= 0:
        print(f"pipeline evaluate: bad arguments (unknown kinds {unknown}; --scenes, --starts, --seconds must be "
              "positive)", file=sys.stderr)
        return 2
    if args.scheduler and args.executor != "dask":
        print("pipeline evaluate: --scheduler needs --executor dask", file=sys.stderr)
        return 2
    if args.batch > 1 and args.executor == "dask":
        print("pipeline evaluate: --batch runs on the local executor (not --executor dask)", file=sys.stderr)
        return 2
    if args.backend == "blender":
        from sim.blender import blender_status

        status = blender_status()
        if status:
            print(f"pipeline evaluate: {status}", file=sys.stderr)
            return 2
    config = EvalConfig(scenes=args.scenes, starts=args.starts, seconds=args.seconds, kinds=kinds, fpv=args.fpv,
                        resolution=args.resolution, jobs=args.jobs, batch=args.batch, plots=not args.no_plots,
                        video=args.video,
                        backend=args.backend, blender_samples=args.samples, scene=_scene_config(args.scene_size),
                        start_set=args.start_set, constant=not args.no_constant, constant_stats=args.constant_stats,
                        scene_offset=args.scene_offset)
    command = "pipeline " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["evaluate"] else None
    try:
        report = evaluate_into(Path(args.out), specs, config, progress=not args.no_progress, command=command,
                               executor=args.executor, scheduler=args.scheduler)
    except ConnectionError as exc:  # --scheduler unreachable, or a cluster without workers
        print(f"pipeline evaluate: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # two policies with one label, a bad label or constant stats file
        print(f"pipeline evaluate: {exc}", file=sys.stderr)
        return 2
    for spec, stats in report["summary"]["policies"].items():
        c = stats["collided"]
        print(f"{spec}: collision {c['mean']:.1f} % [{c['low']:.1f}, {c['high']:.1f}] over {stats['episodes']} episodes")
    print(f"report: {args.out}/report.md")
    return 0


def evaluate_into(out: Path, specs: list[str], config, **kwargs) -> dict:
    """``sim.evaluate.evaluate`` into a staging folder beside ``out``, then swapped in whole:
    ``out`` holds the old report or the new one, never a mix. ``.OUT.lock`` beside it keeps
    two evaluations apart; a folder that holds no ``report.json`` is not replaced."""
    import shutil

    from manifests.folders import check_replaceable, clear_staging, publish_folder, staging_folder
    from pipeline.lock import RunLock
    from sim.evaluate import evaluate

    check_replaceable(out, "report.json", "report (--out)")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"--out {out}: cannot create its folder ({exc.strerror})") from None
    with RunLock(out.parent, name=f".{out.name}.lock"):
        clear_staging(out)  # what a killed evaluation left
        staging = staging_folder(out)
        try:
            report = evaluate(specs, config, staging, **kwargs)
            publish_folder(staging, out, "report.json", "report (--out)")
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
    return report


def checkpoint_candidates(args: list[str]) -> list[tuple[str, str, str]]:
    """(label, model kind, folder) of each candidate: ``[LABEL=]CKPT`` is one checkpoint
    folder; a run folder, or its ``steps/``, stands for its kept checkpoints in step order."""
    import json

    from train.checkpoint import MARKER

    found = []
    for arg in args:
        label, _, path = arg.rpartition("=") if "=" in arg and not Path(arg).exists() else ("", "", arg)
        p = Path(path)
        if (p / MARKER).is_file():
            folders = [(label or (p.parent.name if p.name == "checkpoint" else p.name), p)]
        else:
            steps = p / "steps" if (p / "steps").is_dir() else p
            kept = sorted((f for f in steps.glob("step*") if (f / MARKER).is_file()),
                          key=lambda f: (len(f.name), f.name)) if steps.is_dir() else []
            if not kept:
                raise ValueError(f"{path}: neither a checkpoint folder nor a run with kept checkpoints "
                                 "(steps/stepNNNNNN/, from `pipeline train --set keep_checkpoints=true`)")
            folders = [(f"{label}{'-' if label else ''}{f.name}", f) for f in kept]
        for name, folder in folders:
            try:
                meta = json.loads((folder / MARKER).read_text())
                kind = meta["model_kind"]
            except (OSError, ValueError, KeyError, TypeError) as exc:
                raise ValueError(f"{folder / MARKER}: not a readable checkpoint ({exc})") from None
            found.append((name, kind, str(folder)))
    labels = [name for name, _, _ in found]
    twice = sorted({n for n in labels if labels.count(n) > 1})
    if twice:
        raise ValueError(f"candidates with the same label {twice}: name them LABEL=CKPT")
    return found


def candidate_specs(candidates: list[tuple[str, str, str]], fly_as: str | None) -> list[str]:
    """``LABEL=POLICY:FOLDER[@ARG]`` for each (label, kind, folder): POLICY is the candidate's
    own model kind unless ``fly_as`` (``POLICY[@ARG]``) names another checkpoint policy. Why:
    the checkpoint to pick is the one that flies best in the form it will be flown in (a
    foresight blend flies differently from the model's own motions)."""
    from sim.evaluate import MOTION_MEANS

    if fly_as is None:
        return [f"{name}={kind}:{folder}" for name, kind, folder in candidates]
    policy, at, arg = fly_as.partition("@")
    if policy not in MOTION_MEANS or ":" in fly_as:  # the policies that fly a checkpoint
        raise ValueError(f"--fly-as {fly_as}: not a checkpoint policy; one of {', '.join(sorted(MOTION_MEANS))}, "
                         "with @ARG if it takes one (e.g. dvgformer-foresight-ramp@0.5): each candidate's "
                         "folder is its checkpoint")
    return [f"{name}={policy}:{folder}{at}{arg}" for name, _, folder in candidates]


def cmd_select_checkpoint(args) -> int:
    import json

    from manifests.store import atomic_write_bytes
    from sim.env import METRES_PER_UNIT
    from sim.evaluate import EvalConfig
    from sim.scenes import SCENE_TYPES
    from sim.selection import (
        FORWARD_SHARE, SELECTION_SCENE_OFFSET, WALL_BLIND, blind_twin, drift, selection_lines, selection_report,
    )

    offset = SELECTION_SCENE_OFFSET if args.scene_offset is None else args.scene_offset
    check_arguments(EvaluateArgs, {"scenes": args.scenes, "starts": args.starts, "seconds": args.seconds,
                                   "jobs": args.jobs, "scene_size": args.scene_size, "batch": args.batch,
                                   "scene_offset": offset})
    _check_scene_range(offset, args.scenes)
    kinds = tuple(k.strip() for k in args.kinds.split(",")) if args.kinds else SCENE_TYPES
    unknown = [k for k in kinds if k not in SCENE_TYPES]
    if unknown:
        raise ValueError(f"--kinds: unknown scene kinds {unknown}")
    candidates = checkpoint_candidates(args.candidates)
    specs = candidate_specs(candidates, args.fly_as)
    _check_policies(specs, _check_resolution(args.resolution, "--resolution"), flag="candidate")
    out = Path(args.out)
    l1 = None
    if args.dataset:  # before the flights: a dataset the checkpoints were not trained on fails here,
        # before its set-up (reference_commands.check_normalisation)
        from app.reference_commands import checkpoint_reports

        try:
            l1 = dict(zip([name for name, _, _ in candidates],
                          checkpoint_reports(args.dataset, [folder for _, _, folder in candidates])))
        except (OSError, ValueError) as exc:
            raise ValueError(f"validation L1 of the candidates on --dataset {args.dataset}: {exc}") from None
        for name, report in l1.items():
            print(f"{name}: validation L1 {report['model']['l1']:.5f}, linear {report['linear']['l1']:.5f}")
        (out / "reference_l1").mkdir(parents=True, exist_ok=True)
        for name, report in l1.items():
            atomic_write_bytes(out / "reference_l1" / f"{name}.json", json.dumps(report, indent=1).encode())

    start_sets = ("obstacle-ahead", "training") + (("wall-ahead",) if args.walls else ())

    def fly(folder: Path, policies: list[str], what: str) -> dict:
        flown = {}
        for start_set in start_sets:
            flying = policies + (list(WALL_BLIND) if start_set == "wall-ahead" and what == "candidates" else [])
            config = EvalConfig(scenes=args.scenes, starts=args.starts, seconds=args.seconds, kinds=kinds,
                                fpv=args.fpv, resolution=args.resolution, jobs=args.jobs, batch=args.batch,
                                plots=False, scene=_scene_config(args.scene_size), start_set=start_set,
                                constant=False, scene_offset=offset)
            flown[start_set] = evaluate_into(folder / start_set, flying, config, progress=not args.no_progress)
            print(f"{start_set}: {len(policies)} {what} × {args.scenes * args.starts} starts flown")
        return flown

    reports = fly(out, specs, "candidates")
    blind = blind_walls = None
    if args.blind_twins:
        motions = {name: drift([e for e in reports["training"]["episodes"] if e["policy"] == name],
                               METRES_PER_UNIT[bool(args.fpv)])["clear_mean_motion"] for name, _, _ in candidates}
        twins = [f"{blind_twin(name)}=constant:" + ",".join(f"{x:.5f}" for x in motion)
                 for name, motion in motions.items() if motion is not None]
        flown = fly(out / "blind", twins, "blind twins") if twins else None
        blind = (flown["obstacle-ahead"], flown["training"]) if flown else None
        blind_walls = flown.get("wall-ahead") if flown else None
    means = [json.loads((Path(folder) / "checkpoint.json").read_text())["normalizer"]["motion_mean"]
             for _, _, folder in candidates]
    report = selection_report(reports["obstacle-ahead"], reports["training"], [name for name, _, _ in candidates],
                              forward_floor=FORWARD_SHARE * min(m[2] for m in means), reference_motion=means[0],
                              l1=l1, blind=blind, walls=reports.get("wall-ahead"), blind_walls=blind_walls)
    report["checkpoints"] = {name: folder for name, _, folder in candidates}
    report["flown_as"] = {name: spec.partition("=")[2] for (name, _, _), spec in zip(candidates, specs)}
    atomic_write_bytes(out / "selection.json", json.dumps(report, indent=1).encode())
    print("\n".join(selection_lines(report)))
    if report["chosen"] is None:
        print(f"chosen: none (no candidate flies forward ≥ {report['forward_floor']:.2f} within "
              f"{report['max_angle_deg']:g}° of the training mean motion"
              + (" with its validation L1 below linear's" if l1 is not None else "")
              + (", beating its blind twin" if args.blind_twins else "")
              + (", passing more walls than the blind rows" if args.walls else "") + f"); {out / 'selection.json'}")
        return 1
    print(f"chosen: {report['chosen']} ({report['checkpoints'][report['chosen']]}); {out / 'selection.json'}")
    return 0
