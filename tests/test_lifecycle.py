"""A job-owning client's stop (shared.lifecycle.OwnerStop): signals recorded, a closed reader reported, not raised."""

from __future__ import annotations

import io
import os
import signal

from shared.lifecycle import EXIT_OUTPUT_CLOSED, OwnerStop, ClosedSafeStream


def test_a_write_to_a_pipe_whose_reader_went_records_the_stop_and_does_not_raise():
    read_fd, write_fd = os.pipe()
    stop = OwnerStop()
    out = ClosedSafeStream(io.TextIOWrapper(os.fdopen(write_fd, "wb"), line_buffering=True), stop.output_closed)
    os.close(read_fd)
    out.write("a row\n")  # EPIPE (Python ignores SIGPIPE): reported, and the descriptor now points at /dev/null
    out.write("the next row\n")
    out.flush()
    assert stop.requested and stop.exit_code == EXIT_OUTPUT_CLOSED == 141 and stop.what() == "output closed"


def test_signals_only_record_the_first_reason_and_count_every_one():
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGHUP)}  # an earlier test's, maybe
    stop = OwnerStop().install()
    try:
        os.kill(os.getpid(), signal.SIGHUP)
        os.kill(os.getpid(), signal.SIGINT)
    finally:
        stop.uninstall()
    assert stop.requested and stop.signals == 2 and stop.exit_code == 128 + signal.SIGHUP and stop.what() == "SIGHUP"
    assert {sig: signal.getsignal(sig) for sig in before} == before  # the previous handlers are back
