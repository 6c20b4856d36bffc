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
import pyarrow.parquet as pq

from annotator.labels import LabelStore

STATIC = Path(__file__).parent / "static"
STATIC_FILES = {"app.js": "text/javascript", "style.css": "text/css"}
LOOPBACK = {"127.0.0.1", "localhost", "::1"}


def reconstructions(workdir: Path, params=None, max_suspects: int | None = None, seed: int = 0) -> list[dict]:
    """Every reconstruction with a camera path: the ukf-threshold rows (newest per
    reconstruction, kept or dropped) and the sfm rows the suspect-reconstruction checks
    dropped before the filter (scored here with the same rules; at most ``max_suspects``
    of them, drawn at random, since each costs a filter run), keyed by sfm row id."""
    from manifests.store import ManifestStore
    from stages.sfm import Sfm
    from stages.ukf_threshold import UkfThreshold, UkfThresholdParams, evaluate_path, load_segment, uniform_path

    def newest(store):
        return sorted(store.read().to_pylist(), key=lambda r: r["finished_at"] or "")

    root = Path(workdir) / "manifests"
    rows = {r["input_id"]: r for r in newest(ManifestStore(root / UkfThreshold.name, UkfThreshold.columns))
            if r["status"] in ("ok", "dropped") and r.get("trajectory_path")}
    params = params or UkfThresholdParams()
    suspects = [r for r in newest(ManifestStore(root / Sfm.name, Sfm.columns))
                if r["status"] == "dropped" and r["row_id"] not in rows and r.get("trajectory_path")]
    if max_suspects is not None and len(suspects) > max_suspects:
        suspects = random.Random(seed).sample(suspects, max_suspects)
    for r in suspects:
        try:
            table, a, b = load_segment(r["trajectory_path"])
            _, centers, quats = uniform_path(table, a, b)
            score = evaluate_path(centers, quats, params)["score"]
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
    from stages.geometry import qvec_to_rotmat

    table = pq.read_table(row["trajectory_path"]).to_pylist()
    frames = []
    for r in table:
        if r["qw"] is None:
            frames.append({"t": r["t"], "c": None})
            continue
        R_c2w = qvec_to_rotmat([r["qw"], r["qx"], r["qy"], r["qz"]]).T
        frames.append({"t": round(r["t"], 4), "c": [round(r["cx"], 5), round(r["cy"], 5), round(r["cz"], 5)],
                       "f": np.round(R_c2w[:, 2], 5).tolist(), "u": np.round(-R_c2w[:, 1], 5).tolist(),
                       "interpolated": bool(r["interpolated"])})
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


def create_app(session: Session):
    from starlette.applications import Starlette
    from starlette.middleware import Middleware
    from starlette.middleware.base import BaseHTTPMiddleware
    from starlette.requests import Request
    from starlette.responses import FileResponse, HTMLResponse, JSONResponse, PlainTextResponse, Response
    from starlette.routing import Route

    class TokenCheck(BaseHTTPMiddleware):
        async def dispatch(self, request: Request, call_next):
            if session.token is None:
                return await call_next(request)
            given = (request.query_params.get("token") or request.headers.get("x-annotator-token")
                     or request.cookies.get("annotator_token"))
            if not given or not secrets.compare_digest(given, session.token):
                return PlainTextResponse("forbidden: this annotator needs its access token", 403)
            response = await call_next(request)
            response.set_cookie("annotator_token", session.token, httponly=True, samesite="strict")
            return response

    async def index(request: Request):
        return HTMLResponse((STATIC / "index.html").read_text())

    async def static(request: Request):
        name = request.path_params["name"]
        if name not in STATIC_FILES:
            return PlainTextResponse("not found", 404)
        return FileResponse(STATIC / name, media_type=STATIC_FILES[name])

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
        body = await request.json()
        rid = body.get("id")
        row = session.by_id.get(rid)
        if row is None:
            return JSONResponse({"error": "no such reconstruction in this queue"}, 404)
        try:
            saved = session.labels.append(rid, body.get("label"), session.annotator,
                                          clip_id=row.get("clip_id"), ukf_score=row.get("ukf_score"))
        except ValueError as exc:
            return JSONResponse({"error": str(exc)}, 400)
        return JSONResponse({"saved": saved, "labeled": session.summary()["labeled"]})

    async def no_icon(request: Request):
        return Response(status_code=204)

    routes = [Route("/", index), Route("/favicon.ico", no_icon), Route("/static/{name}", static), Route("/api/queue", queue),
              Route("/api/item/{rid}", item), Route("/video/{rid}", video),
              Route("/api/label", label, methods=["POST"])]
    return Starlette(routes=routes, middleware=[Middleware(TokenCheck)])


def build_session(workdir: Path, labels_path: Path, annotator: str, sample: int, strata: str,
                  host: str, params=None, seed: int | None = None) -> Session:
    labels = LabelStore(labels_path)
    if seed is None:
        import zlib
        seed = zlib.crc32(annotator.encode())
    rows = reconstructions(workdir, params, max_suspects=4 * sample, seed=seed)
    threshold = params.threshold if params is not None else None
    if not rows:
        raise ValueError(f"{workdir}: no scored reconstructions (run the pipeline through ukf-threshold first)")
    if rows and strata not in rows[0]:
        raise ValueError(f"--strata {strata!r} is not a ukf-threshold column")
    queue = sample_queue(rows, labels.labeled_ids(), sample, strata, seed=seed)
    token = None if host in LOOPBACK else secrets.token_urlsafe(18)
    return Session(Path(workdir), labels, annotator, queue, threshold, token)


def serve(session: Session, host: str, port: int, log=print) -> None:
    import socket

    import uvicorn

    app = create_app(session)
    # bind first, so port 0 gives a real port to print before serving
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.listen(128)  # connections made right after the URL is printed wait in the backlog
    port = sock.getsockname()[1]
    shown = f"[{host}]" if ":" in host else host
    url = f"http://{shown}:{port}/" + (f"?token={session.token}" if session.token else "")
    log(f"annotator: {len(session.queue)} reconstructions to label as {session.annotator!r}; "
        f"labels → {session.labels.path}")
    log(f"open {url}")
    config = uvicorn.Config(app, log_level="warning")
    uvicorn.Server(config).run(sockets=[sock])
