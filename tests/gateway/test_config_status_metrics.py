"""The [plc] (formerly [status]) and [metrics] sections of the cell file."""

import pytest

from drivers.options import ConfigError
from gateway.config import load_config, parse_config, parse_config_problems

BASE = {"rsi": {"robot_ip": "192.168.1.1"}}


def test_defaults_keep_both_servers_off_and_commands_refused():
    config = parse_config(BASE)
    assert (config.plc.enabled, config.plc.allow_commands, config.plc.port) == (False, False, 502)
    assert (config.metrics.enabled, config.metrics.listen, config.metrics.port) == (False, "127.0.0.1", 9810)
    assert config.warnings == ()


def test_example_cell_file_values():
    config = load_config("deploy/examples/cell.toml")
    assert config.plc.listen == "10.0.0.10" and config.plc.device_id == 1
    assert config.plc.poll_ms == 50.0 and config.metrics.port == 9810
    assert config.warnings == ()  # the shipped example uses the current name


@pytest.mark.parametrize(
    "section, key, value, expected",
    [
        ("plc", "device_id", 0, "plc.device_id = 0"),
        ("plc", "port", 70000, "plc.port = 70000"),
        ("plc", "allow_commands", "yes", "plc.allow_commands = 'yes'"),
        ("status", "port", 70000, "status.port = 70000"),  # the old name: keys named as written
        ("metrics", "port", 0, "metrics.port = 0"),
    ],
)
def test_bad_values_name_the_key(section, key, value, expected):
    with pytest.raises(ConfigError) as error:
        parse_config({**BASE, section: {key: value}})
    assert str(error.value).startswith(expected)


def test_plc_and_metrics_cannot_share_a_port():
    document = {**BASE, "plc": {"enabled": True, "port": 9000}, "metrics": {"enabled": True, "port": 9000}}
    with pytest.raises(ConfigError, match=r"metrics.port = 9000: expected a port other than plc.port \(9000\)"):
        parse_config(document)


def test_old_status_section_is_read_with_a_warning_to_rename_it():
    config, errors = parse_config_problems({**BASE, "status": {"enabled": True, "port": 1502}})
    assert errors == []
    assert (config.plc.enabled, config.plc.port) == (True, 1502)
    assert config.status is config.plc  # code that still says .status reads the same values
    [warning] = config.warnings
    assert (warning.key, warning.severity) == ("status", "warning")
    assert "rename [status] to [plc]" in warning.text()


def test_status_and_plc_sections_together_are_an_error():
    _, errors = parse_config_problems({**BASE, "status": {"port": 1502}, "plc": {"port": 1503}})
    assert [e.key for e in errors] == ["status"]
    assert "no [status] beside [plc]" in str(errors[0])
