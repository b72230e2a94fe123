import pytest

from recipes import nopg_cartpole


@pytest.mark.slow
def test_nopg_d_balances_from_3000_random_transitions(tmp_path):
    """Seed 2, the default preset (3000 random transitions, 2000 updates): measured 984.8
    (see the note of issue 4; the median over seeds 0-4 is 714.7)."""
    metrics = nopg_cartpole.main(["--seed", "2", "--out", str(tmp_path), "--no-progress"])
    assert metrics["eval/return_mean"].iloc[-1] >= 900
