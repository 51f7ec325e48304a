"""Hashed locks, the offline install from a wheelhouse, and the Makefile's venv rule (issue #16 item 8).

The wheelhouse test runs the real deploy/install.sh on a copy of the source tree whose runtime
lock names one package that exists nowhere but in a wheel this test makes, so the install can
only succeed from the wheelhouse directory. The package index, PIP_FIND_LINKS and the HTTP(S)
proxies all point at a local socket that counts connections: the offline install must make none.
"""

from __future__ import annotations

import base64
import hashlib
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import tomllib
import zipfile
from pathlib import Path

import pytest
from tests.support.paths import REPO_ROOT

REPO = REPO_ROOT
RUNTIME_LOCK = REPO / "requirements" / "runtime.lock"
DEV_LOCK = REPO / "requirements" / "dev.lock"
# The project's top-level packages (deploy/install.sh PACKAGES).
PACKAGES = ("rsi", "drivers", "control", "gateway", "sim_devices", "campaign", "sim", "cli")
PROBE_NAME = "hilgw_offline_probe"
PROBE_VERSION = "1.0"
# Any attempt to reach an index fails at once: nothing listens on port 9 (discard) here.
DEAD_INDEX = "http://127.0.0.1:9/simple"


def _normalize(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _locked(lock: Path) -> dict[str, tuple[str, list[str]]]:
    """{normalized name: (version, [sha256 hashes])} of a pip requirements file with hashes."""
    text = lock.read_text().replace("\\\n", " ")
    entries: dict[str, tuple[str, list[str]]] = {}
    for line in text.splitlines():
        line = line.split(" #", 1)[0].strip()
        if not line or line.startswith(("#", "-")):
            continue
        match = re.fullmatch(r"([A-Za-z0-9_.-]+)==(\S+)((?:\s+--hash=sha256:[0-9a-f]{64})*)\s*", line)
        assert match, f"{lock.name}: not an exact pin with hashes: {line!r}"
        entries[_normalize(match[1])] = (match[2], re.findall(r"sha256:([0-9a-f]{64})", match[3]))
    return entries


def _pins(requirements: list[str]) -> dict[str, str]:
    pins = {}
    for requirement in requirements:
        name, version = requirement.split("==")
        pins[_normalize(name)] = version
    return pins


PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]


# ---- the locks --------------------------------------------------------------------------------


def test_every_locked_package_is_pinned_with_hashes():
    for lock in (RUNTIME_LOCK, DEV_LOCK):
        entries = _locked(lock)
        assert entries, lock
        assert [name for name, (_, hashes) in entries.items() if not hashes] == [], lock


def test_runtime_lock_has_the_product_and_no_test_or_check_tools():
    runtime = _locked(RUNTIME_LOCK)
    for name, version in _pins(PYPROJECT["dependencies"]).items():
        assert runtime.get(name, ("missing",))[0] == version, name
    tools = _pins(PYPROJECT["optional-dependencies"]["test"] + PYPROJECT["optional-dependencies"]["check"])
    assert sorted(set(tools) & set(runtime)) == []
    # setuptools: install.sh builds the project without build isolation (nothing fetched).
    assert "setuptools" in runtime


def test_dev_lock_is_runtime_plus_the_tools_at_the_same_versions():
    runtime, dev = _locked(RUNTIME_LOCK), _locked(DEV_LOCK)
    assert {name: dev.get(name) for name in runtime} == runtime
    tools = _pins(PYPROJECT["optional-dependencies"]["test"] + PYPROJECT["optional-dependencies"]["check"])
    assert {name: dev[name][0] for name in tools} == tools


def test_install_paths_use_the_split_locks_with_require_hashes():
    makefile = (REPO / "Makefile").read_text()
    assert "--require-hashes -r requirements/dev.lock" in makefile
    assert re.search(r"^\$\(STAMP\): .*\$\(LOCKS\)", makefile, re.M) and "requirements/runtime.lock" in makefile
    install = (REPO / "deploy" / "install.sh").read_text()
    assert "LOCK=requirements/runtime.lock" in install and "dev.lock" not in install
    # The online install, the offline install and the wheelhouse download.
    assert len(re.findall(r"^ *\$PIP .*--require-hashes", install, re.M)) == 3
    assert not (REPO / "requirements.lock").exists()


# ---- the offline install ------------------------------------------------------------------------


def _make_probe_wheel(directory: Path, installed_from: str = "the wheelhouse") -> Path:
    """A minimal pure-Python wheel of a package that no index has."""
    directory.mkdir(parents=True, exist_ok=True)
    dist_info = f"{PROBE_NAME}-{PROBE_VERSION}.dist-info"
    files = {
        f"{PROBE_NAME}.py": f"INSTALLED_FROM = {installed_from!r}\n",
        f"{dist_info}/METADATA": f"Metadata-Version: 2.1\nName: {PROBE_NAME}\nVersion: {PROBE_VERSION}\n",
        f"{dist_info}/WHEEL": "Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\nTag: py3-none-any\n",
    }
    record = []
    for name, content in files.items():
        digest = base64.urlsafe_b64encode(hashlib.sha256(content.encode()).digest()).rstrip(b"=").decode()
        record.append(f"{name},sha256={digest},{len(content.encode())}")
    record.append(f"{dist_info}/RECORD,,")
    files[f"{dist_info}/RECORD"] = "\n".join(record) + "\n"
    wheel = directory / f"{PROBE_NAME}-{PROBE_VERSION}-py3-none-any.whl"
    with zipfile.ZipFile(wheel, "w") as archive:
        for name, content in files.items():
            archive.writestr(name, content)
    return wheel


def _copy_source_tree(destination: Path, runtime_lock: str) -> Path:
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for directory in (*PACKAGES, "deploy"):
        shutil.copytree(REPO / directory, destination / directory, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, destination / name)
    (destination / "requirements").mkdir()
    (destination / "requirements" / "runtime.lock").write_text(runtime_lock)
    return destination


def _install_sh(tree: Path, *args: str, env: dict[str, str]):
    command = ["sh", str(tree / "deploy" / "install.sh"), *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=300, env=env)


@pytest.fixture
def network_watch():
    """A local socket that accepts and counts connections (closing each at once): yields its URL
    and a function returning the count. Stopped with the test."""
    server = socket.create_server(("127.0.0.1", 0))
    server.settimeout(0.2)
    connections = []
    stop = threading.Event()

    def accept() -> None:
        while not stop.is_set():
            try:
                connection, _ = server.accept()
            except OSError:
                continue
            connections.append(connection.getsockname())
            connection.close()

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.getsockname()[1]}", lambda: len(connections)
    finally:
        stop.set()
        thread.join(timeout=5)
        server.close()


def _watched_env(url: str) -> dict[str, str]:
    """Every way pip could reach out, the index, extra find-links from the environment (as some
    machines set) and the proxies, leads to the watch socket."""
    proxies = {name: url for name in ("HTTP_PROXY", "HTTPS_PROXY", "http_proxy", "https_proxy", "ALL_PROXY")}
    env = _pip_env(PIP_INDEX_URL=f"{url}/simple", PIP_FIND_LINKS=f"{url}/links", **proxies)
    env.pop("NO_PROXY", None)
    env.pop("no_proxy", None)
    return env


def _pip_env(**extra: str) -> dict[str, str]:
    # No PYTHONPATH either: imports in the installed venv must resolve to the venv, not this tree.
    env = {key: value for key, value in os.environ.items() if not key.startswith("PIP_") and key != "PYTHONPATH"}
    env.update(PIP_INDEX_URL=DEAD_INDEX, PIP_RETRIES="0", PIP_TIMEOUT="2", PIP_NO_CACHE_DIR="1")
    env.update(extra)
    return env


@pytest.fixture(scope="module")
def probe_tree(tmp_path_factory):
    """A source tree whose runtime lock is the probe wheel alone, and a wheelhouse built from it."""
    work = tmp_path_factory.mktemp("offline")
    probe = _make_probe_wheel(work / "probe-source")
    lock = f"{PROBE_NAME}=={PROBE_VERSION} \\\n    --hash=sha256:{hashlib.sha256(probe.read_bytes()).hexdigest()}\n"
    tree = _copy_source_tree(work / "tree", lock)
    wheelhouse = work / "wheelhouse"
    # Built without an index too: the probe comes from a local directory, the project from the tree.
    build = _install_sh(
        tree,
        "--build-wheelhouse",
        str(wheelhouse),
        "--python",
        sys.executable,
        env=_pip_env(PIP_NO_INDEX="1", PIP_FIND_LINKS=str(probe.parent)),
    )
    assert build.returncode == 0, build.stdout + build.stderr
    return work, tree, wheelhouse


def test_wheelhouse_holds_the_locked_wheels_the_project_and_its_lock(probe_tree):
    _, tree, wheelhouse = probe_tree
    names = sorted(path.name for path in wheelhouse.iterdir())
    assert f"{PROBE_NAME}-{PROBE_VERSION}-py3-none-any.whl" in names
    assert [name for name in names if name.startswith("hil_gateway-")] == ["hil_gateway-0.1.0-py3-none-any.whl"]
    assert (wheelhouse / "runtime.lock").read_text() == (tree / "requirements" / "runtime.lock").read_text()
    assert (wheelhouse / "python-version").read_text().strip() == "%d.%d" % sys.version_info[:2]
    assert not (tree / "build").exists() and not list(tree.glob("*.egg-info"))  # built from a copy


def test_wheelhouse_that_does_not_match_the_tree_is_refused_before_installing(probe_tree, tmp_path):
    work, tree, wheelhouse = probe_tree
    other = tmp_path / "other-wheelhouse"
    shutil.copytree(wheelhouse, other)
    (other / "runtime.lock").write_text("# another lock\n")
    result = _install_sh(tree, "--wheelhouse", str(other), "--prefix", str(tmp_path / "p"), env=_pip_env())
    assert result.returncode == 2 and "another requirements/runtime.lock" in result.stderr
    shutil.copy2(wheelhouse / "runtime.lock", other / "runtime.lock")
    (other / "hil-gateway.source-sha256").write_text("0" * 64 + "\n")
    result = _install_sh(tree, "--wheelhouse", str(other), "--prefix", str(tmp_path / "p"), env=_pip_env())
    assert result.returncode == 2 and "built from other sources" in result.stderr
    assert not (tmp_path / "p").exists()


def test_build_wheelhouse_never_replaces_a_directory_that_is_no_wheelhouse(probe_tree, tmp_path):
    _, tree, _ = probe_tree
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "notes.txt").write_text("keep me")
    result = _install_sh(tree, "--build-wheelhouse", str(precious), "--python", sys.executable, env=_pip_env())
    assert result.returncode == 2 and "is no wheelhouse" in result.stderr
    assert (precious / "notes.txt").read_text() == "keep me"


@pytest.mark.timeout(300)
def test_offline_install_from_the_wheelhouse_with_the_index_disabled(probe_tree, network_watch):
    work, tree, wheelhouse = probe_tree
    watch_url, connection_count = network_watch
    prefix = work / "installed"
    probe_wheel = wheelhouse / f"{PROBE_NAME}-{PROBE_VERSION}-py3-none-any.whl"
    genuine = probe_wheel.read_bytes()
    args = ("--wheelhouse", str(wheelhouse), "--prefix", str(prefix), "--no-compile", "--python", sys.executable)
    # A wheel that is not the locked one (same name, other bytes) is refused by its hash.
    probe_wheel.write_bytes(_make_probe_wheel(work / "forged", installed_from="a forged wheel").read_bytes())
    try:
        forged = _install_sh(tree, *args, env=_watched_env(watch_url))
    finally:
        probe_wheel.write_bytes(genuine)
    assert forged.returncode != 0 and "hash" in (forged.stdout + forged.stderr).lower()
    assert (prefix / ".install-stamp").read_text().endswith(" sources none\n")  # the venv, nothing installed

    result = _install_sh(tree, *args, env=_watched_env(watch_url))
    assert result.returncode == 0, result.stdout + result.stderr
    assert "installed from the wheelhouse" in result.stdout and "a new venv" not in result.stdout
    assert connection_count() == 0  # neither the index nor a proxy was asked for anything
    venv_python = prefix / "venv" / "bin" / "python"
    probe = subprocess.run(
        [
            str(venv_python),
            "-c",
            f"import {PROBE_NAME}, gateway; print({PROBE_NAME}.INSTALLED_FROM); print(gateway.__file__)",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=work,
        env=_pip_env(),
    )
    assert probe.returncode == 0, probe.stderr
    installed_from, gateway_file = probe.stdout.splitlines()
    assert installed_from == "the wheelhouse"
    assert gateway_file.startswith(str(prefix / "venv"))
    version = subprocess.run([str(prefix / "bin" / "hilgw"), "--version"], capture_output=True, text=True, timeout=60)
    assert version.returncode == 0 and "0.1.0" in version.stdout + version.stderr
    # Only the lock and the project: no test tools in the production venv.
    listed = subprocess.run(
        [str(venv_python), "-m", "pip", "list", "--format=freeze", "--disable-pip-version-check"],
        capture_output=True,
        text=True,
        timeout=60,
    ).stdout
    assert "pytest" not in listed and f"{PROBE_NAME}=={PROBE_VERSION}" in listed


# ---- the Makefile's venv rule ----------------------------------------------------------------


def _makefile_tree(tmp_path: Path) -> Path:
    tree = tmp_path / "tree"
    tree.mkdir()
    for name in ("Makefile", "pyproject.toml"):
        shutil.copy2(REPO / name, tree / name)
    shutil.copytree(REPO / "requirements", tree / "requirements")
    return tree


def _fake_python(path: Path, venv_branch: str) -> str:
    """A python3 stand-in: the real interpreter, except for `-m venv`, which does venv_branch."""
    path.write_text(
        f'#!/bin/sh\nif [ "$1" = -m ] && [ "$2" = venv ]; then {venv_branch}; fi\nexec "{sys.executable}" "$@"\n'
    )
    path.chmod(0o755)
    return str(path)


def _make_setup(tree: Path, python: str) -> subprocess.CompletedProcess:
    env = _pip_env()
    return subprocess.run(
        ["make", "-C", str(tree), "setup", f"PYTHON={python}"], capture_output=True, text=True, timeout=120, env=env
    )


@pytest.mark.skipif(shutil.which("make") is None, reason="make not installed")
def test_make_setup_refuses_a_missing_or_old_python_and_names_the_option(tmp_path):
    tree = _makefile_tree(tmp_path)
    old = tmp_path / "python3.10"
    old.write_text("#!/bin/sh\nexit 1\n")  # what `python3.10 -c 'sys.exit(sys.version_info < (3, 11))'` does
    old.chmod(0o755)
    for python in (str(tmp_path / "no-such-python"), str(old)):
        result = _make_setup(tree, python)
        assert result.returncode != 0
        assert "older than Python 3.11" in result.stderr and "PYTHON=" in result.stderr and python in result.stderr
        assert not (tree / ".venv").exists()


@pytest.mark.skipif(shutil.which("make") is None, reason="make not installed")
def test_make_setup_leaves_no_half_venv_when_creating_it_fails(tmp_path):
    tree = _makefile_tree(tmp_path)
    # What a Debian python3 without python3-venv does: the directory and an interpreter, no pip.
    python = _fake_python(
        tmp_path / "python3",
        'mkdir -p "$3/bin"; ln -s "%s" "$3/bin/python"; echo ensurepip missing >&2; exit 1' % sys.executable,
    )
    result = _make_setup(tree, python)
    assert result.returncode != 0 and "apt-get install python3-venv" in result.stderr
    assert not (tree / ".venv").exists()


@pytest.mark.skipif(shutil.which("make") is None, reason="make not installed")
def test_make_setup_removes_the_new_venv_when_installing_fails(tmp_path):
    tree = _makefile_tree(tmp_path)
    # A venv made without pip: the install step (pip) then fails, offline and at once.
    python = _fake_python(tmp_path / "python3", f'exec "{sys.executable}" -m venv --without-pip "$3"')
    result = _make_setup(tree, python)
    assert result.returncode != 0 and "removed the new .venv" in result.stderr
    assert not (tree / ".venv").exists()
