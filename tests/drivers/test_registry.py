import pytest

from drivers.options import ConfigError
from drivers.registry import driver_class


@pytest.mark.parametrize("bad", [[], {}, 3, None])
def test_a_type_that_is_not_a_name_is_a_config_error(bad):
    # A TOML list or table in `type` reached the backend lookup and raised TypeError.
    with pytest.raises(ConfigError, match="a driver type"):
        driver_class(bad)
