"""Offline datasets of transitions: validation, storage and conversion.

A dataset is a :class:`~tensordict.TensorDict` of batch size ``[n]`` (one row per transition)
with the entries of :data:`REQUIRED_KEYS`, named as TorchRL's collectors name them:

=========================  ===================  =========================================
key                        shape, dtype         meaning
=========================  ===================  =========================================
``observation``            [n, obs_dim] float32 state s
``action``                 [n, act_dim] float32 action a
``("next", "observation")`` [n, obs_dim] float32 next state s'
``("next", "reward")``     [n, 1] float32       reward r(s, a)
``("next", "terminated")`` [n, 1] bool          s' is terminal: do not bootstrap from it
``("next", "done")``       [n, 1] bool          the episode ends here (terminated or truncated)
``episode``                [n] int64            id of the episode the transition belongs to
=========================  ===================  =========================================

``done`` only says where an episode's recorded data ends; learners bootstrap on
``terminated``. Other entries (``("next", "truncated")``, collector info, ...) may be present
and are kept as they are.

- :func:`validate_dataset` checks a TensorDict against this format (see its docstring for what
  it normalises and what it refuses);
- :func:`save_dataset` / :func:`load_dataset` store a dataset as a tensordict memory-map folder;
- :func:`load_npz` reads a NumPy ``.npz`` of flat arrays;
- :func:`mountaincar_human_demos` loads the shipped human demonstrations of mountain car
  (``pipeline/data/``, with their source and licence in its README);
- :func:`dataset_from_rollout` flattens a TorchRL rollout or collector batch.

The thesis' generated datasets live with their systems: ``pipeline/pendulum.py`` (the
Pendulum grid and random agent) and ``pipeline/cartpole.py`` (cart-pole random agent).
"""

from __future__ import annotations

import itertools
import os
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from pipeline.errors import InputError

__all__ = [
    "REQUIRED_KEYS",
    "DatasetError",
    "dataset_from_rollout",
    "load_dataset",
    "load_npz",
    "mountaincar_human_demos",
    "save_dataset",
    "validate_dataset",
]

OBSERVATION: NestedKey = "observation"
ACTION: NestedKey = "action"
NEXT_OBSERVATION: NestedKey = ("next", "observation")
REWARD: NestedKey = ("next", "reward")
TERMINATED: NestedKey = ("next", "terminated")
DONE: NestedKey = ("next", "done")
EPISODE: NestedKey = "episode"

#: The entries every dataset has (see the module docstring for shapes and dtypes).
REQUIRED_KEYS: tuple[NestedKey, ...] = (
    OBSERVATION,
    ACTION,
    NEXT_OBSERVATION,
    REWARD,
    TERMINATED,
    DONE,
    EPISODE,
)
_FLOAT_KEYS = (OBSERVATION, ACTION, NEXT_OBSERVATION, REWARD)
_FLAG_KEYS = (TERMINATED, DONE)

#: Array names of :func:`load_npz`: required, then optional.
NPZ_REQUIRED = ("observation", "action", "reward", "next_observation", "terminated", "episode")
NPZ_OPTIONAL = ("done", "truncated")

#: ``("collector", "traj_ids")``: the trajectory ids TorchRL collectors write.
TRAJ_IDS: NestedKey = ("collector", "traj_ids")
#: ``("collector", "mask")``: valid entries of a collector batch split into padded trajectories.
COLLECTOR_MASK: NestedKey = ("collector", "mask")

#: The shipped human demonstrations of ``MountainCarContinuous`` (``pipeline/data/README.md``).
HUMAN_DEMOS_PATH = Path(__file__).resolve().parent / "data" / "mountaincar_human_demos.npz"
HUMAN_DEMOS_EPISODES = 10


class DatasetError(InputError):
    """A dataset that does not follow the format of :mod:`pipeline.datasets`."""


# --------------------------------------------------------------------------- validation


def validate_dataset(td: TensorDictBase) -> TensorDict:
    """Check that ``td`` is a dataset (see the module docstring) and return it normalised.

    Normalised (the returned TensorDict is a shallow copy; ``td`` is not modified):

    - floating entries of another dtype (float64, float16, bfloat16) are cast to float32;
    - integer ``terminated``/``done`` whose values are all 0 or 1 are cast to bool;
    - an integer ``episode`` of another dtype (int32, uint8, ...) is cast to int64.

    Refused with a :class:`DatasetError` that names the entry and what to change:

    - anything but a TensorDict, a batch size that is not 1-D, zero transitions;
    - missing entries (all of them are listed);
    - non-floating observations, actions or rewards; float or bool episode ids; flags that are
      neither bool nor integers in {0, 1};
    - shapes other than those of the module docstring, among them a reward, ``terminated`` or
      ``done`` of shape ``[n]`` rather than ``[n, 1]`` (no reshaping is guessed), and a next
      observation whose shape differs from the observation's;
    - NaN or inf in a floating entry (after the cast to float32), with the counts and the first
      row;
    - a transition with ``terminated`` True and ``done`` False.
    """
    if not isinstance(td, TensorDictBase):
        raise DatasetError(f"a dataset is a TensorDict, got {type(td).__name__}")
    if td.batch_dims != 1:
        raise DatasetError(
            f"a dataset has a 1-D batch size [n] (one row per transition), got "
            f"{list(td.batch_size)}; flatten it with td.reshape(-1) or use dataset_from_rollout"
        )
    if td.batch_size[0] == 0:
        raise DatasetError(
            "the dataset is empty (batch size [0]); it needs at least one transition"
        )
    missing = [key for key in REQUIRED_KEYS if key not in td.keys(include_nested=True)]
    if missing:
        raise DatasetError(
            f"the dataset lacks the entries {missing} (a dataset needs {list(REQUIRED_KEYS)})"
        )
    out = td.copy()
    for key in _FLOAT_KEYS:
        out.set(key, _as_float32(key, td.get(key)))
    for key in _FLAG_KEYS:
        out.set(key, _as_flag(key, td.get(key)))
    out.set(EPISODE, _as_episode(td.get(EPISODE)))
    _check_shapes(out)
    for key in _FLOAT_KEYS:
        _check_finite(key, out.get(key))
    _check_done_covers_terminated(out.get(TERMINATED), out.get(DONE))
    return out


def _as_float32(key: NestedKey, value: torch.Tensor) -> torch.Tensor:
    """``value`` as float32; refuses non-floating dtypes."""
    if not value.dtype.is_floating_point:
        raise DatasetError(
            f"{key!r} must be floating point (it is cast to float32), got {value.dtype}; "
            "convert it with .float() if these values are meant as numbers"
        )
    return value.to(torch.float32)


def _as_flag(key: NestedKey, value: torch.Tensor) -> torch.Tensor:
    """``value`` as bool; integers are accepted where every value is 0 or 1."""
    if value.dtype == torch.bool:
        return value
    if value.dtype.is_floating_point or value.dtype.is_complex:
        raise DatasetError(f"{key!r} must be bool (or integers in {{0, 1}}), got {value.dtype}")
    bad = ~((value == 0) | (value == 1))
    if bad.any():
        raise DatasetError(
            f"{key!r} holds integers other than 0 and 1 ({int(bad.sum())} of them, first at "
            f"row {_first_row(bad)}); it must be bool"
        )
    return value.to(torch.bool)


def _as_episode(value: torch.Tensor) -> torch.Tensor:
    """``value`` as int64; refuses floating and bool ids."""
    if value.dtype == torch.bool or value.dtype.is_floating_point or value.dtype.is_complex:
        raise DatasetError(f"{EPISODE!r} must hold integer episode ids, got {value.dtype}")
    return value.to(torch.int64)


def _check_shapes(td: TensorDictBase) -> None:
    """Raise if an entry's shape is not the one of the format."""
    n = td.batch_size[0]
    for key in (OBSERVATION, ACTION):
        shape = list(td.get(key).shape)
        if len(shape) != 2 or shape[1] == 0:
            raise DatasetError(
                f"{key!r} must have shape [n, dim] with dim >= 1, got {shape}; reshape it "
                "(e.g. .unsqueeze(-1) for a scalar, .flatten(1) for a multi-dimensional one)"
            )
    obs_shape = list(td.get(OBSERVATION).shape)
    next_shape = list(td.get(NEXT_OBSERVATION).shape)
    if next_shape != obs_shape:
        raise DatasetError(
            f"{NEXT_OBSERVATION!r} has shape {next_shape} but {OBSERVATION!r} has {obs_shape}; "
            "they must describe the same state space"
        )
    for key in (REWARD, *_FLAG_KEYS):
        shape = list(td.get(key).shape)
        if shape != [n, 1]:
            raise DatasetError(
                f"{key!r} must have shape [n, 1] = [{n}, 1] (as TorchRL writes it), got {shape}; "
                "reshape it with .reshape(-1, 1) if it holds one value per transition"
            )
    shape = list(td.get(EPISODE).shape)
    if shape != [n]:
        raise DatasetError(f"{EPISODE!r} must have shape [n] = [{n}], got {shape}")


def _check_finite(key: NestedKey, value: torch.Tensor) -> None:
    """Raise if a float entry holds NaN or inf, with the counts and the first row."""
    bad = ~value.isfinite()
    if bad.any():
        rows = bad.reshape(bad.shape[0], -1).any(dim=1)  # [n]
        raise DatasetError(
            f"{key!r} holds {int(value.isnan().sum())} NaN and {int(value.isinf().sum())} inf "
            f"values (in float32), in {int(rows.sum())} rows, the first at row "
            f"{_first_row(rows)}; remove or repair those transitions"
        )


def _check_done_covers_terminated(terminated: torch.Tensor, done: torch.Tensor) -> None:
    """Raise if a terminal transition is not marked done."""
    bad = (terminated & ~done).reshape(-1)  # [n]
    if bad.any():
        raise DatasetError(
            f"{DONE!r} must be True wherever {TERMINATED!r} is True (a terminal state ends the "
            f"episode), but {int(bad.sum())} rows are terminated and not done, the first at row "
            f"{_first_row(bad)}"
        )


def _first_row(mask: torch.Tensor) -> int:
    """Index of the first True entry along the first dim of a boolean ``mask``."""
    return int(mask.reshape(mask.shape[0], -1).any(dim=1).nonzero()[0, 0])


# --------------------------------------------------------------------------- storage


def save_dataset(td: TensorDictBase, path: str | os.PathLike[str]) -> Path:
    """Validate ``td`` and write it to the new folder ``path`` as a tensordict memory map.

    The dataset is written (and synced to disk) in a temporary folder beside ``path`` that is
    renamed to ``path`` only once complete, so an exception or a kill during the write never
    leaves a folder at ``path``. An exception removes the temporary folder; a kill may leave
    one behind (named ``.NAME.partial-XXXX``), which is never read by :func:`load_dataset` of
    ``path`` and may be deleted. What is written is the output of :func:`validate_dataset`.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        DatasetError: if ``td`` is not a valid dataset.
        FileExistsError: if ``path`` exists (datasets are never overwritten).
    """
    path = Path(path)
    dataset = validate_dataset(td)
    if path.exists():
        raise FileExistsError(f"{path} exists; save the dataset elsewhere or delete it first")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.partial-", dir=path.parent))
    try:
        dataset.memmap(prefix=tmp)
        _sync_tree(tmp)
        os.rename(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _sync_dir(path.parent)
    return path


def load_dataset(path: str | os.PathLike[str]) -> TensorDict:
    """Read a dataset written by :func:`save_dataset` into memory, validated.

    The returned TensorDict holds ordinary in-memory tensors (a copy of the memory map), so
    writing to it never changes the files.

    Raises:
        FileNotFoundError: if there is no folder at ``path``.
        DatasetError: if the folder is not a tensordict memory map or not a valid dataset.
    """
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"no dataset folder at {path}")
    if not (path / "meta.json").is_file():
        raise DatasetError(f"{path} is not a dataset written by save_dataset (it has no meta.json)")
    try:
        dataset = validate_dataset(TensorDict.load_memmap(path).clone())
    except DatasetError as err:
        raise DatasetError(f"{path}: {err}") from err
    return dataset


def _sync_tree(folder: Path) -> None:
    """fsync every file under ``folder`` and the folders themselves."""
    for root, _, files in os.walk(folder):
        for name in files:
            with open(Path(root) / name, "rb") as handle:
                os.fsync(handle.fileno())
        _sync_dir(Path(root))


def _sync_dir(folder: Path) -> None:
    """fsync a folder, so that the names in it (a rename) reach the disk."""
    handle = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(handle)
    finally:
        os.close(handle)


# --------------------------------------------------------------------------- conversion


def load_npz(path: str | os.PathLike[str]) -> TensorDict:
    """Read a dataset from a NumPy ``.npz`` of flat arrays, one row per transition.

    Arrays (``N`` rows each):

    - required: ``observation`` [N, obs_dim], ``action`` [N, act_dim], ``reward`` [N] or
      [N, 1], ``next_observation`` [N, obs_dim], ``terminated`` [N] or [N, 1] (bool or 0/1),
      ``episode`` [N] (integer ids);
    - optional: ``done`` and ``truncated``, [N] or [N, 1] (bool or 0/1).

    Conventions: ``reward``, ``terminated``, ``done`` and ``truncated`` of shape [N] are read
    as one value per transition and reshaped to [N, 1] (the shipped
    ``mountaincar_human_demos.npz`` stores them so). ``done`` is taken from the file if there;
    else it is ``terminated | truncated`` if ``truncated`` is there; else ``terminated`` or
    the last row of each episode (the last row holding its id: the rows of an episode must be
    contiguous and in time order; an episode split by other rows is refused). ``truncated``,
    when given, is kept as ``("next", "truncated")``. The result then goes through
    :func:`validate_dataset` (so float64 arrays become float32).

    Raises:
        FileNotFoundError: if there is no file at ``path``.
        DatasetError: for a file that is not an ``.npz`` archive, missing or unknown arrays,
            arrays of objects, strings or other non-numbers, arrays of different lengths (each
            named with its length), bad shapes, NaN or inf, and every problem
            :func:`validate_dataset` refuses; the message starts with ``path``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no .npz file at {path}")
    try:
        return validate_dataset(_dataset_from_arrays(_read_npz(path)))
    except DatasetError as err:
        raise DatasetError(f"{path}: {err}") from err


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    """The arrays of the archive at ``path``, refusing other files and object arrays."""
    try:
        loaded = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as err:  # not NumPy's format (numpy guesses pickle)
        raise DatasetError(f"not a NumPy .npz archive ({err})") from None
    if not isinstance(loaded, np.lib.npyio.NpzFile):
        raise DatasetError("holds a single array (a .npy file), not an .npz archive of named "
                           "arrays (save with np.savez(path, observation=..., ...))")
    with loaded as npz:
        arrays = {}
        for name in npz.files:
            try:
                arrays[name] = npz[name]
            except ValueError:  # numpy refuses object arrays without allow_pickle
                raise DatasetError(f"the array {name!r} holds Python objects (dtype object); "
                                   "store plain numeric arrays") from None
    return arrays


def mountaincar_human_demos(episodes: Sequence[int] | None = None) -> TensorDict:
    """The ten shipped human demonstrations of ``MountainCarContinuous`` (3,589 transitions,
    each episode reaching the goal), or the episodes with the given ids (0-9), in that order.
    """
    data = load_npz(HUMAN_DEMOS_PATH)
    if episodes is None:
        return data
    unknown = sorted(set(episodes) - set(data[EPISODE].unique().tolist()))
    if unknown or len(set(episodes)) != len(episodes):
        raise ValueError(f"episodes must be distinct ids in 0-9, got {list(episodes)}")
    return TensorDict.cat([data[data[EPISODE] == episode] for episode in episodes])


def demonstration_subset(size: int, index: int) -> list[int]:
    """The ids of the ``index``-th subset of ``size`` of the ten shipped demonstrations: all
    such subsets in one fixed random order, so indices 0, 1, ... (a recipe's seeds) draw
    distinct subsets, up to their number (10 singletons, 45 pairs), then wrap around.

    Raises:
        ValueError: if ``size`` is not in 1-10.
    """
    if not 1 <= size <= HUMAN_DEMOS_EPISODES:
        raise ValueError(f"size must be in 1-{HUMAN_DEMOS_EPISODES}, got {size}")
    subsets = list(itertools.combinations(range(HUMAN_DEMOS_EPISODES), size))
    order = torch.randperm(len(subsets), generator=torch.Generator().manual_seed(0))
    return list(subsets[int(order[index % len(subsets)])])


def _dataset_from_arrays(arrays: dict[str, np.ndarray]) -> TensorDict:
    """The dataset TensorDict of :func:`load_npz`'s arrays (before validation)."""
    missing = [name for name in NPZ_REQUIRED if name not in arrays]
    if missing:
        raise DatasetError(
            f"the arrays {missing} are missing (found {sorted(arrays)}; required "
            f"{list(NPZ_REQUIRED)}, optional {list(NPZ_OPTIONAL)})"
        )
    unknown = sorted(set(arrays) - set(NPZ_REQUIRED) - set(NPZ_OPTIONAL))
    if unknown:
        raise DatasetError(
            f"unknown arrays {unknown}; the loader reads only {list(NPZ_REQUIRED)} and "
            f"optionally {list(NPZ_OPTIONAL)}, so drop or rename them"
        )
    scalar = [name for name, array in arrays.items() if array.ndim == 0]
    if scalar:
        raise DatasetError(
            f"the arrays {scalar} are scalars; every array needs one row per transition"
        )
    lengths = {name: len(array) for name, array in arrays.items()}
    if len(set(lengths.values())) > 1:
        listed = ", ".join(f"{name} {length}" for name, length in lengths.items())
        raise DatasetError(f"the arrays have different lengths (rows): {listed}")
    if lengths["observation"] == 0:
        raise DatasetError("the arrays are empty (0 rows); a dataset needs at least one transition")
    if arrays["episode"].ndim != 1:
        raise DatasetError(
            f"the array 'episode' must have shape [N], got {list(arrays['episode'].shape)}"
        )
    not_numbers = {name: str(array.dtype) for name, array in arrays.items()
                   if array.dtype.kind not in "biufc"}
    if not_numbers:
        raise DatasetError(f"arrays of neither numbers nor booleans: {not_numbers}")
    tensors = {
        name: torch.from_numpy(np.ascontiguousarray(array)) for name, array in arrays.items()
    }
    per_row = {
        name: _one_column(name, tensors[name])
        for name in ("reward", "terminated", *NPZ_OPTIONAL)
        if name in tensors
    }
    terminated = _as_flag("terminated", per_row["terminated"])
    if "done" in per_row:
        done = per_row["done"]
    elif "truncated" in per_row:
        done = terminated | _as_flag("truncated", per_row["truncated"])
    else:
        episode = _as_episode(tensors["episode"])
        done = terminated | _last_row_of_each_episode(episode).unsqueeze(-1)
    next_entries = {
        "observation": tensors["next_observation"],
        "reward": per_row["reward"],
        "terminated": terminated,
        "done": done,
    }
    if "truncated" in per_row:
        next_entries["truncated"] = _as_flag("truncated", per_row["truncated"])
    return TensorDict(
        {
            "observation": tensors["observation"],
            "action": tensors["action"],
            "episode": tensors["episode"],
            "next": next_entries,
        },
        batch_size=[len(tensors["observation"])],
    )


def _one_column(name: str, value: torch.Tensor) -> torch.Tensor:
    """A per-transition array of shape [N] or [N, 1] as [N, 1]."""
    if value.ndim == 1:
        return value.unsqueeze(-1)  # [N, 1]
    if value.ndim == 2 and value.shape[1] == 1:
        return value
    raise DatasetError(f"the array {name!r} must have shape [N] or [N, 1], got {list(value.shape)}")


def _last_row_of_each_episode(episode: torch.Tensor) -> torch.Tensor:
    """[n] bool: True on the last row holding each episode id (``episode`` is [n]).

    Raises:
        DatasetError: if an episode's rows are not contiguous (its last row would not be
            where it ended).
    """
    changes = episode[1:] != episode[:-1]  # [n - 1]
    starts = torch.cat([torch.ones(1, dtype=torch.bool), changes])  # [n]
    if int(starts.sum()) != episode.unique().numel():
        started, times = episode[starts].unique(return_counts=True)
        split = started[times > 1].tolist()
        raise DatasetError(
            f"the rows of the episodes {split[:5]}{' ...' if len(split) > 5 else ''} are not "
            "contiguous, so where each one ends cannot be read from 'episode': sort the rows "
            "by episode (in time order within each), or store 'done' or 'truncated'")
    return torch.cat([changes, torch.ones(1, dtype=torch.bool)])  # [n] the row before a change


def dataset_from_rollout(td: TensorDictBase) -> TensorDict:
    """Flatten a TorchRL rollout ([T]) or batched rollout / collector batch ([B, T]).

    The rows are flattened in (b, t) order and only the entries of :data:`REQUIRED_KEYS` are
    kept. Episode ids are ``("collector", "traj_ids")`` where the batch has them (collector
    batches); otherwise they are counted from the done flags: each row b of a [B, T] batch is
    one stream of steps, and a new episode begins at t = 0 and after every done step, with ids
    0, 1, ... running over the streams in order. Where the batch has ``("collector", "mask")``
    (collectors with ``split_trajs=True`` pad trajectories), only the entries it marks valid
    are kept.

    Raises:
        DatasetError: if ``td`` is not [T] or [B, T], lacks an entry, or the result is not a
            valid dataset.
    """
    if not isinstance(td, TensorDictBase):
        raise DatasetError(f"a rollout is a TensorDict, got {type(td).__name__}")
    if td.batch_dims not in (1, 2):
        raise DatasetError(f"a rollout has batch size [T] or [B, T], got {list(td.batch_size)}")
    batch = td if td.batch_dims == 2 else td.unsqueeze(0)  # [B, T]
    source_keys = [key for key in REQUIRED_KEYS if key != EPISODE]
    missing = [key for key in source_keys if key not in batch.keys(include_nested=True)]
    if missing:
        raise DatasetError(f"the rollout lacks the entries {missing}")
    if TRAJ_IDS in batch.keys(include_nested=True):
        episode = batch.get(TRAJ_IDS)  # [B, T]
    else:
        done = batch.get(DONE)
        if list(done.shape) != [*batch.shape, 1]:
            raise DatasetError(
                f"{DONE!r} of a rollout of batch size {list(batch.shape)} must have shape "
                f"{[*batch.shape, 1]}, got {list(done.shape)}"
            )
        episode = _episode_ids_from_done(_as_flag(DONE, done).squeeze(-1))
    flat = batch.select(*source_keys).set(EPISODE, episode.to(torch.int64))
    if COLLECTOR_MASK in batch.keys(include_nested=True):
        flat = flat[batch.get(COLLECTOR_MASK)]  # [n_valid]
    return validate_dataset(flat.reshape(-1))


def _episode_ids_from_done(done: torch.Tensor) -> torch.Tensor:
    """[B, T] int64 episode ids of [B, T] streams, a new episode after every done step."""
    starts = torch.zeros_like(done, dtype=torch.int64)  # [B, T]
    starts[:, 1:] = done[:, :-1].to(torch.int64)
    within = starts.cumsum(dim=1)  # [B, T], 0 for the first episode of each stream
    per_stream = within[:, -1] + 1  # [B]
    offsets = per_stream.cumsum(dim=0) - per_stream  # [B]
    return within + offsets.unsqueeze(-1)  # [B, T]
