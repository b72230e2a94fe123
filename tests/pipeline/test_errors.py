"""pipeline/errors.py: wrong inputs end a command line with their message alone."""

import pytest

from pipeline.config import ConfigError
from pipeline.datasets import DatasetError
from pipeline.envs import UnknownEnvironmentError, make_env
from pipeline.errors import InputError, run_cli


def test_the_input_errors_share_one_base():
    for error in (ConfigError, DatasetError, UnknownEnvironmentError):
        assert issubclass(error, InputError) and issubclass(error, ValueError)


def test_an_input_error_ends_with_its_message_and_exit_code_2(capsys, monkeypatch):
    monkeypatch.setattr("sys.argv", ["recipe.py"])

    def main(argv):
        make_env("cartpol")

    with pytest.raises(SystemExit) as info:
        run_cli(main, [])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("recipe.py: error: unknown environment 'cartpol'")
    assert "Traceback" not in err


def test_other_errors_and_results_pass_through():
    assert run_cli(lambda argv: list(argv or []), ["a"]) == ["a"]

    def broken(argv):
        raise RuntimeError("a bug")

    with pytest.raises(RuntimeError, match="a bug"):
        run_cli(broken, [])
