"""The conventions every `hilgw` command follows (issue #16): each --help shows its defaults and
examples, one spelling per idea, joints and poses typed 1-based, -v/-q, errors on stderr."""

import argparse
import logging
import os
import shlex

import pytest

from cli.help import EXAMPLES, shows_default, walk
from cli.main import build_parser, main
from gateway import console
from gateway.ops.supervisor import operator_log

#: Spellings of "how long" other than --seconds (a duration is --seconds everywhere).
OTHER_DURATION_SPELLINGS = {"--duration", "--duration-s", "--secs", "--time-s", "--run-s", "--for"}


@pytest.fixture(scope="module")
def parser():
    return build_parser()  # every command's module imported: the whole tree


@pytest.fixture
def quiet_level(monkeypatch):
    """Restore the `hilgw` logger's level and the environment that main() sets."""
    logger = logging.getLogger(console.LOGGER_NAME)
    before = logger.level
    monkeypatch.delenv(console.LEVEL_VARIABLE, raising=False)
    yield logger
    logger.setLevel(before)


def _options(parser):
    for path, sub in walk(parser):
        for action in sub._actions:
            yield path, sub, action


def test_the_walk_reaches_nested_commands(parser):
    paths = {path for path, _ in walk(parser)}
    for path in (("run",), ("config", "check"), ("campaign", "report"), ("emulate", "robot"), ("completion",)):
        assert path in paths


def test_every_help_shows_each_default(parser):
    missing = []
    for path, sub, action in _options(parser):
        if not shows_default(action):
            continue
        text = sub._get_formatter()._expand_help(action)
        shown = {str(action.default)}
        if isinstance(action.default, float):
            shown.add(f"{action.default:g}")  # a hand-written "(default 12)" for 12.0
        if isinstance(action.default, (tuple, list)):
            shown.add(",".join(map(str, action.default)))  # as typed: 1,2,3
        if "default" not in text or not any(value in text for value in shown):
            missing.append(f"hilgw {' '.join(path)} {action.option_strings or action.dest}: {text!r}")
    assert not missing, "\n".join(missing)
    for path, sub in walk(parser):
        sub.format_help()  # every page renders (no stray % in a help text)


def test_every_command_has_examples_that_parse(parser):
    paths = {path: sub for path, sub in walk(parser)}
    assert not [p for p in paths if "examples:" not in (paths[p].epilog or "")]
    assert not set(EXAMPLES) - set(paths), "examples of commands that do not exist"
    bad = []
    for path, lines in EXAMPLES.items():
        for command, _ in lines:
            words = shlex.split(command)
            words = words[: words.index(">")] if ">" in words else words
            assert words[0] == "hilgw" and tuple(words[1 : 1 + len(path)]) == path, command
            try:
                parser.parse_args(words[1:])
            except SystemExit:
                bad.append(command)
    assert not bad, bad


def test_one_spelling_for_a_duration(parser):
    names = {name for _, _, action in _options(parser) for name in action.option_strings}
    assert not names & OTHER_DURATION_SPELLINGS
    assert "--seconds" in names


def test_an_old_spelling_still_works_with_a_warning(capsys):
    from cli.main import _renamed

    assert _renamed(["run", "--config", "c.toml", "--duration-s", "5"]) == [
        "run",
        "--config",
        "c.toml",
        "--seconds",
        "5",
    ]
    assert _renamed(["run", "--duration-s=5"]) == ["run", "--seconds=5"]
    assert "--duration-s is deprecated, use --seconds" in capsys.readouterr().err
    assert _renamed(["stream", "--duration-s", "5"]) == ["stream", "--duration-s", "5"]  # only where it was spelled so


def test_every_old_spelling_names_a_current_option(parser):
    from cli.main import RENAMED_OPTIONS

    options = {path: {n for a in sub._actions for n in a.option_strings} for path, sub in walk(parser)}
    for path, renamed in RENAMED_OPTIONS.items():
        for old, new in renamed.items():
            assert new in options[path] and old not in options[path], (path, old, new)


def test_emulator_listen_is_host_port_and_the_old_url_form_warns(capsys):
    from sim_devices.e201_cli import parse_listen

    assert parse_listen("127.0.0.1:5201") == ("127.0.0.1", 5201)
    assert parse_listen("tcp://127.0.0.1:5201") == ("127.0.0.1", 5201)
    assert "tcp:// is deprecated, give HOST:PORT" in capsys.readouterr().err
    with pytest.raises(ValueError, match="expected HOST:PORT"):
        parse_listen("udp://x")


def _joint_and_pose_options(parser):
    for path, _, action in _options(parser):
        names = " ".join(action.option_strings)
        if action.nargs != 0 and any(word in names for word in ("joint", "pose", "gratings")):
            yield path, action


def test_joints_and_poses_typed_by_a_user_refuse_0(parser):
    found = {(path, action.option_strings[0]) for path, action in _joint_and_pose_options(parser)}
    assert (("stream",), "--joints") in found and (("campaign", "report"), "--pose") in found
    # Checked in the command itself (the value needs the trace or is a list with a default "").
    checked_later = {(("trace", "plot"), "--pose"), (("sim", "twin-check"), "--gratings")}
    for path, action in _joint_and_pose_options(parser):
        if (path, action.option_strings[0]) in checked_later:
            continue
        assert action.type not in (None, int, str), f"{path} {action.option_strings}: takes 0 unchecked"
        with pytest.raises((argparse.ArgumentTypeError, ValueError)):
            action.type("0")


@pytest.mark.parametrize(
    "argv, message",
    [
        (["stream", "--config", "nowhere.toml", "--joints", "0,1"], "joints count from 1"),
        (["campaign", "report", "--result", "v.json", "--pose", "0"], "poses count from 1"),
        (["trace", "plot", "traces", "--joint", "0"], "joints count from 1"),
        (["stream", "--config", "/nonexistent/cell.toml"], "config error"),
        (["config", "check", "/nonexistent/cell.toml"], "/nonexistent/cell.toml"),
        (["sim", "twin-check", "--gratings", "0"], "joints count from 1"),
    ],
)
def test_errors_go_to_stderr_and_nothing_to_stdout(argv, message, capsys, quiet_level):
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse refused the value
        code = exc.code
    out, err = capsys.readouterr()
    assert code == 2 and out == "" and message in err, (code, out, err)


@pytest.mark.parametrize(
    "argv, level",
    [
        (["-q", "config", "check", "/nonexistent/cell.toml"], logging.WARNING),
        (["config", "check", "-q", "/nonexistent/cell.toml"], logging.WARNING),  # after the command too
        (["-v", "config", "check", "/nonexistent/cell.toml"], logging.DEBUG),
        (["-v", "config", "check", "-q", "/nonexistent/cell.toml"], logging.WARNING),  # the last one given
        (["config", "check", "/nonexistent/cell.toml"], logging.INFO),
    ],
)
def test_quiet_and_verbose_set_the_level(argv, level, capsys, quiet_level):
    main(argv)
    assert console.level() == level
    assert os.environ[console.LEVEL_VARIABLE] == logging.getLevelName(level)  # for the processes it starts
    assert "error" in capsys.readouterr().err


def test_the_supervisor_log_hides_information_with_quiet(capsys, quiet_level):
    quiet_level.setLevel(logging.WARNING)  # hilgw -q
    operator_log("driver host e201-j1 restarted in 0.20 s")
    operator_log("config warning: rsi.correction_tag = 'AK' (from the robot)")
    console.debug("hidden")
    out, err = capsys.readouterr()
    assert out == "" and "hilgw: config warning: rsi.correction_tag" in err
    quiet_level.setLevel(logging.DEBUG)  # hilgw -v
    operator_log("loop process restarted in 0.30 s (pid 7), PASSIVE")
    console.debug("hilgw: processes: e201-j1 pid 5")
    out, _ = capsys.readouterr()
    assert out == "hilgw: loop process restarted in 0.30 s (pid 7), PASSIVE\nhilgw: processes: e201-j1 pid 5\n"


def test_unset_level_shows_information(capsys, quiet_level):
    quiet_level.setLevel(logging.NOTSET)  # a module run directly: no -v/-q given
    console.info("shown")
    console.debug("not shown")
    assert capsys.readouterr().out == "shown\n"


def test_completion_scripts_are_generated(capsys):
    pytest.importorskip("shtab", reason="shtab not installed in this venv (the lock has it: reinstall from it)")
    for shell, marker in (("bash", "complete"), ("zsh", "#compdef hilgw")):
        assert main(["completion", shell]) == 0
        script = capsys.readouterr().out
        assert marker in script and "--config" in script and "twin-check" in script
