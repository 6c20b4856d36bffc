"""Config and params validation, execution-only params, source expansion."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from pipeline.config import (
    RunConfig,
    apply_overrides,
    bounded,
    build_params,
    execution_only,
    field_docs,
    key_params,
    load_config,
    params_help,
    validate_config,
)
from pipeline.sources import expand_sources


def stage_params() -> dict[str, type]:
    """The real stages' params classes by stage name (stage modules may move)."""
    from stages import default_stages
    return {s.name: s.Params for s in default_stages()}


def stage_names() -> list[str]:
    from stages import default_stages
    return [s.name for s in default_stages()]


@dataclass
class SplitParams:
    threshold: float = bounded(27.0, gt=0)
    """Cut threshold."""
    max_clip_s: float = bounded(10.0, gt=0)
    """Longest clip."""
    ratio: float = bounded(0.5, ge=0, le=1)
    """A fraction."""
    noise: float = 0.1
    """A float without bounds: still finite."""
    langs: list[str] = field(default_factory=lambda: ["en"])
    """A list."""
    threads: int = execution_only(1, ge=1)
    """Worker threads."""
    timeout_s: float = execution_only(60.0, gt=0)
    """Wall-time limit."""


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def set_params(stage: str, field_name: str, text: str, params_cls: type):
    config = RunConfig()
    apply_overrides(config, [f"{stage}.{field_name}={text}"])
    return build_params(params_cls, config.stages[stage], stage, origin=config.param_origins(stage))


# -- stage params: types ----------------------------------------------------------------
@pytest.mark.parametrize("text, message", [
    ("NaN", "Input should be a finite number (got nan"),
    ("Infinity", "Input should be a finite number (got inf"),
    ("-Infinity", "Input should be a finite number (got -inf"),
    ("true", "Input should be a valid number (got True"),
])
def test_set_nan_infinity_true_for_float_threshold_is_an_error(text, message):
    params = stage_params()["ukf-threshold"]
    with pytest.raises(ValueError) as info:
        set_params("ukf-threshold", "threshold", text, params)
    assert str(info.value).startswith("--set: [stages.ukf-threshold] threshold: ")
    assert message in str(info.value)


def test_string_for_float_threshold_is_an_error():
    params = stage_params()["shot-split"]
    with pytest.raises(ValueError, match=r"\[stages.shot-split\] threshold: Input should be a valid "
                                         r"number \(got 'high'; expected float"):
        set_params("shot-split", "threshold", "high", params)


def test_int_is_a_float_and_the_result_is_the_stage_dataclass():
    params_cls = stage_params()["shot-split"]
    params = set_params("shot-split", "threshold", "30", params_cls)
    assert type(params) is params_cls
    assert params.threshold == 30.0 and isinstance(params.threshold, float)
    assert build_params(params_cls, {}, "shot-split") == params_cls()


def test_unknown_params_are_still_errors():
    params = stage_params()["shot-split"]
    with pytest.raises(ValueError, match=r"unknown params \['nope'\]"):
        build_params(params, {"nope": 1}, "shot-split")


def test_message_names_the_config_file_and_field(tmp_path):
    path = write(tmp_path / "run.toml", "[stages.ukf-threshold]\nthreshold = nan\n")
    config = load_config(path)
    params = stage_params()["ukf-threshold"]
    with pytest.raises(ValueError) as info:
        build_params(params, config.stages["ukf-threshold"], "ukf-threshold",
                     origin=config.param_origins("ukf-threshold"))
    assert str(info.value).startswith(
        f"{path}: [stages.ukf-threshold] threshold: Input should be a finite number (got nan")


def test_each_value_names_its_own_origin(tmp_path):
    path = write(tmp_path / "run.toml", "[stages.demo]\nthreshold = 2.0\nratio = 2\n")
    config = load_config(path)
    apply_overrides(config, ["demo.threads=0"])
    with pytest.raises(ValueError) as info:
        build_params(SplitParams, config.stages["demo"], "demo", origin=config.param_origins("demo"))
    text = str(info.value)
    assert f"{path}: [stages.demo] ratio: Input should be less than or equal to 1 (got 2;" in text
    assert "--set: [stages.demo] threads: Input should be greater than or equal to 1 (got 0;" in text
    assert "threshold" not in text


# -- stage params: bounds from field metadata ---------------------------------------------
@pytest.mark.parametrize("overrides, message", [
    ({"max_clip_s": 0}, "max_clip_s: Input should be greater than 0 (got 0; expected float > 0)"),
    ({"threshold": -1.5}, "threshold: Input should be greater than 0"),
    ({"ratio": 1.5}, "ratio: Input should be less than or equal to 1"),
    ({"threads": 0}, "threads: Input should be greater than or equal to 1"),
    ({"timeout_s": 0.0}, "timeout_s: Input should be greater than 0"),
    ({"noise": float("inf")}, "noise: Input should be a finite number"),
    ({"threads": 2.0}, "threads: Input should be a valid integer"),
    ({"langs": "en"}, "langs: Input should be a valid list"),
    ({"langs": ["en", 3]}, "langs.1: Input should be a valid string"),
])
def test_bounds_and_types_from_field_metadata(overrides, message):
    with pytest.raises(ValueError, match="run.toml: \\[stages.demo\\] ") as info:
        build_params(SplitParams, overrides, "demo", origin="run.toml")
    assert message in str(info.value)


def test_values_within_bounds_pass():
    params = build_params(SplitParams, {"max_clip_s": 5, "ratio": 0, "threads": 4}, "demo")
    assert params == SplitParams(max_clip_s=5.0, ratio=0.0, threads=4)


def test_field_docs_still_found_when_the_default_is_a_call():
    docs = field_docs(SplitParams)
    assert docs["threshold"] == "Cut threshold."
    assert docs["threads"] == "Worker threads."
    assert docs["langs"] == "A list."


# -- execution-only params ----------------------------------------------------------------
def test_execution_only_fields_are_not_in_key_params():
    base = key_params(SplitParams())
    assert "threads" not in base and "timeout_s" not in base
    assert set(base) == {f.name for f in dataclasses.fields(SplitParams)} - {"threads", "timeout_s"}
    assert key_params(SplitParams(threads=8, timeout_s=5.0)) == base
    assert key_params(SplitParams(threshold=30.0)) != base


def test_params_help_marks_execution_only_fields_and_bounds():
    lines = {line.split(" ", 1)[0]: line for line in params_help(SplitParams)}
    assert lines["threads"] == ("threads = 1  Worker threads. [must be >= 1] "
                                "[execution only: not in the cache key]")
    assert lines["threshold"] == "threshold = 27.0  Cut threshold. [must be > 0]"
    assert "execution only" not in lines["noise"] and "[must" not in lines["noise"]


def test_execution_only_rejects_unknown_bounds():
    with pytest.raises(TypeError):
        execution_only(1, gte=1)


# -- stage names ------------------------------------------------------------------------
def test_unknown_stage_in_config_file_is_an_error(tmp_path):
    path = write(tmp_path / "run.toml", "[stages.shot-splitt]\nthreshold = 30.0\n")
    config = load_config(path)
    with pytest.raises(ValueError) as info:
        validate_config(config, stage_names(), str(path))
    text = str(info.value)
    assert text.startswith(f"{path}: unknown stage [stages.shot-splitt] (did you mean 'shot-split'?)")
    assert "known stages: " in text and "ukf-threshold" in text


def test_unknown_stage_in_set_is_an_error():
    config = RunConfig()
    apply_overrides(config, ["shot-splitt.x=1"])
    with pytest.raises(ValueError, match=r"^--set: unknown stage \[stages.shot-splitt\]"):
        validate_config(config, stage_names())


def test_known_stages_pass_and_stage_objects_check_params():
    from stages import default_stages

    config = RunConfig()
    apply_overrides(config, ["shot-split.threshold=30"])
    validate_config(config, stage_names())
    apply_overrides(config, ["shot-split.threshold=true"])
    validate_config(config, stage_names())  # names only: params are build_params' job
    with pytest.raises(ValueError, match=r"^--set: \[stages.shot-split\] threshold"):
        validate_config(config, default_stages())


# -- run-level keys -----------------------------------------------------------------------
def test_sources_as_a_string_is_an_error(tmp_path):
    path = write(tmp_path / "run.toml", 'sources = "x.mp4"\n')
    with pytest.raises(ValueError, match=r'sources must be a list of strings.*sources = \["x.mp4"\]') as info:
        load_config(path)
    assert str(info.value).startswith(f"{path}: ")
    with pytest.raises(ValueError, match=r'sources = \["x.mp4"\]'):
        expand_sources("x.mp4")


@pytest.mark.parametrize("text, message", [
    ("workers = 0", "workers: Input should be greater than or equal to 1 (got 0"),
    ('executor = "spark"', "executor: Input should be 'local' or 'dask' (got 'spark'"),
    ("part_items = 0", "part_items: Input should be greater than or equal to 1"),
    ('workers = "2"', "workers: Input should be a valid integer"),
    ("sources = [1]", "sources.0: Input should be a valid string"),
    ("stages = {shot-split = 3}", "stages.shot-split: Input should be a valid dictionary"),
])
def test_run_level_keys_are_checked(tmp_path, text, message):
    path = write(tmp_path / "run.toml", text + "\n")
    with pytest.raises(ValueError) as info:
        load_config(path)
    assert str(info.value).startswith(f"{path}: {message}")


def test_run_level_keys_set_after_loading_are_checked_by_validate_config():
    config = RunConfig(workers=0)
    with pytest.raises(ValueError, match="^config: workers"):
        validate_config(config)
    validate_config(RunConfig(), stage_names())


def test_valid_config_loads(tmp_path):
    path = write(tmp_path / "run.toml", 'workers = 4\nsources = ["ytsearch5:drone"]\n'
                                        "[stages.shot-split]\nthreshold = 30\n")
    config = load_config(path)
    assert config.workers == 4 and config.stages == {"shot-split": {"threshold": 30}}
    assert config.param_origins("shot-split") == {"threshold": str(path)}
    validate_config(config, stage_names(), str(path))


# -- sources ----------------------------------------------------------------------------
@pytest.mark.parametrize("source", ["videos/clip", "./clip", "clip.mp4", "videos/clip.MOV",
                                    "~/no-such-dronemotion-dir/clip.mp4", "list.txt"])
def test_missing_local_path_is_no_such_file(tmp_path, monkeypatch, source):
    """Kept as a local path (not a YouTube search); the scrape stage makes it a failed row,
    so one missing file neither stops a batch nor downloads something else."""
    from pipeline.stage import Context
    from stages.scrape import Scrape, ScrapeParams

    monkeypatch.chdir(tmp_path)
    assert expand_sources([source]) == [source]
    result = Scrape().process({"source": source}, ScrapeParams(), Context(tmp_path))
    assert result.error_class == "FileNotFoundError"
    assert result.error_message == f"{source}: no such file or folder"


def test_text_searches_and_urls_stay_sources(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    kept = ["clip", "cinematic drone footage", "ytsearch5:foo", "https://youtu.be/abc.mp4",
            "http://example.com/v/x"]
    assert expand_sources(kept) == kept


def test_folder_and_list_file_sources(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "videos").mkdir()
    for name in ("b.mp4", "a.MKV", "notes.md"):
        (tmp_path / "videos" / name).write_bytes(b"x")
    write(tmp_path / "urls.txt", "# my list\nhttps://example.com/v  # a comment\nvideos\n\n"
                                 "drone sunset\n")
    messages = []
    assert expand_sources(["urls.txt", "videos/b.mp4"], warn=messages.append) == [
        "https://example.com/v", "videos/a.MKV", "videos/b.mp4", "drone sunset"]
    assert messages == []
    write(tmp_path / "bad.txt", "videos/b.mp4\nvideos/missing.mp4\n")
    assert expand_sources(["bad.txt"]) == ["videos/b.mp4", "videos/missing.mp4"]  # a failed row later


def test_empty_source_folder_warns(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "readme.md").write_text("no videos here")
    messages = []
    assert expand_sources([str(empty)], warn=messages.append) == []
    assert len(messages) == 1 and messages[0].startswith(f"{empty}: folder has no video files")


def test_empty_source_folder_warns_on_stderr_by_default(tmp_path, capsys):
    assert expand_sources([str(tmp_path)]) == []
    assert "warning: " in capsys.readouterr().err
