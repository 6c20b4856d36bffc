"""The annotator's web server (Starlette + uvicorn).

Serves one page (``static/``), a queue of reconstructions sampled across the UKF-score
range, each reconstruction's camera path as JSON, its source video (HTTP Range, so the
page can seek), and takes labels. What it serves is closed: static files from a fixed
list, videos only as ``/video/<reconstruction id>`` of a reconstruction in the queue —
no request names a path. Bound anywhere but loopback, every request needs the random
token printed with the URL.
"""
from __future__ import annotations

import math
import random
import secrets
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from annotator.labels import LabelStore

STATIC = Path(__file__).parent / "static"
STATIC_FILES = {"app.js": "text/javascript", "style.css": "text/css"}
LOOPBACK = {"127.0.0.1", "localhost", "::1"}


def reconstructions(workdir: Path, score_params=None, rule_params=None,
                    max_suspects: int | None = None, seed: int = 0) -> list[dict]:
    """Every reconstruction with a camera path, keyed by sfm row id: the scored ones
    (ukf-score rows, newest per reconstruction, with the ukf-threshold verdict) and the
    sfm rows the suspect-reconstruction checks dropped before the filter (scored here with
    the same rules; at most ``max_suspects`` of them, drawn at random, since each costs a
    filter run)."""
    from manifests.store import read
    from poses import FPS
    from poses.io import read_trajectory_table
    from poses.path import grid_segment
    from quality.rules import evaluate_path

    def newest(stage):
        return sorted(read(workdir, stage).to_pylist(), key=lambda r: r["finished_at"] or "")

    sfm = {r["row_id"]: r for r in newest("sfm") if r.get("trajectory_path")}
    verdicts = {r["input_id"]: r for r in newest("ukf-threshold")}
    rows = {}
    for r in newest("ukf-score"):
        base = sfm.get(r["input_id"])
        if r["status"] != "ok" or base is None:
            continue
        verdict = verdicts.get(r["row_id"], {})
        rows[r["input_id"]] = {**base, **{k: v for k, v in r.items() if v is not None},
                               "input_id": r["input_id"], "status": verdict.get("status", "ok"),
                               "reason": verdict.get("reason")}
    suspects = [r for r in sfm.values() if r["status"] == "dropped" and r["row_id"] not in rows]
    if max_suspects is not None and len(suspects) > max_suspects:
        suspects = random.Random(seed).sample(suspects, max_suspects)
    for r in suspects:
        try:
            _, _, centers, quats, _ = grid_segment(read_trajectory_table(r["trajectory_path"]), FPS)
            score = evaluate_path(centers, quats, score_params, rule_params)["score"]
        except (OSError, ValueError):
            continue
        rows[r["row_id"]] = {**r, "input_id": r["row_id"], "ukf_score": score}
    return list(rows.values())


def sample_queue(rows: list[dict], labeled: set[str], n: int, strata: str = "ukf_score",
                 bins: int = 8, seed: int = 0) -> list[dict]:
    """Up to n unlabeled rows, drawn round-robin from ``bins`` quantile bins of ``strata``
    (log scale for the score) so both sides of any threshold are covered."""
    rng = random.Random(seed)
    pool = [r for r in rows if r["input_id"] not in labeled and r.get(strata) is not None]
    if not pool:
        return []
    pool.sort(key=lambda r: r[strata])
    values = np.log([max(r[strata], 1e-9) for r in pool]) if strata == "ukf_score" else \
        np.array([r[strata] for r in pool], float)
    edges = np.quantile(values, np.linspace(0, 1, bins + 1)[1:-1]) if len(pool) > bins else []
    groups: dict[int, list[dict]] = {}
    for row, value in zip(pool, values):
        groups.setdefault(int(np.searchsorted(edges, value, side="right")), []).append(row)
    for group in groups.values():
        rng.shuffle(group)
    queue = []
    while len(queue) < n and any(groups.values()):
        for key in sorted(groups):
            if groups[key] and len(queue) < n:
                queue.append(groups[key].pop())
    return queue


def camera_path(row: dict) -> dict:
    """Camera centres, forward and up axes per 15-fps frame (null where unregistered)."""
    from poses.io import read_trajectory_table
    from poses.quaternion import to_matrix

    table = read_trajectory_table(row["trajectory_path"])
    frames = []
    for k, t in enumerate(table["t"]):
        if not table["has_pose"][k]:
            frames.append({"t": float(t), "c": None})
            continue
        R_c2w = to_matrix(table["quats"][k])
        frames.append({"t": round(float(t), 4), "c": np.round(table["centers"][k], 5).tolist(),
                       "f": np.round(R_c2w[:, 2], 5).tolist(), "u": np.round(-R_c2w[:, 1], 5).tolist(),
                       "interpolated": bool(table["interpolated"][k])})
    return {"frames": frames}


def _clean(value):
    return None if isinstance(value, float) and not math.isfinite(value) else value


SHOWN = ("clip_id", "video_id", "title", "start_s", "end_s", "ukf_score", "status", "reason",
         "registered", "reconstructed", "registered_fraction", "reproj_error", "focal_px",
         "max_speed_ratio", "segment_frames", "preset", "mapper", "ukf_rotation_deviation_deg")


@dataclass
class Session:
    workdir: Path
    labels: LabelStore
    annotator: str
    queue: list[dict]
    threshold: float | None = None
    token: str | None = None
    by_id: dict[str, dict] = field(default_factory=dict)

    def __post_init__(self):
        self.by_id = {r["input_id"]: r for r in self.queue}

    def summary(self) -> dict:
        table = self.labels.read()
        mine = {}
        for r in table.to_pylist():
            if r["reconstruction_id"] in self.by_id:
                mine[r["reconstruction_id"]] = r["label"]
        items = [{"id": rid, "label": mine.get(rid), **{k: _clean(row.get(k)) for k in SHOWN}}
                 for rid, row in self.by_id.items()]
        return {"annotator": self.annotator, "threshold": self.threshold, "items": items,
                "labeled": sum(1 for i in items if i["label"]), "total": len(items),
                "labels_file": str(self.labels.path)}


def page_handlers(page: str, static_files: dict[str, str], csrf_token: str):
    """The two routes every annotator page has: the page (``static/<page>``) with this
    server's CSRF token written in, and its static files (only those named, with their
    media types)."""
    from starlette.responses import FileResponse, HTMLResponse, PlainTextResponse

    from annotator import security

    async def index(request):
        # no-store: a cached page would carry a past session's token
        html = (STATIC / page).read_text().replace(security.CSRF_PLACEHOLDER, csrf_token)
        return HTMLResponse(html, headers={"cache-control": "no-store"})

    async def static(request):
        name = request.path_params["name"]
        if name not in static_files:
            return PlainTextResponse("not found", 404)
        return FileResponse(STATIC / name, media_type=static_files[name])

    return index, static


def create_app(session: Session, host: str = "127.0.0.1"):
    """The Starlette app for one session, bound (or to be bound) at ``host``.

    Loopback is not a security boundary against the browser itself (DNS rebinding,
    cross-site POSTs), so ``annotator.security`` wraps every route: the ``Host`` must be
    one the server is bound under, each POST must be same-origin JSON carrying this
    app's CSRF token (embedded in the page, so only the page can send it), bodies are
    capped at 1 MB, and every answer forbids framing and foreign scripts. Beyond loopback
    the printed access token (``session.token``) is needed as well. The CSRF token is in
    ``app.state.csrf_token``.
    """
    from starlette.applications import Starlette
    from starlette.requests import Request
    from starlette.responses import FileResponse, JSONResponse, PlainTextResponse, Response
    from starlette.routing import Route

    from annotator import security

    csrf_token = security.new_token()
    index, static = page_handlers("index.html", STATIC_FILES, csrf_token)

    async def queue(request: Request):
        return JSONResponse(session.summary())

    async def item(request: Request):
        row = session.by_id.get(request.path_params["rid"])
        if row is None:
            return JSONResponse({"error": "no such reconstruction in this queue"}, 404)
        return JSONResponse({"id": row["input_id"], **{k: _clean(row.get(k)) for k in SHOWN},
                             "path": camera_path(row)})

    async def video(request: Request):
        row = session.by_id.get(request.path_params["rid"])
        if row is None or not row.get("video_path") or not Path(row["video_path"]).is_file():
            return PlainTextResponse("not found", 404)
        return FileResponse(row["video_path"], media_type="video/mp4")

    async def label(request: Request):
        body = security.parse_json_object(await request.body(), ("id", "label"))
        if isinstance(body, str):  # malformed: 400, never a 500 from deep in the store
            return JSONResponse({"error": body}, 400)
        rid = body["id"]
        row = session.by_id.get(rid)
        if row is None:
            return JSONResponse({"error": "no such reconstruction in this queue"}, 404)
        try:
            saved = session.labels.append(rid, body["label"], session.annotator,
                                          clip_id=row.get("clip_id"), ukf_score=row.get("ukf_score"))
        except ValueError as exc:
            return JSONResponse({"error": str(exc)}, 400)
        return JSONResponse({"saved": saved, "labeled": session.summary()["labeled"]})

    async def no_icon(request: Request):
        return Response(status_code=204)

    routes = [Route("/", index), Route("/favicon.ico", no_icon), Route("/static/{name}", static), Route("/api/queue", queue),
              Route("/api/item/{rid}", item), Route("/video/{rid}", video),
              Route("/api/label", label, methods=["POST"])]
    app = Starlette(routes=routes, middleware=security.middleware(host, session.token, csrf_token))
    app.state.csrf_token = csrf_token
    return app


def build_session(workdir: Path, labels_path: Path, annotator: str, sample: int, strata: str,
                  host: str, score_params=None, rule_params=None, seed: int | None = None) -> Session:
    labels = LabelStore(labels_path)
    if seed is None:
        import zlib
        seed = zlib.crc32(annotator.encode())
    rows = reconstructions(workdir, score_params, rule_params, max_suspects=4 * sample, seed=seed)
    threshold = rule_params.threshold if rule_params is not None else None
    if not rows:
        raise ValueError(f"{workdir}: no scored reconstructions (run the pipeline through ukf-threshold first)")
    if rows and strata not in rows[0]:
        raise ValueError(f"--strata {strata!r} is not a column of the scored reconstructions")
    queue = sample_queue(rows, labels.labeled_ids(), sample, strata, seed=seed)
    token = None if host in LOOPBACK else secrets.token_urlsafe(18)
    return Session(Path(workdir), labels, annotator, queue, threshold, token)


def serve(session: Session, host: str, port: int, log=print) -> None:
    banner = (f"annotator: {len(session.queue)} reconstructions to label as {session.annotator!r}; "
              f"labels → {session.labels.path}")
    # the Host check follows the bound address
    serve_app(create_app(session, host), host, port, session.token, banner, log)


def serve_app(app, host: str, port: int, token: str | None, banner: str, log=print) -> None:
    """Bind ``host:port`` (0: any free port), print ``banner`` and the URL to open, and
    serve ``app`` until interrupted. Shared by the labeling page and the preference study
    (``annotator.compare``)."""
    import socket

    import uvicorn

    # bind first, so port 0 gives a real port to print before serving
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.listen(128)  # connections made right after the URL is printed wait in the backlog
    port = sock.getsockname()[1]
    shown = f"[{host}]" if ":" in host else host
    url = f"http://{shown}:{port}/" + (f"?token={token}" if token else "")
    log(banner)
    log(f"open {url}")
    # no proxy sits in front of the annotator: X-Forwarded-* from loopback is not to be trusted
    config = uvicorn.Config(app, log_level="warning", proxy_headers=False)
    uvicorn.Server(config).run(sockets=[sock])
