"""``pipeline synth`` and ``pipeline evaluate``: the flight simulator's commands (docs/SIMULATOR.md).

    pipeline synth --flights N --workdir W [--seed S] [--seconds 10] [--jobs 2]
    pipeline evaluate --policy straight --policy orbit [--scenes 11] [--starts 3]
                      [--seconds 10] [--out DIR] [--jobs 2] [--video] [--fpv]

``--policy`` takes ``name[:arg]`` from ``sim.evaluate.POLICIES`` (``straight``, ``orbit``;
and the learned ``dvgformer:CKPT`` / ``rt1:CKPT``, registered here).
"""
from __future__ import annotations

import shlex
import sys


def learned_factory(arg: str | None):
    """``dvgformer:CKPT`` / ``rt1:CKPT``: a checkpoint of ``pipeline train`` (it records
    which model it holds and which backbones made its features)."""
    from train.infer import LearnedPolicy

    if not arg:
        raise ValueError("a learned policy needs its checkpoint: dvgformer:runs/NAME/checkpoint.pt")
    return LearnedPolicy.from_checkpoint(arg)


def add_parsers(sub) -> None:
    from sim.evaluate import register_policy

    # the app is where the simulator meets the model half (neither imports the other)
    register_policy("dvgformer", learned_factory)
    register_policy("rt1", learned_factory)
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
    s.add_argument("--scene-size", type=float, default=None, help="scene side in metres (default 480)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_synth)

    e = sub.add_parser("evaluate", help="fly policies in the simulator from the same starts; Markdown + JSON report",
                       description="Closed-loop evaluation over procedural evaluation scenes (10 natural types "
                                   "and a city): collision rate, Δv, Δω, flight time, distance, with bootstrap "
                                   "intervals; a plot per start, optionally an mp4 per episode.")
    e.add_argument("--policy", action="append", required=True, metavar="NAME[:ARG]",
                   help="a registered policy (repeatable; comma-separated lists too): straight[:SPEED], orbit[:RADIUS]")
    e.add_argument("--scenes", type=int, default=11, help="evaluation scenes, kinds in turn (default 11: one of each)")
    e.add_argument("--starts", type=int, default=3, help="starts per scene (default 3)")
    e.add_argument("--seconds", type=float, default=10.0, help="episode length (default 10)")
    e.add_argument("--out", default="runs/evaluate", help="report folder (default runs/evaluate)")
    e.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    e.add_argument("--kinds", help="comma-separated scene kinds (default: all 11)")
    e.add_argument("--resolution", default="225x400", help="HxW of rendered frames (default 225x400; release 168x294)")
    e.add_argument("--fpv", action="store_true", help="fly as FPV: 1.0 m per unit, 12-mm lens")
    e.add_argument("--video", action="store_true", help="an mp4 per episode (every 15-fps pose rendered)")
    e.add_argument("--no-plots", action="store_true", help="no trajectory plots")
    e.add_argument("--backend", choices=["embree", "blender"], default="embree",
                   help="RGB renderer: embree (default) or blender (Cycles CPU; needs bpy, see docs/SIMULATOR.md)")
    e.add_argument("--samples", type=int, default=1, help="Cycles samples per pixel with --backend blender (default 1)")
    e.add_argument("--scene-size", type=float, default=None, help="scene side in metres (default 480)")
    e.add_argument("--no-progress", action="store_true", help="no progress bar")
    e.set_defaults(func=cmd_evaluate)


def _scene_config(size):
    from sim.scenes import SceneConfig

    return SceneConfig() if size is None else SceneConfig(size_m=size)


def cmd_synth(args) -> int:
    from sim.synth import SynthConfig, synthesize

    if args.flights < 1 or args.seconds <= 0 or args.per_scene < 1:
        print("pipeline synth: --flights, --seconds and --per-scene must be positive", file=sys.stderr)
        return 2
    config = SynthConfig(flights=args.flights, seconds=args.seconds, seed=args.seed, flights_per_scene=args.per_scene,
                         jobs=args.jobs, scene=_scene_config(args.scene_size))
    synthesize(args.workdir, config, progress=not args.no_progress)
    return 0


def cmd_evaluate(args) -> int:
    from sim.evaluate import POLICIES, EvalConfig, evaluate, resolve_policy
    from sim.scenes import SCENE_TYPES

    specs = [p.strip() for item in args.policy for p in item.split(",") if p.strip()]
    for spec in specs:
        try:
            resolve_policy(spec)
        except KeyError:
            print(f"pipeline evaluate: unknown policy {spec!r}; registered: {', '.join(sorted(POLICIES))}",
                  file=sys.stderr)
            return 2
    kinds = tuple(k.strip() for k in args.kinds.split(",")) if args.kinds else SCENE_TYPES
    unknown = [k for k in kinds if k not in SCENE_TYPES]
    if unknown or args.scenes < 1 or args.starts < 1 or args.seconds <= 0:
        print(f"pipeline evaluate: bad arguments (unknown kinds {unknown}; --scenes, --starts, --seconds must be "
              "positive)", file=sys.stderr)
        return 2
    if args.backend == "blender":
        from sim.blender import blender_status

        status = blender_status()
        if status:
            print(f"pipeline evaluate: {status}", file=sys.stderr)
            return 2
    config = EvalConfig(scenes=args.scenes, starts=args.starts, seconds=args.seconds, kinds=kinds, fpv=args.fpv,
                        resolution=args.resolution, jobs=args.jobs, plots=not args.no_plots, video=args.video,
                        backend=args.backend, blender_samples=args.samples, scene=_scene_config(args.scene_size))
    command = "pipeline " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:2] == ["evaluate"] else None
    report = evaluate(specs, config, args.out, progress=not args.no_progress, command=command)
    for spec, stats in report["summary"]["policies"].items():
        c = stats["collided"]
        print(f"{spec}: collision {c['mean']:.1f} % [{c['low']:.1f}, {c['high']:.1f}] over {stats['episodes']} episodes")
    print(f"report: {args.out}/report.md")
    return 0
