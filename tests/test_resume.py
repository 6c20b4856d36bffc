"""Kill -9 of real runs, resume, and compare with an uninterrupted run: in the middle of
shot-split (one worker, exact counts), and of a 2-worker run at seeded random moments in
every stage (nothing of the killed run survives it; the result equals a clean run row by
row and file by file)."""
import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from manifests.schema import VOLATILE_COLUMNS
from manifests.store import read
from pipeline.config import RunConfig
from pipeline.runner import Pipeline
from stages import default_stages

ROOT = Path(__file__).resolve().parents[1]


def cli(*args, workdir, config):
    # up to caption-filter: the resume mechanics under test are the same for every stage,
    # and SfM on five 24-second clips would take minutes (test_sfm covers that stage)
    return [sys.executable, "-m", "app.cli", *args, "--until", "caption-filter",
            "--workdir", str(workdir), "--config", str(config)]


def write_config(path: Path, sources, part_items=1):
    path.write_text(f"sources = {json.dumps(sources)}\nworkers = 1\npart_items = {part_items}\n")
    return path


def manifest(workdir, sources, stage):
    pipe = Pipeline(default_stages(), RunConfig(workdir=str(workdir), sources=sources))
    rows = pipe.current_view(stage).to_pylist()
    return sorted(({k: v for k, v in r.items() if k not in VOLATILE_COLUMNS} for r in rows),
                  key=lambda r: r["row_id"]), pipe


def test_kill_9_during_shot_split_then_resume_matches_an_uninterrupted_run(tmp_path, local_videos):
    sources = local_videos(5)
    config = write_config(tmp_path / "cfg.toml", sources)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    reference = tmp_path / "reference"
    subprocess.run(cli("run", "--no-progress", workdir=reference, config=config), check=True,
                   env=env, cwd=ROOT, capture_output=True)

    killed = tmp_path / "killed"
    proc = subprocess.Popen(cli("run", "--no-progress", workdir=killed, config=config), env=env,
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    parts = killed / "manifests" / "shot-split"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if parts.exists() and len(list(parts.glob("*.commit"))) >= 2:
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before it could be killed"
    time.sleep(0.3)  # land somewhere inside the next item
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = len(list(parts.glob("*.commit")))
    assert 2 <= done_before < 5, "kill did not land in the middle of shot-split"
    assert (killed / "run.lock").exists()  # the dead run's lock is left behind

    resumed = subprocess.run(cli("run", "--no-progress", workdir=killed, config=config), env=env,
                             cwd=ROOT, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert "stale lock" in resumed.stdout
    assert f"shot-split       items: {5 - done_before} run, {done_before} cached" in resumed.stdout

    for stage in ("scrape", "shot-split", "caption-filter"):
        got, pipe = manifest(killed, sources, stage)
        want, _ = manifest(reference, sources, stage)
        assert got == want, stage
        assert len({r["row_id"] for r in got}) == len(got)  # no duplicated rows
    # each shot-split item was committed exactly once: nothing finished was recomputed
    committed = [p.with_name(p.name.removeprefix("_")).with_suffix(".parquet") for p in parts.glob("*.commit")]
    keys = [k for p in committed for k in set(pq.read_table(p, columns=["item_key"])["item_key"].to_pylist())]
    assert len(keys) == len(set(keys)) == 5

    again = subprocess.run(cli("run", "--no-progress", workdir=killed, config=config), env=env,
                           cwd=ROOT, capture_output=True, text=True, check=True)
    for line in again.stdout.splitlines():
        if "items:" in line:
            assert " 0 run," in line, line


def test_changing_a_shot_split_param_reruns_it_and_only_new_clips_downstream(tmp_path, local_videos):
    sources = local_videos(1)
    config = write_config(tmp_path / "cfg.toml", sources, part_items=50)
    workdir = tmp_path / "w"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    subprocess.run(cli("run", "--no-progress", workdir=workdir, config=config), env=env, cwd=ROOT,
                   check=True, capture_output=True)
    before, _ = manifest(workdir, sources, "caption-filter")
    out = subprocess.run(cli("run", "--no-progress", "--set", "shot-split.max_clip_s=5", workdir=workdir,
                             config=config), env=env, cwd=ROOT, check=True, capture_output=True,
                         text=True).stdout
    lines = {ln.split()[0]: ln for ln in out.splitlines() if "items:" in ln}
    assert "items: 0 run, 1 cached" in lines["scrape"]
    assert "items: 1 run, 0 cached" in lines["shot-split"]
    pipe = Pipeline(default_stages(), RunConfig(workdir=str(workdir), sources=sources,
                                                stages={"shot-split": {"max_clip_s": 5}}))
    clips = pipe.current_view("shot-split").to_pylist()
    assert all(c["duration_s"] <= 5 for c in clips if c["status"] == "ok")
    unchanged = {(c["start_s"], c["end_s"]) for c in clips} & {(c["start_s"], c["end_s"]) for c in before}
    ran_downstream = int(lines["caption-filter"].split("items: ")[1].split()[0])
    assert ran_downstream == len([c for c in clips if c["status"] == "ok"]) - len(unchanged)
    assert unchanged, "the first shot (1 s) is the same clip under both params"


STAGES = [s.name for s in default_stages()]
FILE_COLUMNS = ("trajectory_path", "tum_path", "segment_path", "frames_path", "normalized_tum_path")
KILLS = 10

def survivors(marker: str) -> list[str]:
    """Processes whose environment carries the run's marker (workers and COLMAP children
    inherit it), zombies excluded."""
    found = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            if marker.encode() not in (proc / "environ").read_bytes():
                continue
            state = (proc / "stat").read_text().split(")")[-1].split()[0]
        except OSError:
            continue
        if state != "Z":
            cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ")[:120]
            found.append(f"{proc.name}: {cmdline!r}")
    return found


def assert_gone(marker: str, what: str, within_s: float = 5.0) -> None:
    """Workers notice the run is gone within 0.2 s; the resource tracker loky starts exits
    when its last holder has: give them a few seconds, then nothing may be left."""
    deadline = time.monotonic() + within_s
    while survivors(marker) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not survivors(marker), f"{what} left: {survivors(marker)}"


def start(workdir: Path, config: Path, marker: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "DRONEMOTION_TEST_RUN": marker}
    return subprocess.Popen([sys.executable, "-m", "app.cli", "run", "--no-progress", "--workdir",
                             str(workdir), "--config", str(config)], env=env, cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def busy_stage(workdir: Path) -> str | None:
    """The stage that wrote last (a part, a staged or scratch file): where a kill landed."""
    latest, stage = 0.0, None
    for name in STAGES:
        for folder in (workdir / "manifests" / name, workdir / "media" / name / ".staging",
                       workdir / "scratch" / name):
            if folder.exists():
                for path in [folder, *folder.iterdir()]:
                    try:
                        mtime = path.stat().st_mtime
                    except OSError:
                        continue
                    if mtime > latest:
                        latest, stage = mtime, name
    return stage


def snapshot(workdir: Path, sources: list[str]) -> dict:
    """Every current row (paths relative to the workdir), the content hash of every file
    a row points at, and the dataset export."""
    pipe = Pipeline(default_stages(), RunConfig(workdir=str(workdir), sources=sources,
                                                stages={"sfm": {"threads": 1}}))
    out = {}
    for name in STAGES:
        rows = []
        for row in pipe.current_view(name).to_pylist():
            row = {k: v for k, v in row.items() if k not in VOLATILE_COLUMNS and k != "timings"}
            for column in FILE_COLUMNS:
                if row.get(column):
                    path = Path(row[column])
                    assert path.is_file(), f"{name} row points at a missing file {path}"
                    row[column] = (str(path.relative_to(pipe.workdir)),
                                   hashlib.sha256(path.read_bytes()).hexdigest())
            if row.get("model_dir"):
                row["model_dir"] = str(Path(row["model_dir"]).relative_to(pipe.workdir))
            rows.append(row)
        out[name] = sorted(rows, key=lambda r: r["row_id"])
        # every item's rows were committed exactly once
        table = read(workdir, name)
        assert len(table["row_id"].to_pylist()) == len(set(table["row_id"].to_pylist())), name
    dataset = workdir / "dataset"
    out["export"] = {
        "trajectories": pq.read_table(dataset / "trajectories.parquet").to_pylist(),
        "frames": pq.read_table(dataset / "frames").to_pylist(),
        "stats": json.loads((dataset / "stats.json").read_text()),
        "images": sorted(str(p.relative_to(dataset)) for p in (dataset / "images").rglob("*.jpg")),
    }
    return out


@pytest.mark.slow
def test_kill_9_anywhere_leaves_no_process_and_resumes_to_the_clean_result(tmp_path, flight):
    video, _ = flight
    sources = []
    for name in ("north", "south"):
        copy = tmp_path / "videos" / f"{name}.mp4"
        copy.parent.mkdir(exist_ok=True)
        shutil.copy(video, copy)
        sources.append(str(copy))
    config = tmp_path / "run.toml"
    config.write_text(f"sources = {json.dumps(sources)}\nworkers = 2\npart_items = 1\n"
                      "[stages.sfm]\nthreads = 1\n")

    started = time.monotonic()
    clean = start(tmp_path / "clean", config, marker := uuid.uuid4().hex)
    assert clean.wait(timeout=600) == 0, clean.stderr.read().decode()[-2000:]
    full_s = time.monotonic() - started
    assert_gone(marker, "the clean run")

    # one kill per stage in pipeline order (the resumed run carries on from there), then a
    # second round at random stages: the moment within the stage is random
    rng = random.Random(20261213)
    targets = STAGES + [rng.choice(STAGES) for _ in range(KILLS - len(STAGES))]
    workdir = tmp_path / "killed"
    landed, tries = [], 0
    while len(landed) < KILLS and tries < 3 * KILLS:
        tries += 1
        target = targets[len(landed)]
        marker = uuid.uuid4().hex
        proc = start(workdir, config, marker)
        stage = None
        while proc.poll() is None:
            stage = busy_stage(workdir)
            if stage is not None and STAGES.index(stage) >= STAGES.index(target):
                break
            time.sleep(0.005)
        # inside the stage: up to a second for the slow ones, a few ms for the quick ones
        time.sleep(rng.uniform(0, 1.0 if target in ("sfm", "normalize", "ukf-score") else 0.02))
        if proc.poll() is not None:  # finished first: start over, so the target comes again
            assert proc.returncode == 0, proc.stderr.read().decode()[-2000:]
            shutil.rmtree(workdir)
            continue
        stage = busy_stage(workdir)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        landed.append((target, stage))
        assert_gone(marker, f"kill {len(landed)} in {stage}")
    print(f"clean run {full_s:.1f} s; kills (target, landed in): {landed}")
    assert len(landed) == KILLS and len({s for _, s in landed}) >= 4, landed

    resumed = start(workdir, config, marker := uuid.uuid4().hex)
    assert resumed.wait(timeout=600) == 0, resumed.stderr.read().decode()[-2000:]
    assert_gone(marker, "the resumed run")
    got, want = snapshot(workdir, sources), snapshot(tmp_path / "clean", sources)
    for name in [*STAGES, "export"]:
        assert got[name] == want[name], name
    assert not list((workdir / "scratch").rglob("*.jpg")), "scratch frames of killed items left"
