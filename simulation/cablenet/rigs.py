"""Plant rig files of the cable-net family: a model rig with ``physics = "cablenet"``, a variant seed and
the variant's pressure sensors (gain and offset against the model rig's calibration).

    python -m simulation.cablenet.rigs write deploy/rigs/plants 1 2 3    # deploy/rigs/plants/variant-N.toml

``variant_rig`` builds the same plant in memory (the benchmark draws its family that way).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import msgspec

from shared.config import DEFAULT_RIG, RigConfig, SensorCalibration

from .variant import NetVariant, draw_variant


def plant_sensor(model: SensorCalibration, gain: float, offset_kpa: float) -> SensorCalibration:
    """A sensor that reads ``gain · true + offset_kpa`` through the model's calibration (its inverse of
    ``optimizer_service.model.sensor_map``)."""
    return SensorCalibration(offset_counts=model.offset_counts + offset_kpa / model.kpa_per_count,
                             kpa_per_count=model.kpa_per_count / gain)


def variant_rig(base: RigConfig, seed: int) -> RigConfig:
    """The cable-net plant of ``seed`` built on ``base`` (its chambers, RoI, scanner), with the variant's sensors."""
    v = draw_variant(seed, base.k)
    chambers = list(base.chambers)
    if v.sensor_gain:
        chambers = [msgspec.structs.replace(c, sensor=plant_sensor(c.sensor, g, o))
                    for c, g, o in zip(base.chambers, v.sensor_gain, v.sensor_offset_kpa)]
    sim = msgspec.structs.replace(base.simulation, physics="cablenet", variant_seed=int(seed))
    return msgspec.structs.replace(base, chambers=chambers, simulation=sim, calibration=None)


def describe(v: NetVariant) -> list[str]:
    """Comment lines that say what a variant is."""
    lines = [f"E*t {v.stiffness_n_per_m:.0f} N/m, pre-stretch {v.prestretch_around:.3f} around / "
             f"{v.prestretch_up:.3f} up, fibre law beta {v.stiffening:+.2f}, bending x{v.bending_scale:.2f}, "
             f"thickness spread {v.thickness_uneven:.2f}",
             f"hold-down {v.hold_kpa:.2f} kPa (spread {v.hold_uneven:.2f}), bonded bands "
             f"{', '.join(f'{b * 1000:.0f}' for b in v.border_band_m)} mm (bottom, top, right, left), "
             f"{len(v.spots)} quilting spots, glued seams {list(v.seams_bonded)}",
             f"stacking {v.stacking!r}, footprints: " + "; ".join(
                 f"shift {f.shift_m[0] * 1000:+.0f},{f.shift_m[1] * 1000:+.0f} mm scale {f.scale[0]:.2f}x{f.scale[1]:.2f} "
                 f"{'polygon' if f.corner is None else f'superellipse {f.corner:.1f}'} edge {f.edge_m * 1000:.0f} mm"
                 for f in v.footprints)]
    if v.valve_gain:
        lines.append("valves (dead band kPa / exponent / gain): " + "; ".join(
            f"{d:.2f}/{e:.2f}/{g:.2f}" for d, e, g in zip(v.valve_deadband_kpa, v.valve_exponent, v.valve_gain)))
        lines.append(f"wiring {list(v.wiring)}, hysteresis " + ", ".join(f"{h:.2f}" for h in v.hysteresis_kpa)
                     + " kPa, drift " + ", ".join(f"{d:+.3f}" for d in v.drift))
    lines.extend(v.notes)
    return lines


def variant_rig_text(seed: int, base_path: Path = DEFAULT_RIG) -> str:
    """The TOML of the plant rig file of ``seed``: the base rig file with the variant's lines added."""
    from shared.config import load_rig

    base = load_rig(base_path)
    plant = variant_rig(base, seed)
    v = draw_variant(seed, base.k)
    text = re.sub(r"\A(#[^\n]*\n)+\n?", "", base_path.read_text())  # the base file's own header
    head = [f"# Test plant: cable-net variant {seed} (simulation/cablenet), driven through {base_path.name}.",
            f"#   mannequin solve TARGET --rig deploy/rigs/{base_path.name} --plant sim --plant-rig THIS_FILE",
            f"#   written by: python -m simulation.cablenet.rigs write deploy/rigs/plants {seed}"]
    head += [f"# {line}" for line in describe(v)]
    blocks = re.split(r"(?m)^(?=\[\[chambers\]\]|\[roi\])", text)
    out = []
    c = 0
    for b in blocks:
        out.append(b)
        if b.startswith("[[chambers]]"):
            s = plant.chambers[c].sensor
            g, o = (v.sensor_gain[c], v.sensor_offset_kpa[c]) if v.sensor_gain else (1.0, 0.0)
            out.append(f"[chambers.sensor]          # gain {g:.3f} and offset {o:+.2f} kPa against the model rig\n"
                       f"offset_counts = {s.offset_counts:.6f}\nkpa_per_count = {s.kpa_per_count:.14f}\n\n")
            c += 1
    body = "".join(out)
    body = re.sub(r'(?m)^description = .*$', f'description = "test plant: cable-net variant {seed}"', body, count=1)
    body = body.replace("[simulation]\n", f'[simulation]\nphysics = "cablenet"\nvariant_seed = {seed}\n', 1)
    return "\n".join(head) + "\n\n" + body


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m simulation.cablenet.rigs", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("write", help="write deploy/rigs/plants/variant-N.toml files")
    w.add_argument("folder", type=Path)
    w.add_argument("seeds", type=int, nargs="+")
    w.add_argument("--base", type=Path, default=DEFAULT_RIG)
    args = p.parse_args(argv)
    args.folder.mkdir(parents=True, exist_ok=True)
    for seed in args.seeds:
        path = args.folder / f"variant-{seed}.toml"
        path.write_text(variant_rig_text(seed, args.base))
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
