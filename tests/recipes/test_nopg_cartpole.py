import pytest

from recipes import nopg_cartpole


@pytest.mark.slow
def test_nopg_d_balances_from_3000_random_transitions(tmp_path):
    """Seed 1, the default preset (3000 random transitions, 2000 updates): measured 805.0
    (see the note of issue 4; 965.0 after 500 updates: the return falls with training)."""
    metrics = nopg_cartpole.main(["--seed", "1", "--out", str(tmp_path), "--no-progress"])
    assert metrics["eval/return_mean"].iloc[-1] >= 700
