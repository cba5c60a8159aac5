"""fusiondrive: offline safe reinforcement learning for autonomous driving (FUSION and baselines).

Importing the package registers ``fusiondrive/SafeDrive-v0`` with gymnasium (MetaDrive itself is
imported only when an env is made), so ``gymnasium.make("fusiondrive/SafeDrive-v0")`` works
after ``import fusiondrive``.
"""

__version__ = "0.1.0"

ENV_ID = "fusiondrive/SafeDrive-v0"


def _register_env() -> None:
    import gymnasium as gym

    if ENV_ID not in gym.registry:
        gym.register(
            id=ENV_ID, entry_point="fusiondrive.envs.safe_drive:SafeDriveEnv", disable_env_checker=True
        )


_register_env()
