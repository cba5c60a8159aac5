import numpy as np
import pytest

from fusiondrive.envs.drivers import DRIVER_LEVELS, DriverSpec, sample_driver
from fusiondrive.errors import UserError

RANGED = ("target_speed_kph", "acc_factor", "deacc_factor", "distance_wanted", "time_wanted", "action_noise")


@pytest.mark.parametrize("level", list(DRIVER_LEVELS))
def test_samples_stay_in_level_ranges(level):
    rng = np.random.default_rng(0)
    for _ in range(50):
        spec = sample_driver(level, rng)
        assert spec.level == level
        for name in RANGED:
            low, high = getattr(DRIVER_LEVELS[level], name)
            assert low <= getattr(spec, name) <= high


def test_sampling_is_reproducible_and_varies():
    a = [sample_driver("normal", np.random.default_rng(3)) for _ in range(2)]
    assert a[0] == a[1]
    rng = np.random.default_rng(3)
    assert sample_driver("normal", rng) != sample_driver("normal", rng)


def test_levels_cover_speeds_above_the_limit_and_order_by_aggressiveness():
    speeds = [
        DRIVER_LEVELS[level].target_speed_kph for level in ("cautious", "normal", "aggressive", "reckless")
    ]
    assert speeds[0][1] <= 40.0 and speeds[-1][0] > 40.0
    assert all(a[0] < b[0] for a, b in zip(speeds[:-1], speeds[1:], strict=True))


def test_unknown_level_is_a_user_error():
    with pytest.raises(UserError, match="cautious"):
        sample_driver("sunday", np.random.default_rng(0))


def test_spec_round_trip():
    spec = sample_driver("reckless", np.random.default_rng(1))
    assert DriverSpec.from_dict(spec.to_dict()) == spec
