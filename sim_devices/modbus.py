"""An emulated Modbus interface module for a BiSS readhead, on Modbus TCP or RTU (pymodbus server).

The module acquires the `Readhead` at `update_hz` and publishes the register map of
`drivers.modbus_map`. Run-time register updates go through `server.async_setValues`, the
only path that reaches the served data in pymodbus 3.16. The device is described with
`SimDevice`/`SimData`, and its access hook answers exception responses on request.

Faults (`ModbusFaults`, change at any time): exception responses, silence, slow replies,
a frozen module (registers stop updating), readhead timeout, CRC errors on the BiSS link;
readhead nE/nW through `readhead.status`.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import random
import threading
import time
from dataclasses import dataclass

from pymodbus.constants import ExcCodes
from pymodbus.framer import FramerType
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from drivers import modbus_map as regmap
from sim_devices.cli_options import add_readhead_arguments, readhead_from_args
from sim_devices.readhead import Readhead

logging.getLogger("pymodbus").setLevel(logging.CRITICAL)  # deprecation and per-request chatter


@dataclass
class ModbusFaults:
    """Module and link faults. Rates are probabilities per request / per acquisition."""

    exception_rate: float = 0.0  # answer with an exception response instead of the registers
    exception_code: int = 4  # 4 = server device failure, 6 = busy, 11 = gateway target failed
    silent: bool = False  # answer nothing
    slow_reply_ms: float = 0.0  # delay every answer
    frozen: bool = False  # the module stops acquiring: registers (and sequence) stay as they are
    readhead_timeout: bool = False  # status bit3: the readhead does not answer the module
    crc_error_rate: float = 0.0  # status bit2 + CRC-error count: the BiSS frame failed its CRC


class ModbusEmulator:
    """Serves the module on TCP (`tcp=(host, port)`) or RTU (`serial_port=path`)."""

    def __init__(
        self,
        readhead: Readhead,
        *,
        tcp: tuple[str, int] | None = None,
        serial_port: str | None = None,
        baudrate: int = 19200,
        device_id: int = 1,
        update_hz: float = 1000.0,
        word_order: str = "msw_first",
        faults: ModbusFaults | None = None,
        seed: int = 0,
    ) -> None:
        if (tcp is None) == (serial_port is None):
            raise ValueError("give exactly one of tcp=(host, port) or serial_port=path")
        if word_order not in regmap.WORD_ORDERS:
            raise ValueError(f"word_order {word_order!r}: expected one of {', '.join(regmap.WORD_ORDERS)}")
        self.readhead = readhead
        self.faults = faults or ModbusFaults()
        self.device_id = device_id
        self.word_order = word_order
        self.update_period_s = 1.0 / update_hz
        self._tcp = tcp
        self._serial_port = serial_port
        self._baudrate = baudrate
        self._rng = random.Random(seed)
        self._loop = asyncio.new_event_loop()
        self._thread: threading.Thread | None = None
        self._server: ModbusTcpServer | ModbusSerialServer | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._stop_future: asyncio.Future | None = None
        self.sequence = 0
        self.good_frames = 0
        self.crc_errors = 0
        self.requests = 0
        self.exceptions_sent = 0
        self.update_failures = 0
        self.tcp_address: tuple[str, int] | None = None

    # --- public ------------------------------------------------------------------------
    @property
    def url(self) -> str:
        """What a driver's `url` option should say."""
        if self.tcp_address is not None:
            return f"tcp://{self.tcp_address[0]}:{self.tcp_address[1]}"
        return self._serial_port or ""

    def start(self) -> ModbusEmulator:
        self._thread = threading.Thread(target=self._run, name="modbus-emulator", daemon=True)
        self._thread.start()
        if not self._ready.wait(10.0) or self._error is not None:
            self.close()
            raise OSError(f"modbus emulator did not start: {self._error}")
        return self

    def close(self) -> None:
        if self._thread is None:
            return
        if self._stop_future is not None:
            self._loop.call_soon_threadsafe(lambda: self._stop_future.done() or self._stop_future.set_result(None))
        self._thread.join(timeout=5.0)
        self._thread = None

    def __enter__(self) -> ModbusEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- the module --------------------------------------------------------------------
    def _device(self) -> SimDevice:
        p = self.readhead.params
        bits = [SimData(0, values=False, datatype=DataType.BITS)]
        holding = [
            SimData(
                regmap.HR_RESOLUTION_NM,
                values=[int(round(p.resolution_nm)), p.position_bits],
                datatype=DataType.REGISTERS,
            )
        ]
        inputs = [SimData(regmap.IR_POSITION, values=self._registers(), datatype=DataType.REGISTERS)]
        return SimDevice(self.device_id, simdata=(bits, list(bits), holding, inputs), action=self._on_access)

    def _registers(self) -> list[int]:
        """Acquire once and return IR 0..9."""
        faults = self.faults
        self.sequence = (self.sequence + 1) & 0xFFFF
        status = 0
        counts = 0
        if faults.readhead_timeout:
            status |= regmap.STATUS_READHEAD_TIMEOUT
        else:
            counts, error, warning = self.readhead.read()
            if faults.crc_error_rate and self._rng.random() < faults.crc_error_rate:
                self.crc_errors += 1
                status |= regmap.STATUS_CRC_ERROR
                counts = 0  # a module never forwards the position of a frame that failed its CRC
            else:
                self.good_frames += 1
                status |= (regmap.STATUS_ERROR if error else 0) | (regmap.STATUS_WARNING if warning else 0)
        reading = regmap.ModuleReading(counts, status, self.sequence, self.good_frames, self.crc_errors)
        return regmap.encode_input_registers(reading, self.word_order)

    async def _on_access(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        current_registers: list[int],
        set_values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        if set_values is not None and function_code == regmap.FC_READ_INPUT:
            return None  # our own acquisition (async_setValues) passes through this hook too
        self.requests += 1
        faults = self.faults
        if faults.slow_reply_ms > 0:
            await asyncio.sleep(faults.slow_reply_ms / 1000.0)
        if faults.exception_rate and self._rng.random() < faults.exception_rate:
            self.exceptions_sent += 1
            return ExcCodes(faults.exception_code)
        return None

    def _trace_packet(self, sending: bool, data: bytes) -> bytes:
        if sending and self.faults.silent:
            return b""  # nothing goes on the wire
        return data

    async def _acquire_forever(self, server: ModbusTcpServer | ModbusSerialServer) -> None:
        next_s = time.monotonic()
        while True:
            if not self.faults.frozen:
                try:
                    await server.async_setValues(
                        self.device_id, regmap.FC_READ_INPUT, regmap.IR_POSITION, self._registers()
                    )
                except TypeError:
                    self.update_failures += 1  # refused update: keep the module's clock running
            next_s += self.update_period_s
            delay_s = next_s - time.monotonic()
            if delay_s < -10 * self.update_period_s:
                # Far behind (this process was starved): skip the missed acquisition slots and
                # let IR 5 count them, as a module acquiring on a hardware timer would, so the
                # sequence keeps numbering slots of the module's clock.
                missed = int(-delay_s // self.update_period_s)
                next_s += missed * self.update_period_s
                self.sequence = (self.sequence + missed) & 0xFFFF
                delay_s = next_s - time.monotonic()
            await asyncio.sleep(max(delay_s, 0.0))

    async def _main(self) -> None:
        if self._tcp is not None:
            server: ModbusTcpServer | ModbusSerialServer = ModbusTcpServer(
                self._device(), address=self._tcp, trace_packet=self._trace_packet
            )
        else:
            server = ModbusSerialServer(
                self._device(),
                framer=FramerType.RTU,
                port=self._serial_port or "",
                baudrate=self._baudrate,
                trace_packet=self._trace_packet,
            )
        self._server = server
        await server.serve_forever(background=True)
        if self._tcp is not None:
            self.tcp_address = server.transport.sockets[0].getsockname()[:2]  # type: ignore[union-attr]
        self._stop_future = self._loop.create_future()
        acquiring = asyncio.ensure_future(self._acquire_forever(server))
        self._ready.set()
        try:
            await self._stop_future
        finally:
            acquiring.cancel()
            await server.shutdown()

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main())
        except BaseException as exc:  # noqa: BLE001 - reported to start() or lost with the thread
            self._error = exc
        finally:
            self._ready.set()
            self._loop.close()


# --- CLI ------------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `hilgw emulate modbus`."""
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--listen", default="127.0.0.1:5020", help="HOST:PORT for Modbus TCP")
    where.add_argument("--serial", default="", help="serial port (or pty) for Modbus RTU")
    where.add_argument("--pty", action="store_true", help="Modbus RTU on a fresh pty pair; prints the driver's end")
    parser.add_argument("--baudrate", type=int, default=19200)
    parser.add_argument("--device-id", type=int, default=1)
    parser.add_argument("--rate-hz", type=float, default=1000.0, help="module acquisitions per second")
    parser.add_argument("--word-order", choices=regmap.WORD_ORDERS, default="msw_first")
    add_readhead_arguments(parser)
    faults = parser.add_argument_group("faults")
    faults.add_argument("--exception-rate", type=float, default=0.0)
    faults.add_argument("--exception-code", type=int, default=4)
    faults.add_argument("--slow-reply-ms", type=float, default=0.0)
    faults.add_argument("--crc-error-rate", type=float, default=0.0)


def run(args: argparse.Namespace) -> int:
    """`hilgw emulate modbus`: serve until interrupted."""
    from sim_devices.canhub import parse_host_port
    from sim_devices.ptypair import PtyPair

    faults = ModbusFaults(
        exception_rate=args.exception_rate,
        exception_code=args.exception_code,
        slow_reply_ms=args.slow_reply_ms,
        crc_error_rate=args.crc_error_rate,
    )
    pty = None
    kwargs: dict = {}
    try:
        if args.pty:
            pty = PtyPair().start()
            kwargs["serial_port"] = pty.a_path
        elif args.serial:
            kwargs["serial_port"] = args.serial
        else:
            kwargs["tcp"] = parse_host_port(args.listen)
        emulator = ModbusEmulator(
            readhead_from_args(args),
            baudrate=args.baudrate,
            device_id=args.device_id,
            update_hz=args.rate_hz,
            word_order=args.word_order,
            faults=faults,
            **kwargs,
        ).start()
    except (OSError, ValueError) as exc:
        print(f"emulate modbus: {exc}")
        if pty is not None:
            pty.close()
        return 1
    where = pty.b_path if pty is not None else emulator.url
    print(f"modbus device {args.device_id} listening on {where}", flush=True)
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        emulator.close()
        if pty is not None:
            pty.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim_devices.modbus", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
