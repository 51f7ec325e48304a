"""The [status] and [metrics] sections of the cell file."""

import pytest

from drivers.options import ConfigError
from gateway.config import load_config, parse_config

BASE = {"rsi": {"robot_ip": "192.168.1.1"}}


def test_defaults_keep_both_servers_off_and_commands_refused():
    config = parse_config(BASE)
    assert (config.status.enabled, config.status.allow_commands, config.status.port) == (False, False, 502)
    assert (config.metrics.enabled, config.metrics.listen, config.metrics.port) == (False, "127.0.0.1", 9810)


def test_example_cell_file_values():
    config = load_config("deploy/examples/cell.toml")
    assert config.status.listen == "10.0.0.10" and config.status.device_id == 1
    assert config.status.poll_ms == 50.0 and config.metrics.port == 9810


@pytest.mark.parametrize(
    "section, key, value, expected",
    [
        ("status", "device_id", 0, "status.device_id = 0"),
        ("status", "port", 70000, "status.port = 70000"),
        ("status", "allow_commands", "yes", "status.allow_commands = 'yes'"),
        ("metrics", "port", 0, "metrics.port = 0"),
    ],
)
def test_bad_values_name_the_key(section, key, value, expected):
    with pytest.raises(ConfigError) as error:
        parse_config({**BASE, section: {key: value}})
    assert str(error.value).startswith(expected)


def test_status_and_metrics_cannot_share_a_port():
    document = {**BASE, "status": {"enabled": True, "port": 9000}, "metrics": {"enabled": True, "port": 9000}}
    with pytest.raises(ConfigError, match="metrics.port"):
        parse_config(document)
