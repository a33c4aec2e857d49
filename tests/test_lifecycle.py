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


def test_a_stop_set_by_signals_while_the_main_thread_waits_on_it_never_deadlocks(tmp_path):
    """threading.Event.set from a handler deadlocks when the signal lands inside the main thread's own
    Event.wait (the handler waits for the lock its thread holds): a service stuck like that never stopped
    on SIGTERM after its launcher was SIGKILLed. A child process, so a deadlock fails instead of hanging."""
    import subprocess
    import sys

    from tests.support import ROOT

    script = tmp_path / "signals.py"
    script.write_text(
        "import os, signal, threading, time\n"
        "from shared.lifecycle import stop_on_signals\n"
        "stop = stop_on_signals((signal.SIGUSR1,))\n"
        "done = threading.Event()\n"
        "def fire():\n"
        "    for _ in range(300):\n"
        "        os.kill(os.getpid(), signal.SIGUSR1)\n"
        "        time.sleep(0.002)\n"
        "    done.set()\n"
        "threading.Thread(target=fire, daemon=True).start()\n"
        "while not done.is_set():\n"
        "    stop.wait(0.0005)\n"
        "print('set', stop.is_set(), 'received', len(stop.received))\n")
    out = subprocess.run([sys.executable, str(script)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stdout[-500:] + out.stderr[-500:]
    said = out.stdout.split()  # signals sent close together may coalesce: at least one came, at most 300
    assert said[:2] == ["set", "True"] and 1 <= int(said[3]) <= 300, out.stdout
