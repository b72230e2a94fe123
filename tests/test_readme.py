"""README.md: its ``python`` blocks run as written and do what the text says they do."""

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.DOTALL)


def run_block(source: str, folder: Path, monkeypatch) -> dict:
    monkeypatch.chdir(folder)  # a block may write files
    namespace: dict = {"__name__": "readme_block"}
    exec(compile(source, str(README), "exec"), namespace)
    return namespace


def test_the_readme_has_the_two_loss_examples():
    blocks = python_blocks()
    assert len(blocks) == 2
    assert "NOPGLoss(" in blocks[0] and "ODQNLoss(" in blocks[1]


def test_nopg_example_raises_its_return_estimate(tmp_path, monkeypatch):
    namespace = run_block(python_blocks()[0], tmp_path, monkeypatch)
    assert (tmp_path / "transitions.npz").is_file()
    assert namespace["data"].shape == (300,)
    estimates = namespace["estimates"]
    assert len(estimates) == 100 and estimates[-1] > estimates[0] + 0.1


def test_odqn_example_collects_learns_and_adapts_eta(tmp_path, monkeypatch):
    namespace = run_block(python_blocks()[1], tmp_path, monkeypatch)
    buffer, loss = namespace["buffer"], namespace["loss"]
    assert len(buffer) == 1200
    assert buffer.sample()["bootstrap_mask"].shape == (32, 9)
    assert float(loss.eta) != pytest.approx(1.0)  # eq. 7.15 moved it
    episode = namespace["episode"]
    assert episode["next", "reward"].sum().item() >= 1  # the greedy policy played an episode
