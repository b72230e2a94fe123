"""Tests of pipeline.datasets: validation, storage, npz and rollout conversion, Pendulum data."""

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict, TensorDictBase

from pipeline.datasets import (
    REQUIRED_KEYS,
    DatasetError,
    dataset_from_rollout,
    demonstration_subset,
    load_dataset,
    load_npz,
    mountaincar_human_demos,
    save_dataset,
    validate_dataset,
)
from pipeline.envs import make_env

REPO_ROOT = Path(__file__).resolve().parents[2]


def make_dataset(n: int = 6, obs_dim: int = 3, act_dim: int = 1, seed: int = 0) -> TensorDict:
    """A valid dataset of ``n`` random transitions in two episodes, the second terminated."""
    gen = torch.Generator().manual_seed(seed)
    terminated = torch.zeros(n, 1, dtype=torch.bool)
    terminated[-1] = True
    done = terminated.clone()
    done[n // 2 - 1] = True
    return TensorDict(
        {
            "observation": torch.randn(n, obs_dim, generator=gen),
            "action": torch.randn(n, act_dim, generator=gen),
            "episode": (torch.arange(n) >= n // 2).long(),
            "next": {
                "observation": torch.randn(n, obs_dim, generator=gen),
                "reward": torch.randn(n, 1, generator=gen),
                "terminated": terminated,
                "done": done,
            },
        },
        batch_size=[n],
    )


def assert_identical(a: TensorDictBase, b: TensorDictBase) -> None:
    """Same keys, dtypes, shapes and bits."""
    keys = sorted(a.keys(True, True), key=str)
    assert keys == sorted(b.keys(True, True), key=str)
    for key in keys:
        assert a.get(key).dtype == b.get(key).dtype, key
        assert torch.equal(a.get(key), b.get(key)), key


def write_npz(path: Path, **arrays: np.ndarray) -> Path:
    np.savez(path, **arrays)  # type: ignore[arg-type]  # (numpy's stub: allow_pickle)
    return path


def npz_arrays(n: int = 5) -> dict[str, np.ndarray]:
    """Valid :func:`load_npz` arrays: two episodes (rows 0-2 and 3-4), the second terminated."""
    rng = np.random.default_rng(0)
    return {
        "observation": rng.normal(size=(n, 2)),
        "action": rng.normal(size=(n, 1)),
        "reward": rng.normal(size=n),
        "next_observation": rng.normal(size=(n, 2)),
        "terminated": np.arange(n) == n - 1,
        "episode": (np.arange(n) >= 3).astype(np.int64),
    }


# --------------------------------------------------------------------------- validation


def test_valid_dataset_passes_unchanged() -> None:
    td = make_dataset()
    assert_identical(validate_dataset(td), td)


def test_validation_normalises_dtypes_without_touching_the_input() -> None:
    td = make_dataset()
    td.set("observation", td["observation"].double())
    td.set(("next", "reward"), td["next", "reward"].double())
    td.set(("next", "terminated"), td["next", "terminated"].long())
    td.set(("next", "done"), td["next", "done"].to(torch.uint8))
    td.set("episode", td["episode"].int())
    td.set("extra", torch.arange(6))
    out = validate_dataset(td)
    assert out["observation"].dtype == torch.float32
    assert out["next", "reward"].dtype == torch.float32
    assert out["next", "terminated"].dtype == torch.bool
    assert out["next", "done"].dtype == torch.bool
    assert out["episode"].dtype == torch.int64
    assert torch.equal(out["extra"], torch.arange(6))  # other entries are kept
    assert td["observation"].dtype == torch.float64  # the input is not modified
    assert td["next", "terminated"].dtype == torch.int64


def test_missing_keys_are_all_listed() -> None:
    td = make_dataset().exclude("action", ("next", "done"))
    with pytest.raises(DatasetError, match=r"lacks the entries \['action', \('next', 'done'\)\]"):
        validate_dataset(td)


def test_not_a_tensordict_and_wrong_batch_dims_are_refused() -> None:
    with pytest.raises(DatasetError, match="a dataset is a TensorDict, got dict"):
        validate_dataset({"observation": torch.zeros(3, 1)})  # type: ignore[arg-type]
    with pytest.raises(DatasetError, match=r"1-D batch size \[n\].*got \[2, 3\]"):
        validate_dataset(make_dataset().reshape(2, 3))


def test_empty_dataset_is_refused() -> None:
    with pytest.raises(DatasetError, match="empty"):
        validate_dataset(make_dataset()[:0])


def test_nan_names_the_key_the_count_and_the_first_row() -> None:
    td = make_dataset()
    td["next", "observation"][[1, 4], 0] = float("nan")
    with pytest.raises(DatasetError) as info:
        validate_dataset(td)
    message = str(info.value)
    assert "('next', 'observation')" in message
    assert "2 NaN and 0 inf" in message
    assert "first at row 1" in message


def test_inf_is_refused() -> None:
    td = make_dataset()
    td["next", "reward"][3] = float("inf")
    with pytest.raises(DatasetError, match=r"'reward'\) holds 0 NaN and 1 inf .* first at row 3"):
        validate_dataset(td)


def test_float64_beyond_float32_range_is_refused_as_inf() -> None:
    td = make_dataset()
    td.set("action", td["action"].double())
    td["action"][2] = 1e300
    with pytest.raises(DatasetError, match=r"'action' holds 0 NaN and 1 inf values \(in float32\)"):
        validate_dataset(td)


def test_reward_of_shape_n_is_refused() -> None:
    td = make_dataset()
    td.set(("next", "reward"), td["next", "reward"].squeeze(-1))
    with pytest.raises(
        DatasetError, match=r"'reward'\) must have shape \[n, 1\] = \[6, 1\].*got \[6\]"
    ):
        validate_dataset(td)


def test_observation_and_next_observation_must_match() -> None:
    td = make_dataset()
    td.set(("next", "observation"), torch.zeros(6, 2))
    with pytest.raises(DatasetError, match=r"has shape \[6, 2\] but 'observation' has \[6, 3\]"):
        validate_dataset(td)


def test_scalar_observation_is_refused() -> None:
    td = make_dataset(obs_dim=1)
    td.set("observation", td["observation"].squeeze(-1))
    with pytest.raises(DatasetError, match=r"'observation' must have shape \[n, dim\].*got \[6\]"):
        validate_dataset(td)


def test_terminated_must_imply_done() -> None:
    td = make_dataset()
    td["next", "terminated"][1] = True
    with pytest.raises(DatasetError, match="must be True wherever.*1 rows .* first at row 1"):
        validate_dataset(td)


def test_bad_dtypes_are_refused() -> None:
    td = make_dataset()
    td.set(("next", "done"), td["next", "done"].float())
    with pytest.raises(DatasetError, match=r"'done'\) must be bool .*got torch.float32"):
        validate_dataset(td)
    td = make_dataset()
    td.set(("next", "terminated"), torch.full((6, 1), 2))
    with pytest.raises(DatasetError, match="integers other than 0 and 1 .6 of them"):
        validate_dataset(td)
    td = make_dataset()
    td.set("action", torch.ones(6, 1, dtype=torch.long))
    with pytest.raises(DatasetError, match="'action' must be floating point"):
        validate_dataset(td)
    td = make_dataset()
    td.set("episode", td["episode"].float())
    with pytest.raises(DatasetError, match="'episode' must hold integer episode ids"):
        validate_dataset(td)


# --------------------------------------------------------------------------- storage


def test_save_load_round_trip_is_exact(tmp_path: Path) -> None:
    td = make_dataset(n=50)
    td.set(("next", "truncated"), torch.zeros(50, 1, dtype=torch.bool))
    path = save_dataset(td, tmp_path / "data")
    loaded = load_dataset(path)
    assert_identical(loaded, td)
    loaded["observation"][0] = 123.0  # in memory: the files do not change
    assert_identical(load_dataset(path), td)


def test_save_refuses_invalid_data_and_existing_paths(tmp_path: Path) -> None:
    bad = make_dataset()
    bad["observation"][0, 0] = float("nan")
    with pytest.raises(DatasetError, match="NaN"):
        save_dataset(bad, tmp_path / "bad")
    assert list(tmp_path.iterdir()) == []
    save_dataset(make_dataset(), tmp_path / "data")
    with pytest.raises(FileExistsError, match="exists"):
        save_dataset(make_dataset(), tmp_path / "data")


def test_exception_during_save_leaves_nothing(tmp_path: Path, monkeypatch) -> None:
    original = TensorDict.memmap

    def write_part_then_fail(self, prefix, **kwargs):
        original(self.select("observation"), prefix=prefix, **kwargs)  # a partial folder
        raise OSError("disk full")

    monkeypatch.setattr(TensorDict, "memmap", write_part_then_fail)
    with pytest.raises(OSError, match="disk full"):
        save_dataset(make_dataset(), tmp_path / "data")
    assert list(tmp_path.iterdir()) == []  # no target and no temporary folder
    with pytest.raises(FileNotFoundError, match="no dataset folder"):
        load_dataset(tmp_path / "data")


def test_failed_rename_leaves_nothing(tmp_path: Path, monkeypatch) -> None:
    def fail(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "rename", fail)
    with pytest.raises(KeyboardInterrupt):
        save_dataset(make_dataset(), tmp_path / "data")
    assert list(tmp_path.iterdir()) == []


def test_kill_during_save_leaves_no_loadable_dataset(tmp_path: Path) -> None:
    script = textwrap.dedent(
        f"""
        import os, signal
        from tensordict import TensorDict
        from pipeline.datasets import save_dataset
        from pipeline.pendulum import pendulum_uniform_grid

        original = TensorDict.memmap

        def write_part_then_die(self, prefix, **kwargs):
            original(self.select("observation"), prefix=prefix, **kwargs)
            os.kill(os.getpid(), signal.SIGKILL)

        TensorDict.memmap = write_part_then_die
        save_dataset(pendulum_uniform_grid(3, 3), {str(tmp_path / "data")!r})
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO_ROOT, capture_output=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    assert not (tmp_path / "data").exists()
    with pytest.raises(FileNotFoundError):
        load_dataset(tmp_path / "data")
    (leftover,) = tmp_path.iterdir()  # the temporary folder, not a valid dataset either
    assert leftover.name.startswith(".data.partial-")
    with pytest.raises(DatasetError, match="lacks the entries"):
        load_dataset(leftover)
    save_dataset(make_dataset(), tmp_path / "data")  # a later save still works
    assert_identical(load_dataset(tmp_path / "data"), make_dataset())


def test_load_refuses_a_folder_that_is_no_dataset(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no meta.json"):
        load_dataset(tmp_path / "empty")


# --------------------------------------------------------------------------- npz


def test_npz_round_trip_and_derived_done(tmp_path: Path) -> None:
    arrays = npz_arrays()
    td = load_npz(write_npz(tmp_path / "d.npz", **arrays))
    assert td.batch_size == (5,)
    assert td["observation"].dtype == torch.float32
    np.testing.assert_array_equal(td["observation"].numpy(), arrays["observation"].astype("f4"))
    assert td["next", "reward"].shape == (5, 1)
    # done = terminated or the last row of each episode
    assert td["next", "done"].squeeze(-1).tolist() == [False, False, True, False, True]
    assert td["next", "terminated"].squeeze(-1).tolist() == [False] * 4 + [True]


def test_npz_done_from_truncated_or_given(tmp_path: Path) -> None:
    truncated = np.array([0, 1, 0, 0, 0])
    td = load_npz(write_npz(tmp_path / "t.npz", **npz_arrays(), truncated=truncated))
    assert td["next", "done"].squeeze(-1).tolist() == [False, True, False, False, True]
    assert td["next", "truncated"].squeeze(-1).tolist() == [False, True, False, False, False]
    done = np.array([True, True, True, True, True])
    td = load_npz(write_npz(tmp_path / "g.npz", **npz_arrays(), done=done))
    assert td["next", "done"].all()


def test_npz_mismatched_lengths_name_the_arrays(tmp_path: Path) -> None:
    arrays = npz_arrays()
    arrays["action"] = arrays["action"][:4]
    path = write_npz(tmp_path / "d.npz", **arrays)
    with pytest.raises(DatasetError) as info:
        load_npz(path)
    message = str(info.value)
    assert str(path) in message
    assert "different lengths" in message
    assert "observation 5, action 4, reward 5" in message


def test_npz_missing_unknown_and_badly_shaped_arrays(tmp_path: Path) -> None:
    arrays = npz_arrays()
    del arrays["terminated"], arrays["episode"]
    with pytest.raises(DatasetError, match=r"arrays \['terminated', 'episode'\] are missing"):
        load_npz(write_npz(tmp_path / "a.npz", **arrays))
    with pytest.raises(DatasetError, match=r"unknown arrays \['info'\]"):
        load_npz(write_npz(tmp_path / "b.npz", **npz_arrays(), info=np.zeros(5)))
    arrays = npz_arrays()
    arrays["reward"] = np.zeros((5, 2))
    with pytest.raises(
        DatasetError, match=r"'reward' must have shape \[N\] or \[N, 1\], got \[5, 2\]"
    ):
        load_npz(write_npz(tmp_path / "c.npz", **arrays))


def test_npz_nan_names_the_file_and_key(tmp_path: Path) -> None:
    arrays = npz_arrays()
    arrays["next_observation"][3, 1] = np.nan
    path = write_npz(tmp_path / "d.npz", **arrays)
    with pytest.raises(DatasetError, match=rf"^{path}: \('next', 'observation'\) holds 1 NaN"):
        load_npz(path)


def test_npz_of_strings_or_objects_names_the_array(tmp_path: Path) -> None:
    arrays = npz_arrays()
    arrays["episode"] = np.array(["a", "a", "a", "b", "b"])
    with pytest.raises(DatasetError, match=r"neither numbers nor booleans: \{'episode': '<U1'\}"):
        load_npz(write_npz(tmp_path / "s.npz", **arrays))
    arrays = npz_arrays()
    arrays["observation"] = np.array([[1.0, 2.0]] * 4 + [None], dtype=object)
    path = tmp_path / "o.npz"
    np.savez(path, **arrays)  # type: ignore[arg-type]  # (numpy's stub: allow_pickle)
    with pytest.raises(DatasetError, match=rf"^{path}: the array 'observation' holds Python "
                                           r"objects \(dtype object\)"):
        load_npz(path)


def test_npz_refuses_files_that_are_no_archive(tmp_path: Path) -> None:
    text = tmp_path / "text.npz"
    text.write_text("observation,action\n1,2\n")
    with pytest.raises(DatasetError, match=rf"^{text}: not a NumPy .npz archive"):
        load_npz(text)
    single = tmp_path / "single.npz"
    with single.open("wb") as file:
        np.save(file, np.zeros((5, 2)))
    with pytest.raises(DatasetError, match=rf"^{single}: holds a single array \(a .npy file\)"):
        load_npz(single)


def test_npz_episodes_split_by_other_rows_are_refused_unless_done_is_given(tmp_path: Path):
    arrays = npz_arrays()
    arrays["episode"] = np.array([0, 1, 0, 1, 2])  # episodes 0 and 1 interleaved
    with pytest.raises(DatasetError, match=r"the rows of the episodes \[0, 1\] are not contiguous"):
        load_npz(write_npz(tmp_path / "i.npz", **arrays))
    done = np.array([False, False, True, True, True])
    td = load_npz(write_npz(tmp_path / "d.npz", **arrays, done=done))
    assert td["next", "done"].squeeze(-1).tolist() == done.tolist()


def test_npz_missing_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no .npz file"):
        load_npz(tmp_path / "none.npz")


def test_shipped_human_demos_load_and_match_their_readme() -> None:
    td = mountaincar_human_demos()
    assert td.batch_size == (3589,)
    assert td["observation"].shape == (3589, 2) and td["action"].shape == (3589, 1)
    assert td["episode"].unique().tolist() == list(range(10))
    # every episode reaches the goal: its last row is terminated, so done == terminated
    assert int(td["next", "terminated"].sum()) == 10
    assert torch.equal(td["next", "done"], td["next", "terminated"])
    returns = torch.zeros(10).index_add_(0, td["episode"], td["next", "reward"].squeeze(-1))
    lengths = torch.bincount(td["episode"])
    assert returns.mean().item() == pytest.approx(82.4, abs=0.05)
    assert returns.min().item() == pytest.approx(65.3, abs=0.05)
    assert returns.max().item() == pytest.approx(90.9, abs=0.05)
    assert (lengths.min().item(), lengths.max().item()) == (208, 499)


# --------------------------------------------------------------------------- rollouts


def pendulum_rollout(steps: int, seed: int) -> TensorDictBase:
    env = make_env("gym:Pendulum-v1", seed=seed, max_steps=5)
    return env.rollout(steps, break_when_any_done=False)


def test_dataset_from_rollout_counts_episodes_from_done() -> None:
    td = dataset_from_rollout(pendulum_rollout(12, seed=0))
    assert set(td.keys(True, True)) == set(REQUIRED_KEYS)
    assert td.batch_size == (12,)
    assert td["episode"].tolist() == [0] * 5 + [1] * 5 + [2] * 2
    assert not td["next", "terminated"].any()


def test_dataset_from_batched_rollout_numbers_streams_in_order() -> None:
    batch = TensorDict.stack([pendulum_rollout(7, seed=0), pendulum_rollout(7, seed=1)])  # [2, 7]
    td = dataset_from_rollout(batch)
    assert td["episode"].tolist() == [0] * 5 + [1] * 2 + [2] * 5 + [3] * 2
    assert torch.equal(td["observation"][7:], batch[1]["observation"])


def test_dataset_from_rollout_uses_traj_ids_and_mask() -> None:
    batch = pendulum_rollout(6, seed=0).unsqueeze(0)  # [1, 6]
    batch.set(("collector", "traj_ids"), torch.tensor([[7, 7, 7, 7, 7, 8]]))
    batch.set(("collector", "mask"), torch.tensor([[True] * 5 + [False]]))
    td = dataset_from_rollout(batch)
    assert td["episode"].tolist() == [7] * 5


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # torchrl's weight updaters
def test_dataset_from_collector_batch() -> None:
    from torchrl.collectors import Collector

    env = make_env("gym:Pendulum-v1", seed=0, max_steps=5)
    collector = Collector(env, policy=None, frames_per_batch=12, total_frames=12)
    try:
        (batch,) = list(collector)
    finally:
        collector.shutdown()
    td = dataset_from_rollout(batch)
    assert td["episode"].tolist() == [0] * 5 + [1] * 5 + [2] * 2


def test_dataset_from_rollout_refuses_other_batch_sizes() -> None:
    with pytest.raises(DatasetError, match=r"\[T\] or \[B, T\], got \[1, 1, 4\]"):
        dataset_from_rollout(pendulum_rollout(4, seed=0).reshape(1, 1, 4))


def test_human_demos_subset_keeps_the_episodes_asked_for_in_order() -> None:
    td = mountaincar_human_demos([7, 2])
    full = mountaincar_human_demos()
    assert td.batch_size[0] == int((full["episode"] == 7).sum() + (full["episode"] == 2).sum())
    assert td["episode"][0].item() == 7 and td["episode"][-1].item() == 2
    assert int(td["next", "terminated"].sum()) == 2
    with pytest.raises(ValueError, match="distinct ids in 0-9"):
        mountaincar_human_demos([3, 3])
    with pytest.raises(ValueError, match="distinct ids in 0-9"):
        mountaincar_human_demos([10])


def test_demonstration_subsets_are_distinct_per_index_and_reproducible():
    pairs = [demonstration_subset(2, index) for index in range(10)]
    assert all(len(set(pair)) == 2 and set(pair) <= set(range(10)) for pair in pairs)
    assert pairs == [demonstration_subset(2, index) for index in range(10)]
    assert len({tuple(pair) for pair in pairs}) == 10
    assert demonstration_subset(2, 45) == demonstration_subset(2, 0)  # 45 pairs, then wraps
    assert demonstration_subset(10, 3) == list(range(10))
    assert sorted(demonstration_subset(1, index)[0] for index in range(10)) == list(range(10))


@pytest.mark.parametrize("size", [0, 11])
def test_demonstration_subset_rejects_impossible_sizes(size):
    with pytest.raises(ValueError, match="size must be in 1-10"):
        demonstration_subset(size, 0)
