import pytest
import torch

from pipeline import offline
from pipeline.cartpole import ENV_NAME as CARTPOLE_ENV
from pipeline.cartpole import cartpole_random_agent
from pipeline.datasets import demonstration_subset, mountaincar_human_demos
from pipeline.envs import make_env
from recipes import offline_baselines
from recipes.nopg_cartpole import NOPGCartPoleConfig
from recipes.offline_baselines import (
    OfflineBaselinesConfig,
    actor_interval,
    build_loss,
    evaluation_env,
    load_data,
    normalized,
    normalizes_observations,
    observation_norm,
    target_interval,
)
from tests.recipes.resume_check import assert_crash_and_resume_match, assert_same_metrics

SMOKE = ["--preset", "smoke", "--no-progress"]


def test_baselines_train_on_the_nopg_recipes_data():
    nopg = NOPGCartPoleConfig()
    assert OfflineBaselinesConfig().cart_range == nopg.cart_range > 0
    cartpole = load_data(OfflineBaselinesConfig(dataset_size=300, seed=3))
    expected = cartpole_random_agent(300, seed=3, max_angle_deg=nopg.max_angle_deg,
                                     cart_range=nopg.cart_range)
    assert (cartpole == expected).all()
    narrow = load_data(OfflineBaselinesConfig(dataset_size=300, seed=3, cart_range=0.0))
    assert (narrow == cartpole_random_agent(300, seed=3)).all()
    mountaincar = load_data(OfflineBaselinesConfig(task="mountaincar", demonstrations=2, seed=4))
    assert (mountaincar == mountaincar_human_demos(demonstration_subset(2, 4))).all()


@pytest.mark.parametrize("algo", ["ddpg", "td3bc", "iql", "bc"])
def test_the_policy_is_nopgs_and_acts_in_bounds(algo):
    loss, greedy = build_loss(OfflineBaselinesConfig(algo=algo))
    widths = [p.shape for p in loss.actor_network_params.values(True, True)]
    outputs = 2 if algo == "iql" else 1  # IQL's Gaussian head adds sigmoid(g(s))
    assert widths == [torch.Size([50, 5]), torch.Size([50]), torch.Size([outputs, 50]),
                      torch.Size([outputs])]
    states = cartpole_random_agent(200, seed=0).select("observation")
    assert greedy(states)["action"].shape == (200, 1)


def test_bc_regresses_the_data_actions_with_no_critic():
    config = OfflineBaselinesConfig(algo="bc", task="mountaincar", seed=1)
    loss, greedy = build_loss(config)
    actor_params = list(loss.actor_network_params.values(True, True))
    assert len(list(loss.parameters())) == len(actor_params) == 4  # the policy's alone
    data = load_data(config)
    with torch.no_grad():
        predicted = greedy(data.select("observation").clone())["action"]  # [n, 1]
        expected = ((predicted - data["action"]) ** 2).mean()
        assert torch.allclose(loss(data)["loss_bc"], expected, rtol=1e-6)
    assert actor_interval(OfflineBaselinesConfig(algo="bc")) == 1


@pytest.mark.parametrize("algo", ["ddpg", "td3bc", "iql"])
def test_the_critics_regress_with_the_configured_loss(algo):
    assert build_loss(OfflineBaselinesConfig(algo=algo))[0].loss_function == "l2"
    huber = OfflineBaselinesConfig(algo=algo, critic_loss="smooth_l1")
    assert build_loss(huber)[0].loss_function == "smooth_l1"


def test_td3bc_standardises_the_observations_of_the_data_and_of_the_evaluation():
    assert [normalizes_observations(OfflineBaselinesConfig(algo=a))
            for a in ("ddpg", "td3bc", "iql")] == [False, True, False]
    assert normalizes_observations(OfflineBaselinesConfig(algo="iql",
                                                          normalize_observations=True))
    data = load_data(OfflineBaselinesConfig(dataset_size=300, seed=2))
    norm = observation_norm(data)
    scaled = normalized(data, norm)
    mean, std = data["observation"].mean(0), data["observation"].std(0)  # [5]
    # (x - mean) / (std + 1e-3): mean 0, standard deviation std / (std + 1e-3)
    assert torch.allclose(scaled["observation"], (data["observation"] - mean) / (std + 1e-3),
                          atol=1e-5)
    assert torch.allclose(scaled["observation"].mean(0), torch.zeros(5), atol=1e-3)
    assert torch.allclose(scaled["observation"].std(0), std / (std + 1e-3), rtol=1e-3)
    assert torch.allclose(scaled["next", "observation"],
                          (data["next", "observation"] - mean) / (std + 1e-3), atol=1e-5)
    assert torch.equal(scaled["action"], data["action"])
    assert torch.equal(data["observation"], load_data(OfflineBaselinesConfig(
        dataset_size=300, seed=2))["observation"])  # the original data are left as they were
    raw, standardised = make_env(CARTPOLE_ENV), evaluation_env(CARTPOLE_ENV, norm)
    raw.set_seed(5)
    standardised.set_seed(5)
    assert torch.allclose(standardised.reset()["observation"],
                          (raw.reset()["observation"] - mean) / (std + 1e-3), atol=1e-5)


def test_targets_move_with_the_actor_unless_target_every_says_otherwise(tmp_path):
    defaults = [OfflineBaselinesConfig(algo=a) for a in ("ddpg", "td3bc", "iql")]
    assert [actor_interval(c) for c in defaults] == [1, 2, 1]
    assert [target_interval(c) for c in defaults] == [1, 2, 1]
    assert target_interval(OfflineBaselinesConfig(algo="td3bc", target_every=1)) == 1
    assert target_interval(OfflineBaselinesConfig(algo="ddpg", target_every=3)) == 3
    argv = [*SMOKE, "--algo", "td3bc", "--seed", "1"]
    delayed = offline_baselines.main([*argv, "--out", str(tmp_path / "delayed")])
    every = offline_baselines.main([*argv, "--target-every", "1", "--out", str(tmp_path / "every")])
    assert (delayed["train/loss_qvalue"] != every["train/loss_qvalue"]).all()


@pytest.mark.parametrize("algo", ["ddpg", "td3bc", "iql", "bc"])
def test_same_seed_gives_the_same_metrics(algo, tmp_path):
    argv = [*SMOKE, "--algo", algo, "--seed", "1"]
    first = offline_baselines.main([*argv, "--out", str(tmp_path / "a")])
    second = offline_baselines.main([*argv, "--out", str(tmp_path / "b")])
    assert_same_metrics(first, second)
    assert {"eval/return_mean", "eval/return_best", "eval/length_mean",
            "train/loss_bc" if algo == "bc" else "train/loss_actor"} <= set(first.columns)
    assert list(first["eval/return_best"]) == list(first["eval/return_mean"].cummax())
    assert first["eval/best_heldout_return_mean"].notna().tolist() == [False, True]


def test_crash_and_resume_give_the_uninterrupted_metrics(tmp_path, monkeypatch):
    """TD3+BC with an odd evaluation interval: the delayed actor keeps its phase on resume."""
    logged = assert_crash_and_resume_match(
        offline_baselines, [*SMOKE, "--algo", "td3bc", "--updates", "45", "--eval-every", "15"],
        tmp_path, monkeypatch, kill_at_save=2, saver=offline)
    assert logged == [15, 30]


def test_mountaincar_task_runs_on_the_demonstrations(tmp_path):
    metrics = offline_baselines.main([*SMOKE, "--task", "mountaincar", "--algo", "iql",
                                      "--eval-episodes", "1", "--out", str(tmp_path)])
    assert list(metrics["step"]) == [20, 40]
    assert metrics["eval/best_heldout_return_mean"].notna().tolist() == [False, True]
    # an episode ends at the goal or at the 999-step limit
    assert ((metrics["eval/length_mean"] >= 1) & (metrics["eval/length_mean"] <= 999)).all()


@pytest.mark.slow(minutes=3)
@pytest.mark.parametrize("algo, task, seed, updates, threshold", [
    # measured, one thread: 300.2, 325.6, 600.1, 997.4, 990.3 after 1000, ..., 5000 updates
    # the cart-pole target is 900
    ("ddpg", "cartpole", 0, 5000, 900.0),
    # demonstrations 0 and 9 (returns 65.3 and 87.0); the best of all ten returns 90.9
    # measured: 98.1, 96.8, 97.0, 97.1, 96.9
    ("td3bc", "mountaincar", 1, 5000, 90.9),
    # measured: -0.9, -0.2, 13.4, 53.1, 91.8, 92.1, 92.7, 93.2, 94.5, 94.2
    ("iql", "mountaincar", 1, 10000, 90.9),
    # demonstrations 4 and 8 (returns 87.0 and 81.2); measured: -1.1, 57.8, 96.9, 97.1, in
    # 999, 896, 706, 619 steps: slower than both demonstrations (301 and 421 steps)
    ("bc", "mountaincar", 3, 4000, 90.9),
])
def test_each_baseline_learns_from_the_fixed_data(algo, task, seed, updates, threshold,
                                                   tmp_path):
    """The default settings but for the number of updates, on 3000 random cart-pole
    transitions or on 2 human demonstrations of mountain car; final greedy return of 5
    episodes. Random forces balance the pole for about 330 of 1000 steps; a car that never
    reaches the goal scores at most 0."""
    metrics = offline_baselines.main(["--algo", algo, "--task", task, "--seed", str(seed),
                                      "--updates", str(updates), "--out", str(tmp_path),
                                      "--no-progress"])
    assert metrics["eval/return_mean"].iloc[-1] >= threshold


@pytest.mark.parametrize("argv, message", [
    (["--updates", "30", "--eval-every", "20"], "multiple of eval_every"),
    (["--iql-expectile", "1.0"], "iql_expectile must be in (0, 1)"),
    (["--demonstrations", "11"], "demonstrations must be in 1-10"),
    (["--target-every", "0"], "target_every must be None or >= 1"),
])
def test_impossible_configs_exit_before_any_work(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        offline_baselines.main([*SMOKE, *argv, "--out", str(tmp_path / "run")])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
