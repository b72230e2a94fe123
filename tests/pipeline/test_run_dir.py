"""pipeline/run_dir.py: which folders a fresh run may take, and what --resume needs."""

import json
import platform
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import pytest
import torch

from pipeline.config import ConfigError, RecipeConfig, Run, param
from pipeline.run_dir import (
    CHECKPOINT_FILE,
    CONFIG_FILE,
    FINISHED_FILE,
    LOG_FILE,
    METRICS_FILE,
    held_results,
    is_finished,
    mark_finished,
    prepare_run_dir,
)

RECIPE = "tests.toy"


@dataclass(frozen=True)
class ToyConfig(RecipeConfig):
    lr: float = param(1e-3, "Learning rate.")


def run_in(out: Path, *, resume: bool = False, overwrite: bool = False, lr: float = 1e-3) -> Run:
    return Run(config=ToyConfig(lr=lr), preset="default", out=out, resume=resume,
               overwrite=overwrite, progress=False)


def started(out: Path, *, rows: int = 0, checkpoint: bool = False) -> Path:
    """A run folder as a run leaves it after logging ``rows`` rows."""
    prepare_run_dir(run_in(out), RECIPE)
    lines = ["step,loss"] + [f"{10 * (i + 1)},0.5" for i in range(rows)]
    (out / METRICS_FILE).write_text("\n".join(lines) + "\n")
    if checkpoint:
        (out / CHECKPOINT_FILE).write_bytes(b"checkpoint")
    return out


def test_a_fresh_run_creates_the_folder_and_writes_its_config(tmp_path):
    out = prepare_run_dir(run_in(tmp_path / "new", lr=0.5), RECIPE)
    saved = json.loads((out / CONFIG_FILE).read_text())
    assert saved["recipe"] == RECIPE and saved["config"]["lr"] == 0.5


@pytest.mark.parametrize("leftover", ["config only", "metrics header"])
def test_what_a_run_that_never_logged_left_is_replaced_without_asking(tmp_path, leftover):
    out = started(tmp_path / "run")
    if leftover == "config only":
        (out / METRICS_FILE).unlink()
    prepare_run_dir(run_in(out, lr=0.25), RECIPE)
    assert json.loads((out / CONFIG_FILE).read_text())["config"]["lr"] == 0.25
    assert not (out / METRICS_FILE).exists()


def test_the_launchers_log_is_not_a_result(tmp_path):
    # pipeline.sweep opens log.txt in the run folder before the recipe starts
    out = tmp_path / "run"
    out.mkdir()
    (out / LOG_FILE).write_text("")
    assert held_results(out) == []
    prepare_run_dir(run_in(out), RECIPE)
    assert held_results(started(out, rows=1)) == [METRICS_FILE]


def test_a_run_with_logged_rows_but_no_checkpoint_needs_overwrite(tmp_path):
    out = started(tmp_path / "run", rows=1)
    with pytest.raises(ConfigError) as info:
        prepare_run_dir(run_in(out), RECIPE)
    message = str(info.value)
    assert f"{out} already holds a run (metrics.csv): pass --overwrite to start over" in message
    assert "--resume" not in message  # nothing to resume from
    assert (out / METRICS_FILE).read_text().count("\n") == 2  # untouched
    prepare_run_dir(run_in(out, overwrite=True), RECIPE)
    assert not (out / METRICS_FILE).exists()


def test_a_run_with_a_checkpoint_suggests_resume(tmp_path):
    out = started(tmp_path / "run", rows=2, checkpoint=True)
    with pytest.raises(ConfigError, match=r"\(checkpoint.pt, metrics.csv\): pass --resume to "
                                          r"continue it, --overwrite to start over"):
        prepare_run_dir(run_in(out), RECIPE)
    assert prepare_run_dir(run_in(out, resume=True), RECIPE) == out
    with pytest.raises(ConfigError, match=r"config differs .*lr: was 0.001, now 0.5"):
        prepare_run_dir(run_in(out, resume=True, lr=0.5), RECIPE)


def test_other_files_in_the_folder_count_as_results(tmp_path):
    out = started(tmp_path / "run")
    (out / "learning_curve.png").write_bytes(b"png")
    with pytest.raises(ConfigError, match=r"holds a run \(learning_curve.png\): pass --overwrite"):
        prepare_run_dir(run_in(out), RECIPE)


def test_resume_without_a_checkpoint_says_what_to_do_instead(tmp_path):
    with pytest.raises(ConfigError, match="has no checkpoint.pt to resume from .nothing was "
                                          "logged there: run without --resume to start"):
        prepare_run_dir(run_in(tmp_path / "empty", resume=True), RECIPE)
    out = started(tmp_path / "run", rows=1)
    with pytest.raises(ConfigError, match=r"has no checkpoint.pt to resume from \(it holds "
                                          r"metrics.csv: pass --overwrite to start over"):
        prepare_run_dir(run_in(out, resume=True), RECIPE)


def test_config_records_the_thread_count_versions_and_processor_of_the_run(tmp_path):
    threads = torch.get_num_threads()
    torch.set_num_threads(threads + 1)
    try:
        prepare_run_dir(run_in(tmp_path), RECIPE)
    finally:
        torch.set_num_threads(threads)
    machine = json.loads((tmp_path / CONFIG_FILE).read_text())["machine"]
    assert machine["torch_threads"] == threads + 1
    assert machine["python"] == platform.python_version()
    assert machine["torch"] == torch.__version__
    assert machine["torchrl"] == metadata.version("torchrl")
    assert machine["tensordict"] == metadata.version("tensordict")
    assert isinstance(machine["processor"], str) and machine["processor"]


def test_resume_accepts_a_run_started_on_another_machine(tmp_path):
    started(tmp_path, rows=1, checkpoint=True)
    config_path = tmp_path / CONFIG_FILE
    saved = json.loads(config_path.read_text())
    saved["machine"] = {**saved["machine"], "torch_threads": 64, "processor": "elsewhere"}
    config_path.write_text(json.dumps(saved))
    assert prepare_run_dir(run_in(tmp_path, resume=True), RECIPE) == tmp_path
    assert json.loads(config_path.read_text())["machine"]["processor"] == "elsewhere"


def test_the_finished_mark_is_written_whole_and_removed_when_the_run_goes_again(tmp_path):
    out = started(tmp_path / "run", rows=2, checkpoint=True)
    assert not is_finished(out)
    path = mark_finished(out)
    assert path == out / FINISHED_FILE and is_finished(out)
    assert "finished_utc" in json.loads(path.read_text())
    assert sorted(entry.name for entry in out.iterdir()) == [CHECKPOINT_FILE, CONFIG_FILE,
                                                            FINISHED_FILE, METRICS_FILE]
    assert prepare_run_dir(run_in(out, resume=True), RECIPE) == out
    assert not is_finished(out)  # a resumed run has not finished until it ends again
    mark_finished(out)
    prepare_run_dir(run_in(out, overwrite=True), RECIPE)
    assert not is_finished(out)
