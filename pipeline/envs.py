"""Environments of oprl: one name in, a TorchRL env with a standard interface out.

:func:`make_env` builds dm_control tasks (``"dmc:DOMAIN/TASK"``), Gymnasium ids
(``"gym:ID"``) and environments added with :func:`register_env`, and wraps each in
the same transforms, so that every returned env has

- a float32, 1-D ``"observation"`` entry (all observation entries of the base env,
  flattened and concatenated in the order of its observation spec; the original
  entries are removed),
- a float32 ``"reward"`` of shape ``[1]`` (and a float32 action, where the base env
  takes another floating dtype),
- a ``"step_count"`` entry (:class:`~torchrl.envs.StepCounter`, which also
  truncates episodes when ``max_steps`` is given),
- an ``"episode_reward"`` entry (:class:`~torchrl.envs.RewardSum`).

:class:`DiscreteActions` turns a continuous box action space into a one-hot one,
for DQN-style learners.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TypeVar, overload

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, Composite, OneHot, TensorSpec, Unbounded
from torchrl.envs import (
    Compose,
    DMControlEnv,
    DTypeCastTransform,
    EnvBase,
    GymEnv,
    RewardSum,
    StepCounter,
    Transform,
    TransformedEnv,
)

from pipeline.errors import InputError

__all__ = [
    "KNOWN_ENVS",
    "DiscreteActions",
    "FlatObservation",
    "UnknownEnvironmentError",
    "known_envs",
    "make_env",
    "register_env",
    "unregister_env",
]

#: Names that :func:`make_env` is tested on. Any other dm_control suite task
#: (``"dmc:DOMAIN/TASK"``) or registered Gymnasium id (``"gym:ID"``) works too.
KNOWN_ENVS: tuple[str, ...] = (
    "dmc:cartpole/balance",
    "dmc:cartpole/swingup",
    "dmc:cartpole/swingup_sparse",
    "gym:Reacher-v5",
    "gym:Pusher-v5",
    "gym:Pendulum-v1",
    "gym:MountainCarContinuous-v0",
    "gym:Acrobot-v1",
)

OBSERVATION_KEY = "observation"
_PREFIXES = ("dmc:", "gym:")

EnvFactory = TypeVar("EnvFactory", bound=Callable[..., EnvBase])

# name -> factory, filled by register_env
_REGISTRY: dict[str, Callable[..., EnvBase]] = {}


class UnknownEnvironmentError(InputError):
    """Raised by :func:`make_env` for a name that neither a backend nor a registration knows."""


def episode_end_spec(shape: tuple[int, ...] = (), device: str | torch.device | None = None
                     ) -> Composite:
    """The done spec of an env of batch ``shape``: boolean ``done``, ``terminated`` and
    ``truncated`` entries ``[*shape, 1]``, as TorchRL's own envs have them."""
    return Composite(
        {key: Categorical(2, shape=(*shape, 1), dtype=torch.bool, device=device)
         for key in ("done", "terminated", "truncated")},
        shape=shape, device=device)


def seed_generator(generator: torch.Generator, seed: int | None) -> None:
    """Seed ``generator`` with ``seed``, or from the system's entropy for ``None`` (an env's
    ``_set_seed``)."""
    if seed is None:
        generator.seed()
    else:
        generator.manual_seed(seed)


def known_envs() -> list[str]:
    """Return the names of :data:`KNOWN_ENVS` followed by the registered names (sorted)."""
    return [*KNOWN_ENVS, *sorted(_REGISTRY)]


@overload
def register_env(name: str) -> Callable[[EnvFactory], EnvFactory]: ...
@overload
def register_env(name: str, factory: EnvFactory) -> EnvFactory: ...
def register_env(
    name: str, factory: EnvFactory | None = None
) -> EnvFactory | Callable[[EnvFactory], EnvFactory]:
    """Register a custom environment under ``name`` for :func:`make_env`.

    Works as a call, ``register_env("lqg", LQGEnv)``, or as a decorator on a class or
    function, ``@register_env("lqg")``. ``make_env(name, device=..., **kwargs)`` then
    calls ``factory(device=device, **kwargs)``, which must return a TorchRL
    :class:`~torchrl.envs.EnvBase`, and wraps it in the standard transforms. As the
    original observation entries are replaced by ``"observation"``, the env must keep
    its state itself (as Gymnasium and dm_control envs do) rather than read it back
    from the observations in the tensordict given to ``_step``.

    Raises:
        ValueError: if ``name`` is already registered or uses a backend prefix
            (``"dmc:"``, ``"gym:"``).
    """
    if factory is None:

        def decorator(factory: EnvFactory) -> EnvFactory:
            return register_env(name, factory)

        return decorator
    if name.startswith(_PREFIXES):
        raise ValueError(f"cannot register {name!r}: the prefixes {_PREFIXES} are reserved")
    if name in _REGISTRY:
        raise ValueError(f"environment {name!r} is already registered")
    _REGISTRY[name] = factory
    return factory


def unregister_env(name: str) -> None:
    """Remove a name added with :func:`register_env`; raises ``KeyError`` if it is not there."""
    if name not in _REGISTRY:
        raise KeyError(f"environment {name!r} is not registered")
    del _REGISTRY[name]


def make_env(
    name: str,
    *,
    seed: int | None = None,
    discrete_actions: int | None = None,
    max_steps: int | None = None,
    device: str = "cpu",
    **kwargs,
) -> TransformedEnv:
    """Build the environment ``name`` with oprl's standard interface (see the module doc).

    Args:
        name: ``"dmc:DOMAIN/TASK"`` (a dm_control suite task), ``"gym:ID"`` (a
            Gymnasium id) or a name added with :func:`register_env`.
        seed: if given, the env is seeded with ``env.set_seed(seed)``.
        discrete_actions: if given, the continuous box action space is replaced by a
            one-hot one of ``discrete_actions ** action_dim`` actions
            (:class:`DiscreteActions`).
        max_steps: if given, episodes are truncated after that many steps.
        device: the device of the env.
        **kwargs: passed on to :class:`~torchrl.envs.DMControlEnv`,
            :class:`~torchrl.envs.GymEnv` or the registered factory.

    Raises:
        UnknownEnvironmentError: if ``name`` is not known.
        ValueError: if ``discrete_actions`` is given for an env whose action space is
            not a continuous box, or the base env's reward does not have shape ``[1]``.
    """
    base = _make_base_env(name, device=device, **kwargs)
    env = TransformedEnv(base, _standard_transforms(base, max_steps=max_steps))
    if discrete_actions is not None:
        env.append_transform(DiscreteActions(discrete_actions))
        try:
            _ = env.full_action_spec  # builds the specs, so that a bad action space raises here
        except ValueError as err:
            raise ValueError(f"discrete_actions={discrete_actions} for {name!r}: {err}") from err
    if seed is not None:
        env.set_seed(seed)
    return env


def _make_base_env(name: str, *, device: str, **kwargs) -> EnvBase:
    """Build the untransformed env, after checking that ``name`` is known."""
    if name in _REGISTRY:
        return _REGISTRY[name](device=device, **kwargs)
    if name.startswith("dmc:"):
        domain, _, task = name.removeprefix("dmc:").partition("/")
        if (domain, task) not in _dmc_tasks():
            raise _unknown(name, f"dm_control.suite has no task {domain!r}/{task!r}")
        return DMControlEnv(domain, task, device=device, **kwargs)
    if name.startswith("gym:"):
        import gymnasium

        env_id = name.removeprefix("gym:")
        if env_id not in gymnasium.registry:
            raise _unknown(name, f"gymnasium.registry has no id {env_id!r}")
        return GymEnv(env_id, device=device, **kwargs)
    raise _unknown(name, "expected 'dmc:DOMAIN/TASK', 'gym:ID' or a registered name")


def _dmc_tasks() -> tuple[tuple[str, str], ...]:
    """All (domain, task) pairs of the dm_control suite."""
    # Imported here: importing dm_control.suite loads MuJoCo, which gym-only users skip.
    from dm_control import suite

    return suite.ALL_TASKS


def _unknown(name: str, reason: str) -> UnknownEnvironmentError:
    return UnknownEnvironmentError(
        f"unknown environment {name!r} ({reason}). Known environments: "
        f"{', '.join(known_envs())}. Any dm_control suite task works as 'dmc:DOMAIN/TASK' "
        "and any Gymnasium id as 'gym:ID'."
    )


def _standard_transforms(base: EnvBase, *, max_steps: int | None) -> Compose:
    """The transforms that give ``base`` oprl's standard interface."""
    transforms: list[Transform] = []
    batch_dims = base.batch_dims

    obs_spec = base.full_observation_spec
    obs_keys = list(obs_spec.keys(True, True))  # in spec order
    single = obs_spec.get(OBSERVATION_KEY, None) if obs_keys == [OBSERVATION_KEY] else None
    if single is None or single.dtype != torch.float32 or single.ndim != batch_dims + 1:
        transforms.append(FlatObservation(obs_keys))

    reward_spec = base.full_reward_spec[base.reward_key]
    if reward_spec.shape[batch_dims:] != (1,):
        raise ValueError(
            f"the reward of {type(base).__name__} must have shape [1] (after the batch dims), "
            f"got {tuple(reward_spec.shape[batch_dims:])}"
        )
    if reward_spec.dtype != torch.float32:
        transforms.append(
            DTypeCastTransform(
                reward_spec.dtype, torch.float32, in_keys=[base.reward_key], in_keys_inv=[]
            )
        )

    action_spec = base.full_action_spec[base.action_key]
    if action_spec.dtype.is_floating_point and action_spec.dtype != torch.float32:
        transforms.append(
            DTypeCastTransform(
                action_spec.dtype, torch.float32, in_keys=[], in_keys_inv=[base.action_key]
            )
        )

    transforms += [StepCounter(max_steps=max_steps), RewardSum()]
    return Compose(*transforms)


class FlatObservation(Transform):
    """Flatten observation entries and concatenate them, as float32, into ``"observation"``.

    Each entry's event dims (those after the batch dims) are flattened, so scalar and
    multi-dimensional entries are fine; the entries are concatenated in the order of
    ``in_keys`` and then removed.

    Args:
        in_keys: the observation entries, in concatenation order.
        out_key: where the flat float32 observation goes.
    """

    invertible = False

    def __init__(self, in_keys: list[NestedKey], out_key: NestedKey = OBSERVATION_KEY) -> None:
        if not in_keys:
            raise ValueError("FlatObservation needs at least one observation entry")
        super().__init__(in_keys=in_keys, out_keys=[out_key])

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        batch = next_tensordict.batch_size
        parts = [
            next_tensordict.get(key).reshape(*batch, -1).to(torch.float32)  # [*B, n_key]
            for key in self.in_keys
        ]
        next_tensordict.exclude(*self.in_keys, inplace=True)
        return next_tensordict.set(self.out_keys[0], torch.cat(parts, dim=-1))  # [*B, sum n_key]

    forward = _call

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = observation_spec.shape
        size = sum(math.prod(observation_spec[key].shape[len(batch) :]) for key in self.in_keys)
        device = observation_spec[self.in_keys[0]].device
        for key in self.in_keys:
            del observation_spec[key]
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*batch, size), dtype=torch.float32, device=device
        )
        return observation_spec


class DiscreteActions(Transform):
    """Discretise a continuous box action space into a one-hot one.

    Each of the ``d`` action dims takes ``num_values`` evenly spaced values from its
    low to its high bound, both included (``torch.linspace(low, high, num_values)``);
    the discrete actions are the product grid of these, ``num_values ** d`` in all,
    listed in :attr:`values` with the first dim varying slowest. The env then takes a
    one-hot action (:class:`~torchrl.data.OneHot` of ``num_values ** d``), which the
    inverse pass maps to the matching row of :attr:`values` before the parent env
    steps, so ``QValueActor(..., action_space="one_hot")`` and ``DQNLoss`` work as is.

    Args:
        num_values: values per action dim, at least 2.
        action_key: the action entry of the parent env.

    Raises:
        ValueError: (when the specs are built) if the parent's action is not a
            floating-point :class:`~torchrl.data.Bounded` spec with one event dim and
            finite bounds that are the same across the batch.
    """

    def __init__(self, num_values: int, action_key: NestedKey = "action") -> None:
        if num_values < 2:
            raise ValueError(f"num_values must be at least 2 (got {num_values})")
        super().__init__(in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.num_values = num_values
        self.register_buffer("_values", None, persistent=False)

    @property
    def values(self) -> torch.Tensor:
        """The continuous action of each discrete action, shape ``[num_values ** d, d]``."""
        if self._values is None:
            container = self.container
            if container is None:
                raise RuntimeError(
                    "DiscreteActions.values is only known once the transform is in an env"
                )
            _ = container.full_action_spec  # building the specs sets self._values
        return self._values

    def _inv_apply_transform(self, action: torch.Tensor) -> torch.Tensor:
        # action: one-hot [*B, n ** d] -> continuous [*B, d]
        return self.values[action.long().argmax(dim=-1)]

    def transform_action_spec(self, action_spec: Composite) -> Composite:
        key = self.in_keys_inv[0]
        self._values = self._grid(action_spec[key], batch_dims=action_spec.ndim)
        n_actions = self._values.shape[0]
        # int64, like the one-hot actions of QValueActor and GymEnv: OneHot.is_in is dtype-strict
        action_spec[key] = OneHot(
            n_actions,
            shape=(*action_spec.shape, n_actions),
            device=self._values.device,
            dtype=torch.long,
        )
        return action_spec

    def _grid(self, spec: TensorSpec, *, batch_dims: int) -> torch.Tensor:
        """The ``[num_values ** d, d]`` grid of continuous actions of a box ``spec``."""
        if not (isinstance(spec, Bounded) and spec.dtype.is_floating_point):
            raise ValueError(
                f"DiscreteActions needs a continuous box (Bounded) action spec, got {spec}"
            )
        if spec.ndim != batch_dims + 1:
            raise ValueError(
                f"DiscreteActions needs an action with one event dim, got shape {tuple(spec.shape)}"
            )
        dim = spec.shape[-1]
        low = spec.space.low.reshape(-1, dim)  # [prod(B), d]
        high = spec.space.high.reshape(-1, dim)  # [prod(B), d]
        if not ((low == low[0]).all() and (high == high[0]).all()):
            raise ValueError("DiscreteActions needs the same action bounds for every batch entry")
        low, high = low[0], high[0]  # [d]
        if not (low.isfinite().all() and high.isfinite().all()):
            raise ValueError(f"DiscreteActions needs finite action bounds, got [{low}, {high}]")
        axes = [  # d tensors [n]
            torch.linspace(lo, hi, self.num_values, dtype=spec.dtype, device=low.device)
            for lo, hi in zip(low, high, strict=True)
        ]
        mesh = torch.meshgrid(*axes, indexing="ij")  # d tensors [n] * d
        return torch.stack(mesh, dim=-1).reshape(-1, dim)  # [n ** d, d]

    def __repr__(self) -> str:
        key = self.in_keys_inv[0]
        return f"{type(self).__name__}(num_values={self.num_values}, action_key={key!r})"
