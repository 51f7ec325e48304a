import importlib


def test_top_level_packages_import() -> None:
    for name in ("gateway", "drivers", "control", "sim_devices"):
        assert importlib.import_module(name).__doc__
