"""``pipeline``: run, inspect and unlock a DroneMotion pipeline workdir.

Exit status: 0 when the command did its work (a run whose items failed included: the
failures are rows, see ``status``); 1 with ``run --strict`` when any item this run ran
failed; 2 for bad input (config, params, sources, paths) before anything ran; 3 when the
workdir is locked by another run.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from pathlib import Path

from app.report import print_dataset_statistics
from pipeline.config import (
    RunConfig,
    apply_overrides,
    build_params,
    field_docs,
    load_config,
    params_help,
)
from pipeline.lock import LockedError, RunLock, unlock
from pipeline.worker import joblib_workers_follow_this_process
from poses import FPS


def _stages():
    from stages import default_stages
    return default_stages()


def _add_common(parser: argparse.ArgumentParser) -> None:
    docs = field_docs(RunConfig)
    parser.add_argument("--config", help="TOML config file (see README)")
    parser.add_argument("--workdir", help=docs["workdir"] + " Default: ./work")
    parser.add_argument("--source", action="append", default=[], metavar="URL|PATH|QUERY",
                        help=docs["sources"] + " Repeatable; replaces the config's sources.")
    parser.add_argument("--set", action="append", default=[], metavar="STAGE.FIELD=VALUE",
                        help="Override a stage parameter (see `pipeline params`).")


def _config(args, use_last_run: bool = True, running: dict | None = None) -> RunConfig:
    """``running``: the lock record's ``run`` of a live run, described instead of the last one."""
    config = load_config(args.config)
    if args.workdir:
        config.workdir = args.workdir
    if args.source:
        config.sources = list(args.source)
    from pipeline.runner import Pipeline
    last = Path(config.workdir) / Pipeline.LAST_RUN
    if use_last_run and not args.config and not args.source and (running or last.exists()):
        # status/show with no sources given: describe what the last run of this workdir ran
        saved = running or json.loads(last.read_text())
        config.sources, config.stages = saved["sources"], saved["stages"]
    apply_overrides(config, args.set)
    for name in ("executor", "workers", "scheduler"):
        value = getattr(args, name, None)
        if value is not None:
            setattr(config, name, value)
    return config


def _pipeline(config: RunConfig):
    from pipeline.runner import Pipeline
    return Pipeline(_stages(), config)


def build_parser() -> argparse.ArgumentParser:
    docs = field_docs(RunConfig)
    parser = argparse.ArgumentParser(prog="pipeline", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run the stages (cached items are skipped)")
    _add_common(run)
    run.add_argument("--until", metavar="STAGE", help="run up to and including this stage")
    run.add_argument("--only", metavar="STAGE", help="run only this stage, on its upstream's current rows")
    run.add_argument("--retry-failed", action="store_true", help="run failed items again")
    run.add_argument("--dry-run", action="store_true", help="print the plan and run nothing")
    run.add_argument("--workers", type=int, help=docs["workers"])
    run.add_argument("--executor", choices=["local", "dask"], help=docs["executor"])
    run.add_argument("--scheduler", metavar="ADDR", help=docs["scheduler"])
    run.add_argument("--no-progress", action="store_true", help="no progress bars")
    run.add_argument("--strict", action="store_true",
                     help="exit with status 1 when any item this run ran failed")

    status = sub.add_parser("status", help="per stage: done / cached / to do / dropped / failed, and why")
    _add_common(status)

    show = sub.add_parser("show", help="rows and statistics of one stage")
    _add_common(show)
    show.add_argument("stage")
    show.add_argument("--json", action="store_true", help="one JSON object per manifest row")
    show.add_argument("--status", choices=["ok", "dropped", "failed"], help="only rows with this status")

    unlock_ = sub.add_parser("unlock", help="remove the run lock of a dead run")
    unlock_.add_argument("--workdir", default="work")
    unlock_.add_argument("--force", action="store_true",
                         help="also remove a lock held from another host (make sure that run is dead)")

    sub.add_parser("params", help="every stage parameter with its default and meaning")

    score = sub.add_parser("score-trajectory", help="score one camera path with the ukf-threshold rules; prints JSON")
    score.add_argument("file", help="TUM text (t x y z qx qy qz qw, camera-to-world) or a COLMAP model folder")
    score.add_argument("--fps", type=float, default=float(FPS),
                       help="frame rate of a COLMAP model's images (TUM files carry their own times)")
    score.add_argument("--workdir", help="use this workdir's calibrated threshold")
    score.add_argument("--set", action="append", default=[], metavar="STAGE.FIELD=VALUE",
                       help="override a ukf-score or ukf-threshold parameter (e.g. ukf-threshold.threshold=0.3)")

    ann = sub.add_parser("annotate", help="web tool: label reconstructions (video beside its camera path)")
    _add_common(ann)
    ann.add_argument("--sample", type=int, default=200, help="reconstructions to queue (unlabeled ones)")
    ann.add_argument("--strata", default="ukf_score", help="column to stratify the sample by")
    ann.add_argument("--port", type=int, default=8765, help="port (0: any free one)")
    ann.add_argument("--host", default="127.0.0.1",
                     help="address to bind; anything but loopback requires the printed access token")
    ann.add_argument("--annotator", default=None, help="your name, stored with each label (default: $USER)")
    ann.add_argument("--labels", help="labels Parquet to append to (default WORKDIR/labels.parquet; "
                                      "with --compare REPORT/preferences.parquet)")
    ann.add_argument("--seed", type=int, default=None,
                     help="sampling seed (default: from the annotator's name, so two annotators "
                          "working at once get different clips first); with --compare: order and sides")
    ann.add_argument("--compare", metavar="REPORT",
                     help="preference study instead: pairs of videos from the same start, from a report "
                          "folder of `pipeline evaluate --video` (docs/SIMULATOR.md)")
    ann.add_argument("--pair", nargs=2, action="append", metavar=("POLICY_A", "POLICY_B"),
                     help="with --compare: the policies to compare (repeatable; default: the first learned "
                          "policy against each other)")
    ann.add_argument("--tally", action="store_true",
                     help="with --compare: print the preference rates with their intervals, write "
                          "REPORT/preference.json and .md, and exit")

    calib = sub.add_parser("calibrate", help="choose the ukf-threshold threshold from labeled reconstructions")
    _add_common(calib)
    calib.add_argument("--labels", required=True, help="labels Parquet (the annotator's, see README)")
    calib.add_argument("--out", help="folder for calibration.png and calibration-report.json "
                                     "(default WORKDIR/calibration)")
    calib.add_argument("--no-apply", action="store_true",
                       help="report only; do not set the threshold for the next run")

    demo = sub.add_parser("demo", help="render demo drone videos, serve them on 127.0.0.1, run the pipeline")
    demo.add_argument("--workdir", default="work/demo")
    demo.add_argument("--workers", type=int, default=2)
    demo.add_argument("--executor", choices=["local", "dask"], default="local")

    from app import sim_commands, train_commands
    sim_commands.add_parsers(sub)
    train_commands.add_parsers(sub)
    from app import reference_commands
    reference_commands.add_parsers(sub)
    from app import import_release as release
    release.add_parsers(sub)
    from app import view
    view.add_parsers(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        command = getattr(args, "func", None) or COMMANDS[args.command]
        with joblib_workers_follow_this_process():
            return command(args)
    except LockedError as exc:
        print(f"pipeline {args.command}: {exc}", file=sys.stderr)
        return 3
    except (ValueError, FileNotFoundError) as exc:
        print(f"pipeline {args.command}: error: {exc}", file=sys.stderr)
        return 2


def cmd_run(args) -> int:
    config = _config(args, use_last_run=False)
    pipe = _pipeline(config)
    if not config.sources:
        raise ValueError("no sources: give --source URL|PATH|QUERY or a --config with sources")
    if args.dry_run:
        print_plan(pipe, args.only or args.until, args.retry_failed)
        return 0
    summaries = pipe.run(until=args.until, only=args.only, retry_failed=args.retry_failed,
                         progress=not args.no_progress)
    pipe.remember()
    failed = sum(s.statuses["failed"] for s in summaries)
    for s in summaries:
        for reason, n in s.reasons.most_common(3):
            print(f"  {s.name} dropped {n}: {reason}")
        for error, n in s.errors.most_common(3):
            print(f"  {s.name} failed {n}: {error[:200]}")
    if failed:
        print(f"{failed} failed row(s); fix the cause and run again with --retry-failed")
    return 1 if args.strict and any(s.failed_now for s in summaries) else 0


def print_plan(pipe, until, retry_failed) -> None:
    for plan in pipe.plan(until, retry_failed=retry_failed):
        waiting = " (+ whatever upstream's pending items yield)" if plan.waiting else ""
        retry = f", {plan.retry} failed to retry" if plan.retry else ""
        print(f"{plan.stage.name:<16} {len(plan.keys)} items known: {plan.cached} cached, "
              f"{len(plan.todo)} to do{retry}{waiting}")


def cmd_status(args) -> int:
    import contextlib

    from dataset.export import export_state

    config = _config(args)
    running = _print_holder(Path(config.workdir), explicit=bool(args.config or args.source))
    pipe = _pipeline(_config(args, running=running) if running else config)
    # a run's relative sources are relative to its folder: plan them from there (status
    # only reads: committed manifest parts, the sources' stat)
    cwd = None
    last = pipe.workdir / pipe.LAST_RUN
    if running:
        cwd = running.get("cwd")
    elif not (args.config or args.source) and last.exists():
        cwd = json.loads(last.read_text()).get("cwd")
    with contextlib.chdir(cwd) if cwd and Path(cwd).is_dir() else contextlib.nullcontext():
        plans = pipe.plan()
    for plan in plans:
        view = plan.view
        rows = Counter(view["status"].to_pylist())
        items_done = len(set(view["item_key"].to_pylist()))
        pending = " (upstream not finished)" if plan.waiting else ""
        print(f"{plan.stage.name:<16} items: {items_done} done, {plan.cached} cached, "
              f"{len(plan.todo)} to do{pending} | rows: {rows['ok']} ok, {rows['dropped']} dropped, "
              f"{rows['failed']} failed")
        for reason, n in Counter(r for r in view["reason"].to_pylist() if r).most_common(5):
            print(f"    dropped {n}: {reason}")
        errors = Counter(f"{c}: {m}" for c, m in zip(view["error_class"].to_pylist(),
                                                    view["error_message"].to_pylist()) if c)
        for error, n in errors.most_common(5):
            print(f"    failed {n}: {error[:200]}")
        if plan.stage.name == "normalize" and plan.cached and (problem := export_state(pipe.workdir)):
            print(f"    export: {problem}")
    return 0


def _print_holder(workdir: Path, explicit: bool) -> dict | None:
    """Print who holds the workdir's lock and, for a pipeline run that recorded it, what it
    runs; return that record (``Pipeline.running_record``) unless ``explicit`` sources or
    a config were given, or None. Reads the lock only: safe beside the running run."""
    import time

    lock = RunLock(workdir)
    holder = lock.holder()
    if not holder:
        return None
    alive = lock.holder_alive(holder)
    since = holder.get("since")
    since = time.ctime(since) if isinstance(since, (int, float)) else "an unknown time"
    state = {True: "running", False: "not running: a killed run's lock, which the next run takes over",
             None: "on another host, which this one cannot check"}[alive]
    print(f"locked by pid {holder['pid']} on {holder['host']} since {since} ({state})")
    running = holder.get("run")
    if not isinstance(running, dict) or not isinstance(running.get("sources"), list):
        print("    (its lock does not say what it runs: the counts below are for the last finished run's sources)")
        return None
    covers = (f"only {running['only']}" if running.get("only") else
              f"up to {running['until']}" if running.get("until") else "every stage")
    sources = running["sources"]
    shown = ", ".join(sources[:5]) + (f", … ({len(sources) - 5} more)" if len(sources) > 5 else "")
    print(f"    pipeline run ({covers}{', retrying failed items' if running.get('retry_failed') else ''}) "
          f"in {running.get('cwd', '?')}")
    print(f"    sources ({len(sources)}): {shown}")
    if explicit:
        print("    the counts below are for the sources/config given here, not that run's")
        return None
    print("    what its committed manifest parts say so far (items in flight are not counted yet):" if alive is not False
          else "    what its committed manifest parts hold (a kill loses only the items it had in flight):")
    return running


def _clean(value):
    if isinstance(value, float) and math.isnan(value):
        return None
    return value


def cmd_show(args) -> int:
    pipe = _pipeline(_config(args))
    if args.stage not in pipe.by_name:
        raise ValueError(f"unknown stage {args.stage!r}; stages: {list(pipe.by_name)}")
    view = pipe.current_view(args.stage)
    rows = view.to_pylist()
    if args.status:
        rows = [r for r in rows if r["status"] == args.status]
    if args.json:
        for row in rows:
            print(json.dumps({k: _clean(v) for k, v in row.items()}, ensure_ascii=False))
        return 0
    counts = Counter(r["status"] for r in rows)
    print(f"{args.stage}: {len(rows)} rows ({counts['ok']} ok, {counts['dropped']} dropped, "
          f"{counts['failed']} failed)")
    stage = pipe.by_name[args.stage]
    shown = [c for c in ("video_id", "clip_id", "title", "start_s", "end_s", "duration_s", "width",
                         "height", "caption_kinds", "ukf_score") if c in pipe.columns[stage.name]][:6]
    for row in rows[:50]:
        detail = row["reason"] or (f"{row['error_class']}: {row['error_message']}" if row["error_class"] else "")
        cells = "  ".join(f"{c}={_fmt(row.get(c))}" for c in shown)
        print(f"  {row['status']:<8} {cells}  {detail[:120]}")
    if len(rows) > 50:
        print(f"  … {len(rows) - 50} more (use --json)")
    durations = [r["duration_s"] for r in rows if r["status"] == "ok" and r.get("duration_s")]
    if durations:
        print(f"  ok duration: total {sum(durations) / 3600:.3f} h, mean {sum(durations) / len(durations):.2f} s")
    if args.stage == "normalize":
        print_dataset_statistics(pipe)
    return 0


def _fmt(value):
    return f"{value:.3f}" if isinstance(value, float) else value


def cmd_unlock(args) -> int:
    holder = unlock(Path(args.workdir), force=args.force)
    if holder is None:
        print(f"{args.workdir}: not locked")
    else:
        print(f"{args.workdir}: removed lock of pid {holder.get('pid')} on {holder.get('host')}")
    return 0


def cmd_params(args) -> int:
    for stage in _stages():
        print(f"[stages.{stage.name}]  (code_version {stage.code_version})")
        for line in params_help(stage.Params):
            print(f"  {line}")
    return 0


def cmd_demo(args) -> int:
    from app.demo import run_demo
    return run_demo(Path(args.workdir), workers=args.workers, executor=args.executor)


def cmd_score_trajectory(args) -> int:
    from poses import FPS
    from poses.io import read_colmap_model, read_tum
    from poses.path import resample
    from quality.rules import evaluate_path

    config = RunConfig(workdir=args.workdir or "work")
    apply_overrides(config, args.set)
    stray = set(config.stages) - {"ukf-score", "ukf-threshold"}
    if stray:
        raise ValueError(f"--set here takes ukf-score.FIELD=VALUE or ukf-threshold.FIELD=VALUE, "
                         f"got stage(s) {sorted(stray)}")
    if args.workdir:
        pipe = _pipeline(config)
        score_params, rule_params = (pipe.params(pipe.by_name[n]) for n in ("ukf-score", "ukf-threshold"))
    else:
        stages = {s.name: s for s in _stages()}
        score_params, rule_params = (build_params(stages[n].Params, config.stages.get(n, {}), n, origin="--set")
                                     for n in ("ukf-score", "ukf-threshold"))
    path = Path(args.file)
    try:
        if path.is_dir():
            times, centers, quats = read_colmap_model(path, args.fps)
        elif path.is_file():
            times, centers, quats = read_tum(path)
        else:
            raise FileNotFoundError(f"{path}: no such file or folder")
        times, centers, quats = resample(times, centers, quats, FPS)
        result = evaluate_path(centers, quats, score_params, rule_params)
    except ValueError as exc:
        message = str(exc)
        raise ValueError(message if message.startswith(str(path)) else f"{path}: {message}") from None
    result = {"file": str(path), "input_poses": int(len(times)), **result,
              "threshold": rule_params.threshold}
    print(json.dumps({k: (round(v, 6) if isinstance(v, float) else v) for k, v in result.items()}))
    return 0


def _stage(name: str):
    return next(s for s in _stages() if s.name == name)


def cmd_annotate(args) -> int:
    import functools
    import getpass

    from annotator.server import build_session, serve

    if args.compare:
        from annotator.compare import run_compare

        return run_compare(args.compare, args.labels, args.annotator or getpass.getuser(), args.pair, args.host,
                           args.port, args.seed, tally_only=args.tally, log=functools.partial(print, flush=True))
    if args.pair or args.tally:
        raise ValueError("--pair and --tally go with --compare REPORT")
    pipe = _pipeline(_config(args))
    labels = Path(args.labels) if args.labels else pipe.workdir / "labels.parquet"
    session = build_session(pipe.workdir, labels, args.annotator or getpass.getuser(), args.sample,
                            args.strata, args.host, pipe.params(pipe.by_name["ukf-score"]),
                            pipe.params(pipe.by_name["ukf-threshold"]), args.seed)
    serve(session, args.host, args.port, log=functools.partial(print, flush=True))
    return 0


def cmd_calibrate(args) -> int:
    from manifests.store import atomic_write_bytes
    from quality.calibration import calibrate

    pipe = _pipeline(_config(args))
    labels = Path(args.labels)
    if not labels.is_file():
        raise FileNotFoundError(f"{labels}: no labels file")
    stage = pipe.by_name["ukf-threshold"]
    current = pipe.params(stage).threshold
    # every scored reconstruction this workdir has seen (a score does not depend on the
    # threshold), newest first wins; ukf-score's input is the sfm row, the labels' id
    rows = pipe.store("ukf-score").read().select(["input_id", "ukf_score", "finished_at"]).to_pylist()
    scores = {r["input_id"]: r["ukf_score"] for r in sorted(rows, key=lambda r: r["finished_at"] or "")
              if r["ukf_score"] is not None}
    out = Path(args.out) if args.out else pipe.workdir / "calibration"
    report = calibrate(labels, scores, out, current)
    print(f"labels: {report['labeled']} reconstructions ({report['correct']} correct, "
          f"{report['incorrect']} incorrect, {len(report['unscored'])} without a score)")
    print(f"AUC {report['auc']:.3f}; threshold {report['threshold']:.4f} (was {current}): "
          f"precision {report['precision']:.3f}, recall {report['recall']:.3f}, "
          f"incorrect rejected {report['incorrect_rejected']:.3f}")
    print(f"plot: {report['plot']}\nreport: {out / 'calibration-report.json'}")
    if not args.no_apply:
        pipe.workdir.mkdir(parents=True, exist_ok=True)
        doc = {"stages": {stage.name: {"threshold": report["threshold"]}},
               "labels": str(labels.resolve()), "auc": report["auc"]}
        atomic_write_bytes(pipe.workdir / pipe.CALIBRATION, json.dumps(doc, indent=1).encode())
        explicit = pipe.config.stages.get(stage.name, {}).get("threshold")
        note = (f" (but your config/--set gives threshold={explicit}, which wins)"
                if explicit is not None else "")
        print(f"set {stage.name}.threshold = {report['threshold']:.4f} for the next run of "
              f"{pipe.workdir}{note}: ukf-threshold and normalize re-run, nothing upstream")
    return 0


COMMANDS = {"run": cmd_run, "status": cmd_status, "show": cmd_show, "unlock": cmd_unlock,
            "params": cmd_params, "demo": cmd_demo, "score-trajectory": cmd_score_trajectory,
            "calibrate": cmd_calibrate, "annotate": cmd_annotate}

if __name__ == "__main__":
    sys.exit(main())
