"""The preference study: two policies' videos from the same start, judged blind.

    pipeline evaluate --policy dvgformer:CKPT --policy rt1:CKPT --video --out runs/eval
    pipeline annotate --compare runs/eval              # the page, on 127.0.0.1
    pipeline annotate --compare runs/eval --tally      # → runs/eval/preference.{json,md}

As in the paper's user study (Table 2, "preference"): a **trial** is a pair of policies
and one start of the evaluation (same scene, same start pose); the page plays the two
episodes' videos side by side and the annotator says which shot is better, or that they
are tied (keys ← → ↓, or the buttons).

- Which policies: every policy of the report against the first learned one
  (``report["learned"]``, written by ``sim/evaluate.py``; the first policy when none is
  learned), or the pairs given (``--pair A B``).
- Blind: the page only sees a trial id, the scene and the start; the videos come as
  ``/video/<trial>/left`` and ``/right``. The server alone knows which policy is on which
  side and writes it into the labels with the choice. Nothing else the page can fetch
  depends on the sides while the study is open for its annotator:

  * the tally (``/api/tally``) is refused (403) until this annotator has judged every
    trial of the study (then it is *closed* for them: nothing they learn can change a
    judgement); before, it is the command line's (``--tally``). A tally that moved after
    a judgement would say which policy was on the chosen side;
  * a judgement cannot be replaced: a second one of the same trial by the same
    annotator is refused (409) under the labels file's lock, so peeking and re-judging
    gains nothing and nothing stored is lost;
  * a video is served without validators (no ``ETag``, no ``Last-Modified``; ``no-store``):
    with three policies the anchor's video is a side of two trials of one start, and a
    validator that matched across them would say where the anchor is.
- Sides are counterbalanced per pair: half the trials show the pair's first policy on the
  left (the odd one by a coin), which ones drawn from the seed; the presentation order is
  shuffled by the same seed. The seed (default: from the annotator's name) is stored with
  every judgement, and so are the sides.
- A trial's id hashes the pair, the start and the two videos' contents, so reopening the
  study (same or another seed) continues with the trials this annotator has not judged,
  and a re-rendered video is a new trial.
- Labels: one Parquet file (default ``REPORT/preferences.parquet``) with the labeling
  tool's discipline (``annotator.labels``: a lock, read, append, atomic rename). One
  judgement per trial and annotator (files written before replacement was refused may
  hold more: the first one, made blind, counts).

The tally (``tally``), per pair (A, B), over the first judgement of each annotator on
each trial::

    n = wins_A + wins_B + ties
    p_A = (wins_A + ties / 2) / n                         # ties count half: p_A + p_B = 1
    Wilson score interval, z = 1.959964 (95 %):
        centre = (p + z²/2n) / (1 + z²/n)
        half   = z · sqrt(p (1 − p) / n + z² / 4n²) / (1 + z²/n)
        [max(0, centre − half), min(1, centre + half)]
    p_B = 1 − p_A, interval [1 − high_A, 1 − low_A]

A tie scores 0.5, whose variance is below a win's or a loss's, so with ties the
binomial interval is conservative. Judgements are taken as independent: several
annotators judging the same start are not, and the interval is then too narrow (the
number of distinct starts is reported beside it). ``left_chosen`` is the same interval on
how often the left video won (ties left out): far from 50 % means a position bias.

Served by the labeling tool's server (``annotator.server.serve_app``) behind the same
checks (``annotator.security``: Host, CSRF token, access token beyond loopback, body cap,
no framing); a video is served only as a side of a trial of this study, from a path that
was checked to lie inside the report folder.
"""
from __future__ import annotations

import hashlib
import json
import math
import random
import secrets
import zlib
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path

import pyarrow as pa

from annotator.labels import LabelStore
from manifests.store import atomic_write_bytes

STATIC = Path(__file__).parent / "static"
STATIC_FILES = {"compare.js": "text/javascript", "compare.css": "text/css", "style.css": "text/css"}
CHOICES = ("left", "right", "tie")
Z_95 = 1.959964
LABELS_NAME = "preferences.parquet"

SCHEMA = pa.schema([
    ("trial_id", pa.string()), ("scene", pa.string()), ("kind", pa.string()), ("start", pa.int64()),
    ("policy_a", pa.string()), ("policy_b", pa.string()),          # the pair, as the study names it
    ("left_policy", pa.string()), ("right_policy", pa.string()),    # what the annotator saw where
    ("choice", pa.string()),                                        # left / right / tie
    ("preferred", pa.string()),                                     # the chosen policy; null for a tie
    ("annotator", pa.string()), ("judged_at", pa.string()),         # ISO 8601, UTC
    ("side_seed", pa.int64()),
])


# ---------------------------------------------------------------- the report and its trials

@dataclass(frozen=True)
class Trial:
    id: str
    scene: str
    kind: str
    start: int
    pair: tuple[str, str]
    """(A, B): the study's order; A's preference is the one tallied first."""
    videos: dict = field(hash=False)
    """policy → mp4 path (inside the report folder)."""
    left: str = ""
    """The policy shown on the left (the other one is on the right)."""

    @property
    def right(self) -> str:
        return self.pair[1] if self.left == self.pair[0] else self.pair[0]


def load_report(report_dir: str | Path) -> dict:
    """``REPORT/report.json`` of ``pipeline evaluate --video``, checked for what a study needs."""
    path = Path(report_dir) / "report.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no evaluation report (write one with pipeline evaluate ... --video --out DIR)")
    try:
        report = json.loads(path.read_text())
    except ValueError as exc:
        raise ValueError(f"{path}: not JSON ({exc})") from None
    if not isinstance(report, dict) or not report.get("episodes") or not report.get("policies"):
        raise ValueError(f"{path}: no episodes or policies in this report")
    if len(report["policies"]) < 2:
        raise ValueError(f"{path}: one policy ({report['policies'][0]}); a preference study needs two")
    return report


def policy_pairs(report: dict, chosen: list | None = None) -> list[tuple[str, str]]:
    """The pairs to study: ``chosen`` (checked against the report), or every policy against
    the first learned one (the first policy when the report has no learned policy)."""
    policies = list(report["policies"])
    if chosen:
        pairs = []
        for a, b in chosen:
            for p in (a, b):
                if p not in policies:
                    raise ValueError(f"--pair: policy {p!r} is not in this report (its policies: {', '.join(policies)})")
            if a == b:
                raise ValueError(f"--pair: {a!r} against itself")
            pairs.append((a, b))
        return list(dict.fromkeys(pairs))
    learned = [p for p in report.get("learned", []) if p in policies]
    anchor = learned[0] if learned else policies[0]
    return [(anchor, p) for p in policies if p != anchor]


def _sha256(path: Path, cache: dict) -> str:
    if path not in cache:
        cache[path] = hashlib.sha256(path.read_bytes()).hexdigest()
    return cache[path]


def episode_videos(report: dict, report_dir: Path) -> dict[tuple[str, int], dict[str, dict]]:
    """(scene, start) → policy → episode, each with its ``video`` resolved to a file inside
    ``report_dir``. A missing video or one pointing outside the folder is an error."""
    root = report_dir.resolve()
    starts: dict[tuple[str, int], dict[str, dict]] = {}
    for e in report["episodes"]:
        what = f"{report_dir}/report.json: episode {e.get('scene')} start {e.get('start')} ({e.get('policy')})"
        if not isinstance(e.get("scene"), str) or not isinstance(e.get("start"), int) or not isinstance(e.get("policy"), str):
            raise ValueError(f"{what}: an episode needs its scene, start and policy")
        if not e.get("video"):
            raise ValueError(f"{what} has no video: run pipeline evaluate with --video")
        video = (root / e["video"]).resolve()
        if not video.is_relative_to(root) or video.suffix != ".mp4":
            raise ValueError(f"{what}: video {e['video']!r} is not an mp4 inside the report folder")
        if not video.is_file():
            raise FileNotFoundError(f"{what}: video {video} is missing")
        starts.setdefault((e["scene"], int(e["start"])), {})[e["policy"]] = {**e, "video_file": video}
    return starts


def trial_id(pair, scene: str, start: int, video_hashes) -> str:
    """Independent of the pair's order and of the sides: the pair, the start, the two videos."""
    key = json.dumps({"pair": sorted(pair), "scene": scene, "start": start, "videos": sorted(video_hashes)},
                     sort_keys=True)
    return hashlib.sha256(key.encode()).hexdigest()[:16]


def first_on_left(ids: list[str], pair: tuple[str, str], seed: int) -> dict[str, bool]:
    """trial id → whether the pair's first policy is on the left: half of the trials each
    way (an odd one out by a coin), which ones drawn from ``seed``."""
    rng = random.Random(f"{seed}:{pair[0]}|{pair[1]}")
    ids = sorted(ids)
    flags = [i < len(ids) // 2 for i in range(len(ids))]
    if len(ids) % 2:
        flags[-1] = rng.random() < 0.5
    rng.shuffle(flags)
    return dict(zip(ids, flags))


def make_trials(report: dict, report_dir: Path, pairs: list[tuple[str, str]], seed: int,
                hashes: dict | None = None) -> list[Trial]:
    """Every trial of ``pairs`` (starts where both policies have a video), sides assigned,
    in a seeded random order. ``hashes``: a cache of the videos' sha256 (path → hex)."""
    starts = episode_videos(report, report_dir)
    hashes = {} if hashes is None else hashes
    trials = []
    for pair in pairs:
        unsided = []
        for (scene, start), by_policy in starts.items():
            if not all(p in by_policy for p in pair):
                continue
            videos = {p: by_policy[p]["video_file"] for p in pair}
            tid = trial_id(pair, scene, start, [_sha256(v, hashes) for v in videos.values()])
            unsided.append(Trial(tid, scene, by_policy[pair[0]].get("kind", ""), start, pair, videos))
        sides = first_on_left([t.id for t in unsided], pair, seed)
        trials += [replace(t, left=t.pair[0] if sides[t.id] else t.pair[1]) for t in unsided]
    random.Random(seed).shuffle(trials)
    return trials


# ---------------------------------------------------------------- the labels file

class AlreadyJudgedError(Exception):
    """A second judgement of one trial by one annotator (the first stands)."""


class JudgementStore(LabelStore):
    """The preference labels: the labeling tool's file discipline (``LabelStore``: a lock
    on ``<file>.lock``, read, append one row, write a temporary file and rename it over),
    with the judgement schema above instead of the reconstruction labels', and at most
    one judgement per trial and annotator."""

    schema = SCHEMA

    def append(self, row: dict) -> dict:
        if row.get("choice") not in CHOICES:
            raise ValueError(f"choice must be one of {CHOICES}, got {row.get('choice')!r}")
        if not row.get("annotator"):
            raise ValueError("an annotator name is required")

        def not_judged_yet(stored):
            # checked under the file's lock: two servers of one annotator cannot both pass
            for r in stored.select(["trial_id", "annotator", "choice", "judged_at"]).to_pylist():
                if (r["trial_id"], r["annotator"]) == (row["trial_id"], row["annotator"]):
                    raise AlreadyJudgedError(
                        f"trial {row['trial_id']} was already judged by {row['annotator']!r} "
                        f"({r['choice']} at {r['judged_at']}, in {self.path}): a judgement cannot be replaced")

        return self._append_row(row, check=not_judged_yet)

    def judgements(self) -> dict[tuple[str, str], dict]:
        """(trial id, annotator) → that annotator's judgement of the trial: the first one
        (a file from before replacements were refused may hold later ones, made after the
        annotator could have learned the sides)."""
        first: dict[tuple[str, str], dict] = {}
        for r in self.read().to_pylist():
            first.setdefault((r["trial_id"], r["annotator"]), r)
        return first

    def labeled_ids(self) -> set[str]:
        return set(self.read()["trial_id"].to_pylist())


def judgement(trial: Trial, choice: str, annotator: str, seed: int) -> dict:
    """The row stored for one judgement: the pair, who was where, the choice and the policy it means."""
    if choice not in CHOICES:
        raise ValueError(f"choice must be one of {CHOICES}, got {choice!r}")
    preferred = {"left": trial.left, "right": trial.right, "tie": None}[choice]
    return {"trial_id": trial.id, "scene": trial.scene, "kind": trial.kind, "start": trial.start,
            "policy_a": trial.pair[0], "policy_b": trial.pair[1], "left_policy": trial.left,
            "right_policy": trial.right, "choice": choice, "preferred": preferred, "annotator": annotator,
            "judged_at": datetime.now(UTC).isoformat(timespec="milliseconds"), "side_seed": seed}


# ---------------------------------------------------------------- the tally

def wilson_interval(successes: float, n: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval of a proportion ``successes / n`` (successes may be fractional:
    ties count half). NaN for n = 0."""
    if n <= 0:
        return float("nan"), float("nan")
    p = successes / n
    denominator = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denominator
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denominator
    return max(0.0, centre - half), min(1.0, centre + half)


def _rate(successes: float, n: int) -> dict:
    low, high = wilson_interval(successes, n)
    return {"rate": successes / n if n else float("nan"), "low": low, "high": high}


def tally(rows: list[dict], pairs: list[tuple[str, str]] | None = None) -> list[dict]:
    """Per policy pair: wins, ties, each policy's preference rate with its Wilson interval,
    and how often the left video won. ``rows``: the judgements (one per trial and annotator,
    see ``JudgementStore.judgements``). Pairs come in the order of ``pairs`` (with that
    orientation, even at zero judgements), then any other pair met in ``rows``."""
    order = list(pairs or [])
    for r in rows:
        if not any({r["policy_a"], r["policy_b"]} == set(p) for p in order):
            order.append((r["policy_a"], r["policy_b"]))
    out = []
    for a, b in order:
        mine = [r for r in rows if {r["policy_a"], r["policy_b"]} == {a, b}]
        wins_a = sum(r["preferred"] == a for r in mine)
        wins_b = sum(r["preferred"] == b for r in mine)
        ties = sum(r["choice"] == "tie" for r in mine)
        n = wins_a + wins_b + ties
        rate_a = _rate(wins_a + ties / 2, n)
        rate_b = {"rate": 1 - rate_a["rate"], "low": 1 - rate_a["high"], "high": 1 - rate_a["low"]}
        left = sum(r["choice"] == "left" for r in mine)
        decided = wins_a + wins_b
        out.append({"policies": [a, b], "judgements": n, "wins": {a: wins_a, b: wins_b}, "ties": ties,
                    "starts": len({(r["scene"], r["start"]) for r in mine}),
                    "annotators": len({r["annotator"] for r in mine}),
                    "preference": {a: rate_a, b: rate_b},
                    "left_chosen": {"count": left, "decided": decided, **_rate(left, decided)}})
    return out


FORMULA = ("preference(A) = (wins_A + ties/2) / n over the first judgement of each annotator on each trial; "
           "95 % Wilson score interval, z = 1.959964: centre = (p + z²/2n)/(1 + z²/n), "
           "half = z·sqrt(p(1−p)/n + z²/4n²)/(1 + z²/n); preference(B) = 1 − preference(A)")


def finite(value):
    """``value`` with every NaN (a rate over zero judgements) as None, for strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    return value


def _pct(stat: dict) -> str:
    if not math.isfinite(stat["rate"]):
        return "–"
    return f"{100 * stat['rate']:.1f} % [{100 * stat['low']:.1f}, {100 * stat['high']:.1f}]"


def tally_markdown(result: dict) -> str:
    lines = ["# Preference study", "", f"Report: `{result['report']}`; labels: `{result['labels']}`.", "",
             "| policy | against | judgements | starts | wins | losses | ties | preference [95 % CI] |",
             "|---|---|---|---|---|---|---|---|"]
    for t in result["pairs"]:
        for me, other in (t["policies"], t["policies"][::-1]):
            lines.append(f"| {me} | {other} | {t['judgements']} | {t['starts']} | {t['wins'][me]} | "
                         f"{t['wins'][other]} | {t['ties']} | {_pct(t['preference'][me])} |")
    lines += [""]
    for t in result["pairs"]:
        lc = t["left_chosen"]
        lines.append(f"- {t['policies'][0]} vs {t['policies'][1]}: {t['annotators']} annotator(s); the left "
                     f"video won {lc['count']} of {lc['decided']} decided judgements: {_pct(lc)} "
                     "(far from 50 %: a position bias).")
    lines += ["", f"Formula: {result['formula']}. Ties scoring ½ make the interval conservative; judgements of "
              "one start by several annotators are not independent (the interval is then too narrow).",
              "Paper, Table 2 (184 videos): DVGFormer 70.5 %, RT-1 inspired 29.5 %.", ""]
    return "\n".join(lines)


# ---------------------------------------------------------------- the session and its page

@dataclass
class CompareSession:
    report_dir: Path
    store: JudgementStore
    annotator: str
    seed: int
    pairs: list[tuple[str, str]]
    trials: list[Trial]
    """This study's trials, in presentation order."""
    report_trials: set[str]
    """The ids of every trial of every pair of the report's policies (what the tally counts)."""
    token: str | None = None
    by_id: dict[str, Trial] = field(default_factory=dict)

    def __post_init__(self):
        self.by_id = {t.id: t for t in self.trials}

    def summary(self) -> dict:
        """What the page sees: trials without their sides, this annotator's choices."""
        mine = {tid: r["choice"] for (tid, who), r in self.store.judgements().items() if who == self.annotator}
        items = [{"id": t.id, "scene": t.scene, "kind": t.kind, "start": t.start, "choice": mine.get(t.id)}
                 for t in self.trials]
        judged = sum(1 for i in items if i["choice"])
        return {"annotator": self.annotator, "report": str(self.report_dir), "labels_file": str(self.store.path),
                "pairs": [list(p) for p in self.pairs], "items": items,
                "judged": judged, "total": len(items), "closed": judged == len(items)}

    def tally(self) -> dict:
        rows = [r for r in self.store.judgements().values() if r["trial_id"] in self.report_trials]
        return {"report": str(self.report_dir), "labels": str(self.store.path), "formula": FORMULA, "z": Z_95,
                "pairs": tally(rows, self.pairs)}

    def judge(self, trial: Trial, choice: str) -> dict:
        return self.store.append(judgement(trial, choice, self.annotator, self.seed))


def build_compare_session(report_dir: str | Path, labels_path: str | Path | None, annotator: str,
                          pairs: list | None = None, host: str = "127.0.0.1", seed: int | None = None) -> CompareSession:
    from annotator.server import LOOPBACK

    report_dir = Path(report_dir)
    report = load_report(report_dir)
    if not annotator:
        raise ValueError("an annotator name is required")
    if seed is None:  # like the labeling tool: two annotators get different orders and sides
        seed = zlib.crc32(annotator.encode())
    study = policy_pairs(report, pairs)
    hashes: dict = {}
    trials = make_trials(report, report_dir, study, seed, hashes)
    if not trials:
        raise ValueError(f"{report_dir}: no start has videos of both policies of {study}")
    policies = list(report["policies"])
    every_pair = [(a, b) for i, a in enumerate(policies) for b in policies[i + 1:]]
    report_trials = {t.id for t in make_trials(report, report_dir, every_pair, seed, hashes)}
    store = JudgementStore(labels_path or report_dir / LABELS_NAME)
    token = None if host in LOOPBACK else secrets.token_urlsafe(18)
    return CompareSession(report_dir, store, annotator, seed, study, trials, report_trials, token)


def create_compare_app(session: CompareSession, host: str = "127.0.0.1"):
    """The study's Starlette app, behind ``annotator.security``'s middleware (see
    ``annotator.server.create_app`` for what each check stops)."""
    from starlette.applications import Starlette
    from starlette.requests import Request
    from starlette.responses import FileResponse, JSONResponse, PlainTextResponse, Response
    from starlette.routing import Route

    from annotator import security
    from annotator.server import page_handlers

    class VideoResponse(FileResponse):
        """A file with its length but no validators: Starlette's ETag and Last-Modified
        come from the file's mtime and size, the same for one video shown in two trials
        (byte ranges still work: seeking needs no validator)."""

        def set_stat_headers(self, stat_result):
            self.headers.setdefault("content-length", str(stat_result.st_size))

    csrf_token = security.new_token()
    index, static = page_handlers("compare.html", STATIC_FILES, csrf_token)

    async def queue(request: Request):
        return JSONResponse(session.summary())

    async def tally_route(request: Request):
        # closed until this annotator has judged every trial: a tally that moves after a
        # judgement says which policy was on the chosen side
        left = (summary := session.summary())["total"] - summary["judged"]
        if left:
            return JSONResponse({"error": f"the tally opens when every trial of this study is judged ({left} of "
                                          f"{summary['total']} left); the command line has it now: pipeline "
                                          f"annotate --compare {session.report_dir} --tally"}, 403)
        return JSONResponse(finite(session.tally()))

    async def video(request: Request):
        trial = session.by_id.get(request.path_params["tid"])
        side = request.path_params["side"]
        if trial is None or side not in ("left", "right"):
            return PlainTextResponse("not found", 404)
        path = trial.videos[trial.left if side == "left" else trial.right]
        if not path.is_file():
            return PlainTextResponse("not found", 404)
        # no-store: /video/<trial>/left is another policy's video under another seed
        return VideoResponse(path, media_type="video/mp4", headers={"cache-control": "no-store"})

    async def judge(request: Request):
        body = security.parse_json_object(await request.body(), ("id", "choice"))
        if isinstance(body, str):
            return JSONResponse({"error": body}, 400)
        trial = session.by_id.get(body["id"])
        if trial is None:
            return JSONResponse({"error": "no such trial in this study"}, 404)
        try:
            row = session.judge(trial, body["choice"])
        except AlreadyJudgedError as exc:
            return JSONResponse({"error": str(exc)}, 409)
        except ValueError as exc:
            return JSONResponse({"error": str(exc)}, 400)
        # blind: the answer names no policy
        return JSONResponse({"saved": {"id": trial.id, "choice": row["choice"], "judged_at": row["judged_at"]},
                             "judged": session.summary()["judged"]})

    async def no_icon(request: Request):
        return Response(status_code=204)

    routes = [Route("/", index), Route("/favicon.ico", no_icon), Route("/static/{name}", static),
              Route("/api/queue", queue), Route("/api/tally", tally_route),
              Route("/video/{tid}/{side}", video), Route("/api/judge", judge, methods=["POST"])]
    app = Starlette(routes=routes, middleware=security.middleware(host, session.token, csrf_token))
    app.state.csrf_token = csrf_token
    return app


def write_tally(session: CompareSession) -> tuple[dict, str]:
    """The tally as JSON and Markdown, written to ``REPORT/preference.json`` and ``.md``."""
    result = session.tally()
    markdown = tally_markdown(result)
    text = json.dumps(finite(result), indent=1, allow_nan=False)
    atomic_write_bytes(session.report_dir / "preference.json", text.encode())
    atomic_write_bytes(session.report_dir / "preference.md", markdown.encode())
    return result, markdown


def run_compare(report_dir, labels=None, annotator: str = "", pairs=None, host: str = "127.0.0.1",
                port: int = 8765, seed: int | None = None, tally_only: bool = False, log=print) -> int:
    """``pipeline annotate --compare REPORT [--tally]``."""
    from annotator.server import serve_app

    session = build_compare_session(report_dir, labels, annotator, pairs, host, seed)
    if tally_only:
        _, markdown = write_tally(session)
        log(markdown)
        log(f"written: {session.report_dir / 'preference.json'}, {session.report_dir / 'preference.md'}")
        return 0
    judged = session.summary()["judged"]
    banner = (f"preference study: {len(session.trials)} trials ({judged} judged) of "
              f"{', '.join(f'{a} vs {b}' for a, b in session.pairs)} as {annotator!r}; labels → {session.store.path}")
    serve_app(create_compare_app(session, host), host, port, session.token, banner, log)
    return 0
