import json
from dataclasses import dataclass
from typing import Any, Literal

import pytest

from pipeline.config import (
    ConfigError,
    RecipeConfig,
    apply_preset,
    build_parser,
    load_config,
    param,
    parse_cli,
    require,
    save_config,
)


@dataclass(frozen=True)
class ToyConfig(RecipeConfig):
    lr: float = param(1e-3, "Learning rate.")
    num_frames: int = param(100, "Frames in total.")
    hidden_sizes: tuple[int, ...] = param((8, 8), "Widths.")
    double_dqn: bool = param(True, "Double DQN.")
    loss: Literal["l2", "huber"] = param("l2", "Loss function.")
    max_steps: int | None = param(None, "Optional cap.")
    quantile: float = param(0.95, "Interval level, 95% by default.")

    def validate(self) -> None:
        require(self.lr > 0, f"lr must be > 0, got {self.lr}")


PRESETS: dict[str, dict[str, Any]] = {
    "smoke": {"num_frames": 10}, "default": {}, "paper": {"lr": 5e-4}}


def test_preset_then_flags_override():
    run = parse_cli(
        ToyConfig,
        PRESETS,
        ["--preset", "smoke", "--lr", "0.01", "--seed", "3", "--out", "/tmp/x", "--no-progress"],
    )
    assert run.config == ToyConfig(seed=3, lr=0.01, num_frames=10)
    assert run.preset == "smoke" and str(run.out) == "/tmp/x"
    assert not run.progress and not run.resume


def test_every_field_type_parses():
    run = parse_cli(
        ToyConfig,
        PRESETS,
        [
            "--hidden-sizes",
            "4",
            "5",
            "6",
            "--double-dqn",
            "false",
            "--loss",
            "huber",
            "--max-steps",
            "7",
            "--num_frames",
            "20",
        ],
    )
    assert run.config.hidden_sizes == (4, 5, 6)
    assert run.config.double_dqn is False
    assert run.config.loss == "huber"
    assert run.config.max_steps == 7
    assert run.config.num_frames == 20
    assert parse_cli(ToyConfig, PRESETS, ["--max-steps", "none"]).config.max_steps is None


def test_help_documents_every_field(capsys):
    with pytest.raises(SystemExit) as exit_info:
        parse_cli(ToyConfig, PRESETS, ["--help"])
    assert exit_info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for flag, help_text in [
        ("--lr", "Learning rate."),
        ("--num-frames", "Frames in total."),
        ("--hidden-sizes", "Widths."),
        ("--double-dqn", "Double DQN."),
        ("--loss", "Loss function."),
        ("--max-steps", "Optional cap."),
        ("--seed", "Seed of every random number generator"),
    ]:
        assert flag in text and help_text in text
    assert "paper: 0.0005" in text
    for option in ("--preset", "--out", "--resume", "--overwrite", "--no-progress"):
        assert option in text


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--lr", "-1"], "lr must be > 0, got -1.0"),
        (["--lr", "abc"], "invalid float value: 'abc'"),
        (["--double-dqn", "maybe"], "expected true or false, got 'maybe'"),
        (["--loss", "l1"], "invalid choice: 'l1'"),
        (["--preset", "huge"], "invalid choice: 'huge'"),
        (["--resume", "--overwrite"], "--resume and --overwrite exclude each other"),
    ],
)
def test_invalid_values_exit_with_a_message(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        parse_cli(ToyConfig, PRESETS, argv)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_a_recipe_without_checkpoints_has_no_resume_option(capsys):
    run = parse_cli(ToyConfig, PRESETS, ["--overwrite"], resumable=False)
    assert run.overwrite and not run.resume
    with pytest.raises(SystemExit) as exit_info:
        parse_cli(ToyConfig, PRESETS, ["--resume"], resumable=False)
    assert exit_info.value.code == 2
    assert "unrecognized arguments: --resume" in capsys.readouterr().err
    assert "--resume" not in build_parser(ToyConfig, PRESETS, resumable=False).format_help()


def test_construction_checks_types_and_validates():
    with pytest.raises(ConfigError, match="num_frames must be int, got 1.5"):
        ToyConfig(num_frames=1.5)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="hidden_sizes must be a tuple of int"):
        ToyConfig(hidden_sizes=[8, 8])  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="loss must be one of"):
        ToyConfig(loss="l1")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="lr must be > 0"):
        ToyConfig(lr=0.0)
    with pytest.raises(ConfigError, match="double_dqn must be bool"):
        ToyConfig(double_dqn=1)  # type: ignore[arg-type]


def test_apply_preset_rejects_unknown_names():
    with pytest.raises(ConfigError, match="unknown preset 'huge'"):
        apply_preset(ToyConfig, PRESETS, "huge")
    with pytest.raises(ConfigError, match=r"has no field\(s\) \['learning_rate'\]"):
        apply_preset(ToyConfig, {"default": {"learning_rate": 1.0}}, "default")


def test_mutable_default_is_refused():
    with pytest.raises(TypeError, match="mutable defaults"):
        param([1, 2], "a list")


def test_save_and_load_round_trip(tmp_path):
    config = ToyConfig(seed=4, lr=0.25, hidden_sizes=(3,), loss="huber", max_steps=9)
    save_config(config, tmp_path / "config.json", preset="smoke", recipe="recipes.toy")
    payload = json.loads((tmp_path / "config.json").read_text())
    assert payload["recipe"] == "recipes.toy" and payload["preset"] == "smoke"
    assert payload["config"]["hidden_sizes"] == [3]
    assert load_config(ToyConfig, tmp_path / "config.json") == config
    assert not list(tmp_path.glob(".*.tmp"))


def test_parser_lists_fields_in_their_own_group():
    parser = build_parser(ToyConfig, PRESETS)
    titles = [group.title for group in parser._action_groups]
    assert "run" in titles and "config (ToyConfig)" in titles


@pytest.mark.parametrize("seed", [-1, 2**31])
def test_seeds_outside_what_the_libraries_take_are_refused(seed, capsys):
    with pytest.raises(ConfigError, match=rf"seed must be in \[0, 2147483647\], got {seed}"):
        ToyConfig(seed=seed)
    with pytest.raises(SystemExit) as info:
        parse_cli(ToyConfig, PRESETS, ["--seed", str(seed)])
    assert info.value.code == 2
    assert "seed must be in" in capsys.readouterr().err
