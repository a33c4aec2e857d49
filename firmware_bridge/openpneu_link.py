"""The serial link of the rig's ``[serial] device``: our framed protocol, or the OpenPneu board's ASCII lines.

:class:`OpenPneuLink` is :class:`~firmware_bridge.transport.SerialLink` (same reader thread, reconnect
and counters) with :class:`~firmware_bridge.openpneu.OpenPneuCodec` as its encoder and decoder, plus the
watchdog the board lacks: a thread that turns every loop on the board off when the bridge's control
tick has sent no command within ``[safety] firmware_watchdog_ms``.
"""

from __future__ import annotations

import threading

from shared import priority
from shared.config import RigConfig

from .openpneu import OpenPneuCodec, Targets
from .transport import SerialLink, write_all

WATCHDOG_POLL_S = 0.01


class OpenPneuLink(SerialLink):
    """A self-reconnecting line link to an OpenPneu board; the bridge sends it :class:`Targets`."""

    board_pid = True  # the pressure loop runs on the board: the bridge sends targets, not duty

    def __init__(self, rig: RigConfig, realtime: bool = True):
        super().__init__(rig.serial, realtime)
        self.codec = OpenPneuCodec([c.channel for c in rig.chambers],
                                   [c.sensor.offset_counts for c in rig.chambers],
                                   [c.sensor.kpa_per_count for c in rig.chambers])
        self.decoder = self.encoder = self.codec
        self._watchdog_thread: threading.Thread | None = None

    @staticmethod
    def targets(duty, setpoint_kpa, active: bool) -> Targets:
        return Targets.from_bridge(duty, setpoint_kpa, active)

    def start(self) -> "OpenPneuLink":
        super().start()
        self._watchdog_thread = threading.Thread(target=self._watch, name="openpneu-watchdog", daemon=True)
        self._watchdog_thread.start()
        return self

    def stop(self) -> None:
        super().stop()
        if self._watchdog_thread is not None:
            self._watchdog_thread.join(2)

    def _watch(self) -> None:
        if self.realtime:
            priority.realtime()  # it stops the board when the loop is silent: it must not wait behind heavy work
        while not self._stop.wait(WATCHDOG_POLL_S):
            wire = self.codec.watchdog()
            if not wire:
                continue
            with self._write_lock:
                port = self._port
                if port is None:
                    continue
                try:
                    write_all(port, wire, self.cfg.write_timeout_s)
                except Exception as exc:  # the reader thread sees the same failure and reconnects
                    self.last_error = f"watchdog write failed: {exc}"

    def stats(self) -> dict:
        out = super().stats()
        c = self.codec
        out.update(device="openpneu", garbage_lines=c.stats.crc_errors, lost_replies=c.lost_replies,
                   dropped_polls=c.dropped_polls, echo_mismatches=c.echo_mismatches,
                   watchdog_trips=c.watchdog_trips, board_address=c.board_address)
        return out


def make_link(rig: RigConfig, realtime: bool = True) -> SerialLink:
    """The link for ``[serial] device``: ``mannequin`` (our firmware's frames) or ``openpneu``; ``realtime``:
    its threads ask for real-time priority, like the control loop."""
    if rig.serial.device == "openpneu":
        return OpenPneuLink(rig, realtime)
    return SerialLink(rig.serial, realtime)
