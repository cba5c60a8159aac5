"""The env as the gymnasium ecosystem expects it (issue 11 item 13)."""

from __future__ import annotations

import warnings

import gymnasium
import pytest

import fusiondrive

pytestmark = pytest.mark.metadrive


def test_check_env_passes_and_a_second_env_supersedes_the_first() -> None:
    from gymnasium.utils.env_checker import check_env

    from fusiondrive.envs import EnvConfig

    assert fusiondrive.ENV_ID in gymnasium.registry
    env = gymnasium.make(fusiondrive.ENV_ID, config=EnvConfig(roads=("straight",), horizon=20))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # check_env builds more envs in this process
            check_env(env.unwrapped)
        # check_env made other envs, so this one gave up its engine and says so.
        with pytest.raises(RuntimeError, match="another SafeDriveEnv was created in this process"):
            env.unwrapped.reset(seed=0)
    finally:
        env.close()
