import pytest

from pipeline.config import parse_cli
from recipes import nopg_cartpole
from recipes.nopg_cartpole import PRESETS, NOPGCartPoleConfig


def test_paper_preset_restores_table_b5():
    """The default departs from Table B.5 in three settings (see the recipe's docstring);
    ``--preset paper`` takes the thesis's: dm_control's resets, 2000 updates, unit factors."""
    default = parse_cli(NOPGCartPoleConfig, PRESETS, ["--out", "unused"]).config
    paper = parse_cli(NOPGCartPoleConfig, PRESETS, ["--preset", "paper", "--out", "unused"]).config
    assert (default.cart_range, default.updates, default.state_factor) == (0.5, 500, (4.0,) * 5)
    assert (paper.cart_range, paper.updates, paper.state_factor) == (0.0, 2000, (1.0,) * 5)
    assert paper.action_factor == default.action_factor == 20.0


@pytest.mark.slow(minutes=0.5)
def test_nopg_d_balances_from_3000_random_transitions(tmp_path):
    """Seed 2, the default preset (3000 random transitions, cart started in +-0.5, 500
    updates): measured 990.0 with one thread or two; 975.8 on the machine of
    ``results/nopg_cartpole_3000_default.csv``, whose median over seeds 0-4 is 990.0 and over
    seeds 5-9 994.3."""
    metrics = nopg_cartpole.main(["--seed", "2", "--out", str(tmp_path), "--no-progress"])
    assert metrics["eval/return_mean"].iloc[-1] >= 900
