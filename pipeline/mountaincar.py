"""The continuous mountain car of thesis section 5.3.4: Gymnasium's ``MountainCarContinuous-v0``.

Its human demonstrations load with :func:`pipeline.datasets.mountaincar_human_demos`; the
recipes evaluate on ``make_env(ENV_NAME)`` until the goal or the time limit.
"""

GYM_ID = "MountainCarContinuous-v0"
ENV_NAME = f"gym:{GYM_ID}"
EPISODE_STEPS = 999  # the environment's time limit
GOAL_REWARD = 100.0  # its reward on reaching the goal, before the action cost 0.1 a^2 per step
