"""The loop's status block and command mailbox."""

from gateway.ipc.status_block import COUNTER_NAMES, N_BUCKETS, Command, StatusBlock, bucket_index


def test_write_read_round_trip_and_commands():
    block = StatusBlock.create()
    reader = StatusBlock.attach(block.name)
    try:
        assert reader.read() is None
        counters = list(range(len(COUNTER_NAMES)))
        joints = [(0.001 * i, -0.002 * i, 1000 * i, i) for i in range(6)]
        hist = [0] * N_BUCKETS
        hist[bucket_index(180_000)] = 7
        block.write(42, 4_208_155, 1, True, False, 0x2, 3, counters, joints, hist)
        status = reader.read()
        assert status.heartbeat == 42 and status.last_ipoc == 4_208_155 and status.state == 1
        assert status.armed and not status.settled and status.hold_reason == 2 and status.robot_delay == 3
        assert status.counters["packets"] == 0 and status.counters[COUNTER_NAMES[-1]] == len(COUNTER_NAMES) - 1
        assert status.joints[2].error_deg == 0.002 and status.joints[5].sample_flags == 5
        assert status.service_histogram[bucket_index(180_000)] == 7
        assert block.take_command() is Command.NONE
        reader.send_command(Command.ARM)
        assert block.take_command() is Command.ARM
        assert block.take_command() is Command.NONE
        reader.send_command(Command.DISARM)
        reader.send_command(Command.RESET)
        assert block.take_command() is Command.RESET  # only the newest counts
    finally:
        reader.close()
        block.close()


def test_buckets():
    assert bucket_index(0) == 0
    assert bucket_index(50_000) == 0 and bucket_index(51_000) == 1
    assert bucket_index(4_000_000) == 10
    assert bucket_index(10**9) == N_BUCKETS - 1
