"""Where a running gateway says it runs: the runtime directory and its per-cell instance files.

`hilgw run` (the supervisor) writes one small JSON "instance" file per cell when it has
started, and removes it when it stops cleanly; `hilgw status`, `hilgw arm` and the others
find the gateway of a cell file through it. It names the shared-memory blocks (which
`hilgw metrics --status-block` used to need by hand) and the command socket.

The directory: `$RUNTIME_DIRECTORY` under systemd (RuntimeDirectory=hil-gateway, that is
/run/hil-gateway), else `$XDG_RUNTIME_DIR/hil-gateway`, else /tmp/hil-gateway-<uid>. It may be
shared by several gateways (two cells, test runs), so the files are keyed by the RSI port
and the cell file's resolved path, like the latched fault file (gateway/ops/fault_state.py).

A file whose supervisor pid is dead was left by a killed supervisor: `InstanceRecord.alive`
says so and `find_instance` reports it as stale; the next `hilgw run` of that cell replaces it.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

from control.atomic_file import write_text_atomic

FORMAT_NAME = "hilgw-instance"
FORMAT_VERSION = 1
INSTANCE_PREFIX = "instance-"


def runtime_dir(environ: Mapping[str, str] | None = None) -> Path:
    """The directory of instance files and command sockets (see module docstring).

    systemd lists several directories colon-separated; the first is used."""
    environ = os.environ if environ is None else environ
    runtime = environ.get("RUNTIME_DIRECTORY", "").split(":")[0]
    if runtime:
        return Path(runtime)
    xdg = environ.get("XDG_RUNTIME_DIR", "")
    return Path(xdg) / "hil-gateway" if xdg else Path(f"/tmp/hil-gateway-{os.getuid()}")


#: The systemd unit's RuntimeDirectory= (deploy/systemd/hil-gateway.service).
SERVICE_RUNTIME_DIR = Path("/run/hil-gateway")


def client_dirs(environ: Mapping[str, str] | None = None) -> list[Path]:
    """Where `hilgw status` and the commands look without --runtime-dir: this user's runtime
    directory, then the service's (an operator's shell has no $RUNTIME_DIRECTORY)."""
    own = runtime_dir(environ)
    return [own] if own == SERVICE_RUNTIME_DIR else [own, SERVICE_RUNTIME_DIR]


def instance_key(config_path: str | os.PathLike[str], port: int) -> str:
    """`<port>-<12 hex of the cell file's resolved path>`: one gateway per cell file and RSI port."""
    digest = hashlib.sha256(str(Path(config_path).resolve()).encode()).hexdigest()[:12]
    return f"{port}-{digest}"


def instance_path(directory: Path, config_path: str | os.PathLike[str], port: int) -> Path:
    return directory / f"{INSTANCE_PREFIX}{instance_key(config_path, port)}.json"


def socket_path(directory: Path, config_path: str | os.PathLike[str], port: int) -> Path:
    """The command socket of that gateway (short: AF_UNIX paths hold at most 107 bytes)."""
    return directory / f"cmd-{instance_key(config_path, port)}.sock"


@dataclass(frozen=True)
class Instance:
    """What the supervisor publishes about itself."""

    pid: int
    config_path: str  # resolved
    port: int  # the RSI port the loop listens on (--port or rsi.port)
    status_block: str  # shared-memory names
    sample_board: str
    counter_board: str
    command_socket: str  # path; "" when the supervisor could not open one
    started_utc: str
    version: str = ""


_FIELD_TYPES: dict[str, type] = {
    name: int if name in ("pid", "port") else str for name in Instance.__dataclass_fields__
}


@dataclass(frozen=True)
class InstanceRecord:
    path: Path
    instance: Instance

    @property
    def alive(self) -> bool:
        return pid_alive(self.instance.pid)


def pid_alive(pid: int) -> bool:
    """True while a process `pid` exists (also one of another user: EPERM)."""
    try:
        os.kill(pid, 0)
    except OSError as exc:
        return exc.errno == errno.EPERM
    return True


def utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def write_instance(path: Path, instance: Instance) -> None:
    """Atomically (readers never see half a file); readable by every local user: it holds only
    names, and the blocks and the socket have their own permissions."""
    path.parent.mkdir(mode=0o755, parents=True, exist_ok=True)
    document = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, **asdict(instance)}
    write_text_atomic(path, json.dumps(document, indent=2) + "\n", mode=0o644)
    os.chmod(path, 0o644)  # the service's UMask=0027 would leave operators unable to read it


def remove_instance(path: Path) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass


def read_instance(path: Path) -> Instance:
    """Raises ValueError naming the file when it is no instance file of this version."""
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"instance file {path} unreadable: {exc}") from exc
    if not isinstance(document, dict) or document.get("format") != FORMAT_NAME:
        raise ValueError(f"{path} is no {FORMAT_NAME} file")
    if document.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{path}: format_version {document.get('format_version')!r}, this hilgw reads {FORMAT_VERSION}"
        )
    fields: dict[str, Any] = {}
    for name, kind in _FIELD_TYPES.items():
        value = document.get(name)
        if not isinstance(value, kind) or isinstance(value, bool):
            raise ValueError(f"instance file {path}: {name} must be {kind.__name__}, got {value!r}")
        fields[name] = value
    return Instance(**fields)


def list_instances(directory: Path) -> list[InstanceRecord]:
    """Every readable instance file in `directory` (unreadable ones are skipped)."""
    records = []
    try:
        paths = sorted(directory.glob(f"{INSTANCE_PREFIX}*.json"))
    except OSError:
        return []
    for path in paths:
        try:
            records.append(InstanceRecord(path, read_instance(path)))
        except ValueError:
            continue
    return records


class NoRunningGateway(LookupError):
    """No live gateway matches; the message says what was looked for and where."""


_HINT = "is `hilgw run` running? under systemd see `systemctl status hil-gateway`"


def find_instance(
    directory: Path | Sequence[Path], config_path: str | None = None, port: int | None = None
) -> InstanceRecord:
    """The live gateway of `config_path` (and `port`, when several run from that file); without a
    cell file, the only gateway in `directory` (or in any of several). Raises NoRunningGateway
    saying why."""
    directories = [directory] if isinstance(directory, Path) else list(directory)
    wanted = str(Path(config_path).resolve()) if config_path else None
    records = [
        r
        for d in directories
        for r in list_instances(d)
        if (wanted is None or r.instance.config_path == wanted) and (port is None or r.instance.port == port)
    ]
    where = " or ".join(str(d) for d in directories)
    what = f"for {config_path}" + (f" on port {port}" if port is not None else "") if config_path else "at all"
    if not records:
        raise NoRunningGateway(f"no running gateway {what}: no instance file in {where}; {_HINT}")
    live = [r for r in records if r.alive]
    if not live:
        stale = records[0]
        raise NoRunningGateway(
            f"no running gateway {what}: {stale.path} is stale (supervisor pid {stale.instance.pid} is gone: "
            f"killed or crashed); {_HINT}"
        )
    if len(live) > 1:
        listing = ", ".join(f"{r.instance.config_path} port {r.instance.port}" for r in live)
        option = "--port" if config_path else "--config (and --port)"
        raise NoRunningGateway(f"several gateways run in {where} ({listing}): choose one with {option}")
    return live[0]
