"""The two systems of NOPG's real-task recipes (thesis 5.3.4) that the baseline recipes share.

``TASK_ENVS[task]`` is ``(name for pipeline.envs.make_env, episode length: the time limit)``.
"""

from pipeline import cartpole, mountaincar

TASK_ENVS = {"cartpole": (cartpole.ENV_NAME, cartpole.EPISODE_STEPS),
             "mountaincar": (mountaincar.ENV_NAME, mountaincar.EPISODE_STEPS)}
