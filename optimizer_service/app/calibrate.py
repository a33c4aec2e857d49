"""``mannequin calibrate``: fit the rig's skin model to the rig (the running rig over Zenoh, or a plant
in-process), validate on held-out actuations, keep the result beside the rig file."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Callable


from shared.cliargs import writable_folder
from shared.config import RIG_HELP, RigConfig, calibration_path
from shared.errors import MannequinError
from optimizer_service.calibration.fit import CalibrationError, GROUPS, VIF_LIMIT, design, fit, shots_from_run, split_runs
from optimizer_service.calibration.sequence import Cancelled, run_sequence
from optimizer_service.calibration.store import error_figure, save_shots, write_calibration

def rig_plant(rig: RigConfig, args, say: Callable[[str], None], should_stop: Callable[[], bool]):
    """The running rig over Zenoh (``mannequin up --rig R``) as a plant: a ``ServicePlant``, so each actuation
    is acknowledged, settled and scanned exactly like a job's. Refuses when the bridge or the scanner is absent,
    or when the optimizer is running a job (two drivers of one rig)."""
    from shared import messages as msg
    from shared.errors import PayloadError, ServiceUnavailable
    from shared.keys import Keys
    from shared.session import (ServiceAbsent, ServiceSession, query_until_routed, services_present,
                                zenoh_config_from_args)

    from optimizer_service.plants.service import ServicePlant, services_missing

    keys = Keys(rig.name)
    ss = ServiceSession("client-calibrate", keys, zenoh_config_from_args(args, rig))
    try:
        missing = services_missing(ss.session, keys, timeout_s=2.0)
        if missing:
            raise ServiceUnavailable(f"rig {rig.name!r}: service(s) not present: {', '.join(missing)} "
                                     f"(is `mannequin up --rig ...` running, is --connect right?)")
        try:  # a new session's first query may find no route yet: asked again, not taken for "no job"
            r = query_until_routed(ss.session, keys.optimizer_status, timeout_s=2.0,
                                   present=lambda: "optimizer" in services_present(ss.session, keys, 1.0))
        except ServiceAbsent:  # no optimizer: no job to collide with
            r = None
        job = {}
        if r is not None and r.ok is not None:
            try:
                job = msg.decode(r.ok.payload.to_bytes(), msg.ServiceStatus).info.get("job") or {}
            except PayloadError:
                pass
        if job.get("state") in ("queued", "running", "paused"):
            raise ServiceUnavailable(f"the optimizer is running job {job.get('job_id')} on rig {rig.name!r}: "
                                     "calibrate once it has ended (or cancel it)")
        plant = ServicePlant(rig, ss, on_wait=lambda why: say(why or "resumed"), should_stop=should_stop)
    except BaseException:
        ss.close()
        raise
    close = plant.close

    def close_all() -> None:
        close()
        ss.close()

    plant.close = close_all
    return plant


def calibrate_parser():
    import argparse

    from shared.cliargs import int_at_least
    from shared.config import DEFAULT_RIG
    from shared.session import add_zenoh_arguments

    p = argparse.ArgumentParser(
        prog="mannequin calibrate",
        description="Fit the rig's skin model to the rig (bounded least squares of model samples against measured "
                    "samples), validate it on held-out actuations and keep it beside the rig file as "
                    "<rig stem>.calibration.toml when it predicts them better. By default against the running rig "
                    "over Zenoh (mannequin up --rig FILE): each designed actuation is settled and scanned like a "
                    "job's, and the rig is vented at the end. Ctrl-C (SIGTERM, SIGHUP, the output closed) vents the "
                    "rig and leaves any existing calibration as it was (exit 128 + the signal: 130 for Ctrl-C).")
    p.add_argument("--rig", default=str(DEFAULT_RIG), help=RIG_HELP + ": the model to calibrate, and its limits")
    p.add_argument("--plant", default=None,
                   help="'zenoh' (the running rig, the default), 'sim' (in-process simulated rig, the default with "
                        "--plant-rig) or package.module:Class; none with only --from-runs")
    p.add_argument("--plant-rig", metavar="FILE", default=None,
                   help="sim plant: its physics, sensors and camera pose from this rig file")
    p.add_argument("--actuations", type=int_at_least(0), default=None,
                   help="designed actuations to fit on (default: 2k + 1 with a plant, 0 with only --from-runs)")
    p.add_argument("--holdout", type=int_at_least(1), default=None,
                   help="designed actuations held out for validation (default: max(2, actuations // 3))")
    p.add_argument("--from-runs", nargs="+", metavar="DIR", default=[], help="run folders of finished jobs to use")
    p.add_argument("--nodes", type=int_at_least(100), default=None,
                   help="skin mesh resolution of the calibrated model (default: the rig's)")
    p.add_argument("--no-footprints", action="store_true", help="do not fit the chambers' footprint shifts")
    p.add_argument("--max-evals", type=int_at_least(2), default=8, help="least-squares evaluations at most")
    p.add_argument("--no-drop", action="store_true",
                   help="fit the thickness and the opening pressure even when the conditioning check would leave them "
                        "at the model's value (their weak prior still bounds them)")
    p.add_argument("--seed", type=int_at_least(0), default=0, help="seed of the design and of the plant's noise")
    learned = p.add_mutually_exclusive_group()
    learned.add_argument("--correction", action="store_true",
                         help="also learn what the (calibrated) model still gets wrong from the same actuations "
                              "(optimizer_service/skinmodel/learned.py) and keep it beside the rig file as "
                              "<rig stem>.correction.npz when it predicts the held-out ones better; exit 0 when "
                              "either the parameters or the correction were adopted")
    learned.add_argument("--correction-only", action="store_true",
                         help="learn only the correction, on the model as it is (its calibration, if any): no "
                              "parameter fit. On the cable-net test plants, built differently from the model, the "
                              "correction alone predicted within a median 0.07 mm of both, for a seventh of the "
                              "calibration's CPU (docs/BENCHMARKS.md)")
    p.add_argument("--forget", action="store_true",
                   help="with --correction(-only): learn it from this sequence (and --from-runs) alone, not with the "
                        "actuations kept beside the correction from earlier calibrations and jobs (the rig was rebuilt)")
    add_zenoh_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    import sys

    from optimizer_service.plants.base import NO_REST, PlantError
    from optimizer_service.plants.loading import load_plant
    from shared.config import load_rig
    from shared.lifecycle import OwnerStop

    parser = calibrate_parser()
    args = parser.parse_args(argv)
    say = lambda s: print(f"mannequin calibrate: {s}", flush=True)  # noqa: E731
    untouched = "any existing calibration is left as it was"
    # set-up errors (bad arguments, a rig file that does not load, refused data) are exit 2, before any actuation
    try:
        rig = load_rig(args.rig, calibration=True)
        args.rig = str(Path(args.rig).expanduser().resolve())  # the files kept beside it are printed in full
        spec = args.plant or ("sim" if args.plant_rig else None)
        if args.plant_rig and spec != "sim":
            parser.error("--plant-rig is for the sim plant (an outside plant or the Zenoh rig brings its own physics)")
        if args.forget and not (args.correction or args.correction_only):
            parser.error("--forget is for the learned correction (--correction or --correction-only)")
        if args.correction_only and (args.nodes is not None or args.no_footprints or args.no_drop):
            parser.error("--nodes, --no-footprints and --no-drop are for the parameter fit, which --correction-only "
                         "leaves out")
        use_plant = spec is not None or not args.from_runs
        n_fit = args.actuations if args.actuations is not None else (2 * rig.k + 1 if use_plant else 0)
        if n_fit and not use_plant:
            use_plant = True
        spec = spec or "zenoh"
        n_held = args.holdout if args.holdout is not None else max(2, n_fit // 3)
        keep = calibration_path(args.rig)  # checked before the sequence: a calibration takes many actuations
        if why := writable_folder(keep.parent):
            raise MannequinError(f"--rig {args.rig}: the calibration is kept beside it as {keep}, but {why}; "
                                 "copy the rig file to a folder you can write")
        n_samples = rig.roi.n_samples
        fit_shots, held = [], []
        for d in args.from_runs:
            f, h = split_runs(shots_from_run(rig, d, n_samples))
            fit_shots += f
            held += h
            say(f"{d}: {len(f)} actuations to fit, {len(h)} held out")
        pressures = design(rig, n_fit + n_held, args.seed) if use_plant and n_fit else None
    except CalibrationError as exc:
        print(f"mannequin calibrate: refused: {exc} ({untouched})", file=sys.stderr)
        return 2
    except (MannequinError, ValueError, OSError) as exc:
        print(f"mannequin calibrate: {exc}", file=sys.stderr)
        return 2
    plant_name = ""
    # Ctrl-C, SIGTERM, SIGHUP or the output closed during the sequence: finish the wait, vent, exit 128 + n
    stop = OwnerStop().install()
    should_stop = lambda: stop.check_output() or stop.requested  # noqa: E731
    try:
        if pressures is not None:
            if spec == "zenoh":
                plant_name = f"rig {rig.name!r} over Zenoh"
                plant = rig_plant(rig, args, say, should_stop)
            else:
                options = {"seed": args.seed}
                if spec == "sim" and args.plant_rig:
                    options["plant_rig"] = load_rig(args.plant_rig)
                plant_name = spec + (f" ({Path(args.plant_rig).name})" if args.plant_rig else "")
                try:
                    plant = load_plant(spec, rig, **options)
                except PlantError as exc:  # a --plant that does not load is a bad argument: nothing was actuated
                    print(f"mannequin calibrate: {exc} ({untouched})", file=sys.stderr)
                    return 2
            say(f"designed sequence: {n_fit} actuations to fit, {n_held} held out, on {plant_name}")
            f, h, rest = run_sequence(rig, plant, pressures, n_fit, say, should_stop)
            fit_shots += f
            held += h
            if rest != NO_REST:
                say(f"sequence done: rig {rest}")
        # the fit only computes (the rig is at rest): a signal now simply ends it
        if stop.requested:
            raise KeyboardInterrupt
        stop.interrupt = True
        result = None
        if not args.correction_only:
            groups = tuple(g for g in GROUPS if not (g == "footprints" and args.no_footprints))
            result = fit(rig, fit_shots, held, nodes=args.nodes, groups=groups, max_nfev=args.max_evals,
                         plant=plant_name, runs=args.from_runs, progress=say,
                         vif_limit=math.inf if args.no_drop else VIF_LIMIT)
        adopted = result is not None and result.adopt
        if result is not None:
            report_fit(result, rig, args.rig, fit_shots, held, say)
            if adopted:  # what a stop from here on says
                untouched = f"the new calibration {calibration_path(args.rig)} stays"
        if args.correction or args.correction_only:
            import msgspec

            from optimizer_service.calibration.learned import learn_beside

            # the model it then plans on: the calibration just adopted, else the one it had
            model_rig = msgspec.structs.replace(rig, calibration=result.calibration) if adopted else rig
            try:
                adopted = learn_beside(model_rig, args.rig, fit_shots, held, plant=plant_name, progress=say,
                                       previous=not args.forget).adopt or adopted
            except (MannequinError, OSError) as exc:  # too little data, a file that cannot be written: the
                say(f"learned correction not learned: {exc}")  # parameters' outcome stands
    except (Cancelled, KeyboardInterrupt) as exc:
        rest = getattr(exc, "rest", "")
        print(f"mannequin calibrate: cancelled{': rig ' + rest if rest else ''}; {untouched}", file=sys.stderr)
        return stop.exit_code or 130
    except CalibrationError as exc:
        rest = getattr(exc, "rest", "")
        print(f"mannequin calibrate: refused: {exc}{'; rig ' + rest if rest else ''} ({untouched})", file=sys.stderr)
        return 2
    except (MannequinError, OSError) as exc:
        rest = getattr(exc, "rest", "")
        print(f"mannequin calibrate: failed: {exc}{'; rig ' + rest if rest else ''}; {untouched}", file=sys.stderr)
        return 1
    finally:
        stop.uninstall()
    return 0 if adopted else 1


def report_fit(result, rig: RigConfig, rig_path: str, fit_shots, held, say: Callable[[str], None]) -> None:
    """Print the fitted parameters, draw the error picture, and keep the calibration (and its shots) beside the
    rig file when it predicts the held-out actuations better than the model in use."""
    cal = result.calibration
    for name, x, s in zip(result.names, result.x, result.sigma):
        say(f"  {name:24s} {x:9.4f} ± {s:.4f}")
    if cal.dropped:
        say(f"left at the model's value (not identifiable from scans): {', '.join(cal.dropped)}")
    png = calibration_path(rig_path).with_suffix(".png")
    error_figure(result, rig, png)
    if result.adopt:
        path = write_calibration(rig_path, cal)
        save_shots(rig_path, fit_shots, held)  # a refit after a job starts from these
        say(f"held-out error {result.heldout_before_mm:.3f} → {result.heldout_after_mm:.3f} mm "
            f"({result.heldout_before_mm / max(result.heldout_after_mm, 1e-9):.1f}× lower); wrote {path} and {png} "
            f"({result.solves} model solves, {result.wall_s:.0f} s)")
    else:
        say(f"not adopted: held-out error {result.heldout_after_mm:.3f} mm is not below {result.heldout_current_mm:.3f} "
            f"mm of the model in use; {calibration_path(rig_path)} left as it was (picture: {png})")
