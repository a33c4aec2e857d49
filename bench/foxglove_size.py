"""Size of Foxglove recordings of the running virtual rig: MB per minute, Foxglove-only against native.

    nice .venv/bin/python bench/foxglove_size.py [--seconds 120] [--target dev_01] [--solver hybrid]

Starts `mannequin up` on a copy of the virtual rig (its own rig name, pty and router port), submits one
job (`mannequin run TARGET`) so that the skin moves, records every message for --seconds with
`mannequin record` (native channels only: the same-run baseline), then writes that recording's Foxglove
channels with `mannequin export` at the defaults, at other cloud settings, and beside the native ones
(`--keep-native`, what `record --foxglove` writes). Prints MB per minute of each and the rate the
scanner's clouds actually came at (a loaded machine renders fewer than [scanner] rate_hz).
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from deploy.foxglove_export import DEFAULT_CLOUD_HZ, DEFAULT_CLOUD_POINTS  # noqa: E402
from deploy.recording import read_records  # noqa: E402
from shared.keys import Keys  # noqa: E402

MANNEQUIN = [sys.executable, "-m", "shared.cli"]
RIG_NAME = "foxsize"
READY_S = 300.0
MB = 1e6
SETTINGS = (  # (label, export arguments)
    (f"Foxglove only, defaults ({DEFAULT_CLOUD_HZ:g} Hz, {DEFAULT_CLOUD_POINTS} points)", []),
    ("Foxglove only, 2 Hz, 20000 points", ["--cloud-hz", "2", "--cloud-points", "20000"]),
    ("Foxglove only, every cloud and skin, all points", ["--cloud-hz", "0", "--cloud-points", "0"]),
    ("native + Foxglove at the defaults (record --foxglove)", ["--keep-native"]),
)


def machine() -> str:
    model = next((line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name")),
                 platform.processor())
    return f"{os.cpu_count()} CPUs ({model}), load average {os.getloadavg()[0]:.1f}"


def rig_copy(folder: Path) -> Path:
    """sim.toml under its own rig name, pty and router endpoint (the bundled data linked beside it)."""
    rigs = folder / "deploy" / "rigs"
    rigs.mkdir(parents=True)
    (folder / "data").symlink_to(ROOT / "data")
    text = (ROOT / "deploy" / "rigs" / "sim.toml").read_text()
    text = text.replace('name = "sim"', f'name = "{RIG_NAME}"', 1)
    text = text.replace('port = "/tmp/mannequin-sim/tty"', f'port = "{folder / "tty"}"', 1)
    text += f'\n[jobs]\nrun_dir = "{folder / "runs"}"\n'
    path = rigs / "rig.toml"
    path.write_text(text)
    return path


def wait_line(proc: subprocess.Popen, pattern: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    for line in proc.stdout:
        if re.search(pattern, line):
            return
        if time.monotonic() > deadline:
            break
    raise SystemExit(f"no {pattern!r} within {timeout_s:g} s")


def topic_sizes(path: Path) -> dict[str, tuple[int, int]]:
    """(messages, payload bytes) per topic of an MCAP file."""
    from mcap.reader import make_reader

    out: dict[str, tuple[int, int]] = {}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            n, size = out.get(channel.topic, (0, 0))
            out[channel.topic] = (n + 1, size + len(message.data))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--target", default="dev_01")
    ap.add_argument("--solver", default="hybrid", help="a solver of many actuations keeps the skin moving")
    args = ap.parse_args()
    print(machine(), flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        endpoint = f"tcp/127.0.0.1:{port}"
        rig = rig_copy(folder)
        up = subprocess.Popen(MANNEQUIN + ["up", "--rig", str(rig), "--endpoint", endpoint, "--log-dir",
                                           str(folder / "logs")], cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
        job = None
        try:
            wait_line(up, r"mannequin up: ready", READY_S)
            job = subprocess.Popen(MANNEQUIN + ["run", args.target, "--rig", str(rig), "--connect", endpoint,
                                                "--solver", args.solver], cwd=ROOT, stdout=subprocess.DEVNULL,
                                   stderr=subprocess.DEVNULL)
            native = folder / "native.mcap"
            subprocess.run(MANNEQUIN + ["record", str(native), "--rig", str(rig), "--connect", endpoint,
                                        "--duration", str(args.seconds)], cwd=ROOT, check=True,
                           stdout=subprocess.DEVNULL)
        finally:
            if job is not None:
                job.send_signal(signal.SIGINT)  # Ctrl-C: the run client cancels its job
                job.wait(60)
            up.terminate()
            up.wait(120)
        records = [r for r, _ in read_records(native)]
        span_s = (records[-1].log_time_ns - records[0].log_time_ns) / 1e9
        clouds = sum(r.key == Keys(RIG_NAME).scanner_cloud for r in records)
        print(f"recorded {span_s:.0f} s: {len(records)} messages, {clouds} clouds ({clouds / span_s:.1f} Hz)")
        rows = [("native (record, the baseline)", native.stat().st_size)]
        for i, (label, extra) in enumerate(SETTINGS):
            out = folder / f"export{i}.mcap"
            subprocess.run(MANNEQUIN + ["export", str(native), str(out), *extra], cwd=ROOT, check=True,
                           stdout=subprocess.DEVNULL)
            rows.append((label, out.stat().st_size))
        base = rows[0][1]
        minutes = span_s / 60
        print("| file | MB per minute | of native |\n| --- | --- | --- |")
        for label, size in rows:
            print(f"| {label} | {size / MB / minutes:.1f} | {size / base:.2f} |")
        print(f"\n{SETTINGS[0][0]}, per topic before compression:")
        per_topic = topic_sizes(folder / "export0.mcap")
        for topic, (n, size) in sorted(per_topic.items(), key=lambda kv: -kv[1][1]):
            print(f"  {topic}: {n / span_s:.2f} per s, {size / n / 1e3:.0f} kB each, {size / MB / minutes:.1f} MB/min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
