"""The cart-pole stabilisation data of the thesis (section 5.3.4), on ``dmc:cartpole/balance``.

The thesis collects its cart-pole datasets "using a uniform policy starting from the upright
position until the end of the episode, which occurs when the absolute value of the angle
surpasses 3 deg". Here the system is dm_control's ``cartpole/balance`` (its reset puts the
pole near upright; its reward, in [0, 1] per step, rewards an upright, centred, slow pole and
small forces), the same task ``make_env(ENV_NAME)`` evaluates on for 1000 steps.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDict

from pipeline.datasets import validate_dataset
from pipeline.envs import make_env

ENV_NAME = "dmc:cartpole/balance"
EPISODE_STEPS = 1000  # dm_control's time limit of the task (10 s at 0.01 s per step)
RAIL_LIMIT = 1.8  # the slider joint's range in dm_control's cartpole.xml
# the recipes' data start the cart in +-DATA_CART_RANGE (recipes/nopg_cartpole.py says why)
DATA_CART_RANGE = 0.5
INITIAL_STATES_SEED_OFFSET = 1_000_003  # mu_0's seed, from the run's (reset_observations)
DATA_RESETS_SEED_OFFSET = 2_000_003  # the data's dm_control resets (cartpole_random_agent)


def pole_angle(observation: np.ndarray) -> float:
    """The pole's angle from upright (rad) of a flat observation
    ``(cart x, cos angle, sin angle, cart velocity, angular velocity)``."""
    return math.atan2(float(observation[2]), float(observation[1]))


def cartpole_random_agent(num_samples: int, *, seed: int,
                          max_angle_deg: float = 3.0, cart_range: float = 0.0) -> TensorDict:
    """``num_samples`` transitions of a uniform random force in [-1, 1] from dm_control's
    near-upright resets, each episode cut after the first step whose pole angle exceeds
    ``max_angle_deg`` (or at the task's time limit).

    With ``cart_range > 0`` each episode starts at rest with the pole exactly upright and the
    cart uniformly in ``[-cart_range, cart_range]``, instead of dm_control's reset (cart in
    ``[-0.1, 0.1]``, a small random pole angle and velocities: placing the cart inside
    ``physics.reset_context()`` resets the rest of the state), so that the data show the
    reward's fall with the cart's distance from the centre.

    dm_control's resets are drawn with ``seed + DATA_RESETS_SEED_OFFSET``: with ``seed`` itself
    they would be the very states ``evaluate_policy(..., seed=seed)`` starts its episodes from
    (``make_env``'s environment draws the same stream). ``seed`` draws the forces and the cart
    positions.

    Observations are ``make_env(ENV_NAME)``'s (cart position, cos and sin of the pole angle,
    then the two velocities; float32). The cut is recorded as ``terminated``: the data stop
    there as the thesis's episodes end there, and an offline learner must read leaving the
    band as losing the reward to come, not bootstrap from states the data never visit
    (with bootstrapping, every state of the band looks alike to NOPG and its gradient
    vanishes). ``done`` marks each episode's last row: a cut, the time limit, or the end of
    the data where the sample budget runs out.

    Raises:
        ValueError: if ``num_samples`` < 2, ``max_angle_deg`` <= 0 or ``cart_range`` is
            outside ``[0, 1.8)`` (the rail's limits).
    """
    from dm_control import suite  # imported here: dm_control takes a while to import

    if num_samples < 2:
        raise ValueError(f"num_samples must be >= 2, got {num_samples}")
    if max_angle_deg <= 0:
        raise ValueError(f"max_angle_deg must be > 0, got {max_angle_deg}")
    if not 0 <= cart_range < RAIL_LIMIT:
        raise ValueError(f"cart_range must be in [0, {RAIL_LIMIT}), got {cart_range}")
    env = suite.load("cartpole", "balance",
                     task_kwargs={"random": seed + DATA_RESETS_SEED_OFFSET})
    rng = np.random.default_rng(seed)
    max_angle = math.radians(max_angle_deg)
    observations: list[np.ndarray] = []
    actions, next_observations, rewards, episodes = [], [], [], []
    terminated, done = [], []
    episode = 0
    while len(observations) < num_samples:
        time_step = env.reset()
        if cart_range > 0:
            with env.physics.reset_context():
                env.physics.named.data.qpos["slider"] = rng.uniform(-cart_range, cart_range)
            time_step = time_step._replace(observation=env.task.get_observation(env.physics))
        observation = _flat(time_step.observation)
        while len(observations) < num_samples:
            action = rng.uniform(-1.0, 1.0, size=1)
            time_step = env.step(action)
            next_observation = _flat(time_step.observation)
            observations.append(observation)
            actions.append(action)
            next_observations.append(next_observation)
            rewards.append(time_step.reward)
            episodes.append(episode)
            fell = abs(pole_angle(next_observation)) > max_angle
            terminated.append(fell)
            done.append(fell or time_step.last())
            if done[-1]:
                break
            observation = next_observation
        episode += 1
    done[-1] = True
    n = len(observations)
    return validate_dataset(TensorDict({
        "observation": torch.as_tensor(np.stack(observations)),  # [n, 5]
        "action": torch.as_tensor(np.stack(actions)),  # [n, 1]
        "episode": torch.as_tensor(episodes, dtype=torch.long),  # [n]
        "next": {
            "observation": torch.as_tensor(np.stack(next_observations)),  # [n, 5]
            "reward": torch.as_tensor(rewards, dtype=torch.float32).unsqueeze(-1),  # [n, 1]
            "terminated": torch.as_tensor(terminated).unsqueeze(-1),
            "done": torch.as_tensor(done).unsqueeze(-1),
        },
    }, batch_size=[n]))


def reset_observations(count: int, seed: int) -> torch.Tensor:
    """``[count, 5]`` observations of the task's own (near-upright) reset: the initial-state
    distribution mu_0 of NOPG for a run with ``seed``.

    They are drawn by ``make_env``'s environment seeded with ``seed +
    INITIAL_STATES_SEED_OFFSET``, not ``seed``: ``evaluate_policy(..., seed=seed)`` starts its
    episodes from the resets of ``seed``, and NOPG must not be optimised on the very states
    it is evaluated from.
    """
    env = make_env(ENV_NAME)
    env.set_seed(seed + INITIAL_STATES_SEED_OFFSET)
    states = torch.stack([env.reset()["observation"] for _ in range(count)])
    env.close()
    return states


def _flat(observation: dict[str, np.ndarray]) -> np.ndarray:
    """dm_control's ``position`` [3] then ``velocity`` [2], as ``make_env`` concatenates them."""
    return np.concatenate([observation["position"], observation["velocity"]])
