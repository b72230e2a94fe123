"""recipes/odqn_heads.py: the head statistics, and the inspection of a run rebuilt from its
folder (recipes/_ensemble_dqn.py's restore_run)."""

import json

import pandas as pd
import pytest
import torch

from pipeline.config import ConfigError
from recipes import odqn_acrobot, odqn_cartpole_sparse, odqn_heads
from recipes.odqn_heads import optimistic_step_share, steering

SMOKE = ["--preset", "smoke", "--no-progress"]


def test_steering_statistics_of_a_hand_made_ensemble():
    # 2 states, head 0 = Q_E, ordinary heads 1 and 2, 2 actions
    action_value = torch.tensor([
        [[0.0, 3.0], [1.0, 0.0], [0.0, 4.0]],  # Q_E flips head 1 (1 + 0 < 0 + 3), not head 2
        [[1.0, 0.0], [2.0, 0.0], [0.0, 0.5]],  # Q_E flips head 2 (0 + 1 > 0.5 + 0)
    ])  # [N=2, M=3, A=2]
    stats = steering(action_value, exploration_head=True)
    assert stats["buffer/action_gap"] == pytest.approx((1 + 4 + 2 + 0.5) / 4)
    assert stats["buffer/q_mean"] == pytest.approx((1 + 4 + 2 + 0.5) / 8)
    assert stats["buffer/vote_share"] == pytest.approx(0.5)  # heads 1 and 2 disagree twice
    assert stats["buffer/q_e_mean"] == pytest.approx(1.0)  # (0 + 3 + 1 + 0) / 4
    assert stats["buffer/q_e_action_range"] == pytest.approx(2.0)  # (3 + 1) / 2
    assert stats["buffer/actions_changed_by_q_e"] == pytest.approx(0.5)  # 2 of 4 pairs
    # without an exploration head every head is ordinary and nothing is about Q_E
    plain = steering(action_value, exploration_head=False)
    assert plain["buffer/action_gap"] == pytest.approx((3 + 1 + 4 + 1 + 2 + 0.5) / 6)
    assert plain["buffer/vote_share"] == pytest.approx(2 / 3)  # 2 of 3 heads on each state
    assert not any("q_e" in name for name in plain)


def test_optimistic_step_share():
    # a quarter of the episodes, three times as long: half the steps
    assert optimistic_step_share(0.25, 300.0, 100.0) == pytest.approx(0.5)
    assert optimistic_step_share(0.25, 100.0, 100.0) == pytest.approx(0.25)
    assert optimistic_step_share(0.0, 300.0, 100.0) == 0.0


@pytest.mark.parametrize("algo", ["bdqn", "odqn"])
def test_inspecting_a_run_replays_its_last_evaluation(algo, tmp_path):
    run_dir = tmp_path / "ensemble"
    metrics = odqn_acrobot.main([*SMOKE, "--algo", algo, "--out", str(run_dir)])
    # the smoke run's eval_episodes is 1, so are the smoke preset's episodes
    table = odqn_heads.main([*SMOKE, "--run-dir", str(run_dir), "--out", str(tmp_path / "heads")])
    vote = table[table.policy == "vote"]
    assert vote.return_mean.iloc[0] == metrics["eval/return_mean"].iloc[-1]
    ordinary = [1, 2] if algo == "odqn" else [0, 1, 2]  # the smoke preset's 3 heads
    assert table[table.policy == "head"]["head"].tolist() == ordinary
    optimistic = table[table.policy == "optimistic"]
    assert optimistic["head"].tolist() == (ordinary if algo == "odqn" else [])
    assert ((table.length_mean >= 1) & (table.return_mean <= 0)).all()  # -1 per step
    row = pd.read_csv(tmp_path / "heads" / "metrics.csv").iloc[0]
    assert row["step"] == metrics["step"].iloc[-1]
    assert row["eval/head/return_mean"] == pytest.approx(
        table[table.policy == "head"].return_mean.mean())
    assert row["buffer/action_gap"] > 0
    if algo == "odqn":
        assert 0 <= row["buffer/actions_changed_by_q_e"] <= 1
        assert row["train/eta"] != 1.0  # the adapted eta of the checkpoint, not the initial
        assert 0 < row["eval/optimistic_step_share"] < 1
    else:
        assert "train/eta" not in row and "buffer/q_e_mean" not in row
    written = pd.read_csv(tmp_path / "heads" / "heads.csv")
    assert written.shape == table.shape


def test_a_folder_that_holds_no_ensemble_run_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="no config.json"):
        odqn_heads.main([*SMOKE, "--run-dir", str(tmp_path / "missing"),
                         "--out", str(tmp_path / "a")])
    dqn = tmp_path / "dqn"
    odqn_cartpole_sparse.main([*SMOKE, "--algo", "dqn", "--out", str(dqn)])
    with pytest.raises(ConfigError, match="DQN run"):
        odqn_heads.main([*SMOKE, "--run-dir", str(dqn), "--out", str(tmp_path / "b")])
    other = tmp_path / "other"
    other.mkdir()
    (other / "config.json").write_text(json.dumps({"recipe": "recipes.nopg_mountaincar",
                                                   "preset": "smoke", "config": {}}))
    (other / "checkpoint.pt").write_bytes(b"")
    with pytest.raises(ConfigError, match="holds a run of recipes.nopg_mountaincar"):
        odqn_heads.main([*SMOKE, "--run-dir", str(other), "--out", str(tmp_path / "c")])
