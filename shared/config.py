"""Typed rig configuration: a TOML file decoded into validated msgspec Structs.

Every parameter has a type, a default, a one-line description and its constraints; unknown keys are
errors (a typo in a rig file must not become a silent default). :func:`load_rig` raises one
:class:`ConfigError` that names the file, the key and what is wrong.

Relative paths inside a rig file are relative to the folder of that file (see :meth:`RigConfig.resolve`).
"""

from __future__ import annotations

import copy
import math
import re
from pathlib import Path
from typing import Annotated, Literal

import msgspec
import numpy as np
import platformdirs

from .errors import ConfigError
from .keys import check_rig_name
from .registry import DEFAULT_PHYSICS, DEFAULT_SOLVER, DEVICES, PHYSICS, PHYSICS_INFO, SOLVERS

PROJECT_ROOT = Path(__file__).resolve().parent.parent
RIGS_DIR = PROJECT_ROOT / "deploy" / "rigs"
DEFAULT_RIG = RIGS_DIR / "sim.toml"
# every command's --rig help: the default as the path it is (a relative one reads as relative to where you are)
RIG_HELP = f"rig file (default: the virtual rig, {DEFAULT_RIG})"
RUN_DIR_HELP = ("empty: the per-user data folder (~/.local/share/mannequin/runs on Linux, under $XDG_DATA_HOME "
                "when set); relative: to the rig file's folder")


def user_runs_dir() -> Path:
    """Where run folders and reports go unless a rig file says otherwise: ``runs`` in the user's data folder
    (platformdirs: ``$XDG_DATA_HOME/mannequin/runs``, else ``~/.local/share/mannequin/runs`` on Linux), the
    same for every command and service a user starts, wherever the rig file lies."""
    return platformdirs.user_data_path("mannequin") / "runs"


def _m(description: str, **constraints) -> msgspec.Meta:
    return msgspec.Meta(description=description, **constraints)


def _d(value):
    """Default for a list-valued field (msgspec wants a factory for mutable defaults)."""
    return msgspec.field(default_factory=lambda: copy.deepcopy(value))


Unit = Annotated[float, _m("a value in [0, 1]", ge=0.0, le=1.0)]
UV = Annotated[list[Unit], msgspec.Meta(min_length=2, max_length=2)]
Polygon = Annotated[list[UV], _m("polygon in the (u, v) domain, at least 3 corners", min_length=3)]
Range = Annotated[list[float], msgspec.Meta(min_length=2, max_length=2)]
Vec3 = Annotated[list[float], msgspec.Meta(min_length=3, max_length=3)]
Positive = Annotated[float, msgspec.Meta(gt=0.0)]
NonNeg = Annotated[float, msgspec.Meta(ge=0.0)]


class Section(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """Base of every config table: unknown keys are errors."""


def _check_range(name: str, r: list[float]) -> None:
    if not (math.isfinite(r[0]) and math.isfinite(r[1]) and r[0] < r[1]):
        raise ValueError(f"`{name}` must be [low, high] with low < high, got {r}")


# ----------------------------------------------------------------------------------------------------

class RigInfo(Section):
    """Which rig this is."""

    name: Annotated[str, _m("rig name: the <rig> chunk of every key expression")] = "sim"
    description: str = ""
    virtual: Annotated[bool, _m("true: the simulation stands in for the hardware")] = True

    def __post_init__(self) -> None:
        try:
            check_rig_name(self.name)
        except ConfigError as exc:  # msgspec reports ValueError with the key path
            raise ValueError(str(exc)) from None


class SensorCalibration(Section):
    """Raw ADC counts → kPa gauge: pressure_kpa = (counts - offset_counts) * kpa_per_count."""

    offset_counts: Annotated[float, _m("ADC reading at atmosphere")] = 409.6
    kpa_per_count: Annotated[float, _m("gain, kPa per ADC count", gt=0.0)] = 100.0 / 3276.8


class PidGains(Section):
    """PID gains of one pressure loop (output is motor duty in [-1, 1])."""

    # the sim rig's, tuned on the emulator (bench/bridge.py --steps): at most 0.074 kPa (3.75 %) past the
    # setpoint over 2-9 kPa steps and vents, settled within 1.2 s, at 30 Hz and at 100 Hz at 3x
    kp: Annotated[float, _m("proportional gain, duty per kPa", ge=0.0)] = 0.5
    ki: Annotated[float, _m("integral gain, duty per kPa·s", ge=0.0)] = 0.03
    kd: Annotated[float, _m("derivative gain on measurement, duty per kPa/s", ge=0.0)] = 0.01


class Chamber(Section):
    """One independent pressure channel (a chamber, or chambers sharing one airway)."""

    name: Annotated[str, _m("chamber name, e.g. chest")]
    channel: Annotated[int, _m("microcontroller channel index", ge=0, le=63)]
    min_kpa: Annotated[float, _m("lowest setpoint accepted, kPa gauge")] = 0.0
    max_kpa: Annotated[float, _m("highest setpoint accepted, kPa gauge", gt=0.0)] = 10.0
    hard_max_kpa: Annotated[float, _m("measured pressure that trips the over-pressure fault", gt=0.0)] = 12.5
    footprint_uv: Annotated[Polygon, _m("where the chamber pushes on the skin (simulation)")] = _d([
        [0.1, 0.1], [0.9, 0.1], [0.9, 0.9], [0.1, 0.9]])
    region_uv: Annotated[Polygon, _m("the optimizer's sub-region of this chamber (regions cover the domain)")] = _d([
        [0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    sensor: SensorCalibration = msgspec.field(default_factory=SensorCalibration)
    pid: PidGains | None = None

    def __post_init__(self) -> None:
        if not re.match(r"^[a-z][a-z0-9_]{0,31}$", self.name):
            raise ValueError(f"`name` {self.name!r} must be lower-case letters, digits or '_'")
        if not (self.min_kpa < self.max_kpa <= self.hard_max_kpa):
            raise ValueError(
                f"chamber {self.name!r}: need min_kpa < max_kpa <= hard_max_kpa, "
                f"got {self.min_kpa} / {self.max_kpa} / {self.hard_max_kpa}")


class RoiConfig(Section):
    """The region of interest and its planar (u, v) parameterisation, in the mannequin frame."""

    x_range_m: Annotated[Range, _m("x (body's right → left) mapped to u in [0, 1]")] = _d([-0.15, 0.15])
    y_range_m: Annotated[Range, _m("y (down → up) mapped to v in [0, 1]")] = _d([-0.10, 0.22])
    z_range_m: Annotated[Range, _m("depth kept when cropping scans")] = _d([-0.05, 0.35])
    control_points: Annotated[list[Annotated[int, msgspec.Meta(ge=4, le=64)]],
                              _m("B-spline control points (u, v)", min_length=2, max_length=2)] = _d([14, 14])
    sample_grid: Annotated[list[Annotated[int, msgspec.Meta(ge=2, le=200)]],
                           _m("samples (u, v) taken on the fitted surface", min_length=2, max_length=2)] = _d([13, 25])
    spline_smoothing: Annotated[float, _m("B-spline second-difference penalty, relative to the data term",
                                          ge=0.0)] = 1e-3
    spline_margin_uv: Annotated[float, _m("scan points this far outside [0, 1]² still shape the fit", ge=0.0,
                                          le=0.5)] = 0.08

    def __post_init__(self) -> None:
        for name in ("x_range_m", "y_range_m", "z_range_m"):
            _check_range(name, getattr(self, name))

    @property
    def n_samples(self) -> int:
        """How many samples a scan or a prediction of the RoI has (``sample_grid``'s u × v)."""
        return int(np.prod(self.sample_grid))

    def to_uv(self, points_m: np.ndarray) -> np.ndarray:
        """Mannequin-frame points (N, 3) → (N, 2) (u, v)."""
        p = np.asarray(points_m, dtype=np.float64)
        (x0, x1), (y0, y1) = self.x_range_m, self.y_range_m
        return np.column_stack(((p[:, 0] - x0) / (x1 - x0), (p[:, 1] - y0) / (y1 - y0)))

    def from_uv(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) (u, v) → (N, 2) (x, y) in metres."""
        uv = np.asarray(uv, dtype=np.float64)
        (x0, x1), (y0, y1) = self.x_range_m, self.y_range_m
        return np.column_stack((x0 + uv[:, 0] * (x1 - x0), y0 + uv[:, 1] * (y1 - y0)))


class ControlConfig(Section):
    """The bridge's pressure loop and settled detector."""

    rate_hz: Annotated[float, _m("control loop rate", ge=1.0, le=1000.0)] = 30.0
    pid: PidGains = msgspec.field(default_factory=PidGains)
    integral_limit: Annotated[float, _m("anti-windup clamp on the integral term, in duty", gt=0.0)] = 0.5
    output_limit: Annotated[float, _m("largest motor duty the loop commands", gt=0.0, le=1.0)] = 1.0
    derivative_filter_s: Annotated[float, _m("low-pass time constant on the derivative", ge=0.0)] = 0.05
    settle_tol_kpa: Annotated[float, _m("settled: every chamber within this of its setpoint", gt=0.0)] = 0.3
    settle_dwell_s: Annotated[float, _m("settled: ... for at least this long", ge=0.0)] = 0.5
    reports_per_tick: Annotated[float, _m("sensor reports asked of the firmware per control tick", ge=1.0,
                                          le=10.0)] = 2.0


class SerialConfig(Section):
    """The serial link to the microcontroller (any pyserial URL works: /dev/ttyACM0, loop://, socket://)."""

    port: Annotated[str, _m("device path or pyserial URL; the emulator links its pty here")] = \
        "/tmp/mannequin-sim/tty"
    baud: Annotated[int, _m("baud rate (ignored by a pty)", gt=0)] = 1_000_000
    timeout_s: Annotated[float, _m("read timeout of one poll", gt=0.0, le=5.0)] = 0.02
    reconnect_s: Annotated[float, _m("wait between reconnect attempts", gt=0.0, le=60.0)] = 0.5
    write_timeout_s: Annotated[float, _m("a write blocked this long counts as a lost link", gt=0.0, le=5.0)] = 0.1
    hello_retry_s: Annotated[float, _m("resend HELLO / CONFIG / ESTOP when unanswered this long", gt=0.0,
                                       le=10.0)] = 0.3
    device: Annotated[Literal[DEVICES], _m("what is on the line: our firmware (mannequin) or an OpenPneu board "
                                           "(shared.registry lists them)")] = "mannequin"


class SafetyConfig(Section):
    """Safety supervisor limits (independent of the PID)."""

    firmware_watchdog_ms: Annotated[int, _m("firmware stops its motors after this long without a command",
                                            ge=10, le=10_000)] = 250
    stale_report_s: Annotated[float, _m("this long without a sensor report → stale_reports fault; set from the "
                                        "report gaps on a loaded 2-core machine (bench/report_gaps.py)",
                                        gt=0.0, le=10.0)] = 1.0
    blind_hold_s: Annotated[float, _m("without a new report the motors keep their last duty this long at most, "
                                      "then stop (no fault)", ge=0.0, le=1.0)] = 0.1
    crc_storm_per_s: Annotated[int, _m("CRC errors per second that count as a lost link", ge=1)] = 50
    vent_duty: Annotated[float, _m("motor duty used to retract/vent on over-pressure", ge=-1.0, lt=0.0)] = -1.0


class ZenohConfig(Section):
    """How services reach each other. A Zenoh JSON5 file, when given, wins over the fields below."""

    config: Annotated[str, _m("path to a standard Zenoh JSON5 config; empty: the defaults below")] = ""
    mode: Literal["peer", "client", "router"] = "peer"
    connect: Annotated[list[str], _m("endpoints to connect to, e.g. tcp/127.0.0.1:7447")] = _d(["tcp/127.0.0.1:7447"])
    # Peers must listen on an address the others can reach: with Zenoh's default (tcp/[::]:0) peers on
    # loopback in a container never met (the router assumed a direct link that did not exist).
    listen: Annotated[list[str], _m("endpoints to listen on (peer mode)")] = _d(["tcp/127.0.0.1:0"])


class VirtualScannerConfig(Section):
    """Noise model of the virtual structured-light scanner."""

    depth_noise_mm: Annotated[float, _m("depth noise sigma", ge=0.0, le=5.0)] = 0.2
    dropout: Annotated[float, _m("share of pixels randomly lost", ge=0.0, lt=1.0)] = 0.02
    holes: Annotated[int, _m("hole patches per frame", ge=0, le=50)] = 3
    hole_radius_mm: Annotated[float, _m("radius of a hole patch", ge=0.0)] = 12.0
    outliers: Annotated[float, _m("share of points replaced by outliers", ge=0.0, lt=0.1)] = 0.001
    width_px: Annotated[int, _m("image width", ge=16, le=4096)] = 320
    height_px: Annotated[int, _m("image height", ge=16, le=4096)] = 400
    fov_deg: Annotated[float, _m("vertical field of view", gt=1.0, lt=170.0)] = 35.0
    seed: Annotated[int, _m("random seed", ge=0)] = 0


class RealSenseConfig(Section):
    """Intel RealSense depth camera (pyrealsense2): its depth stream and the SDK's post-processing chain."""

    serial: Annotated[str, _m("camera serial number; empty: the first camera found")] = ""
    width_px: Annotated[int, _m("depth stream width", ge=16, le=4096)] = 848
    height_px: Annotated[int, _m("depth stream height", ge=16, le=4096)] = 480
    fps: Annotated[int, _m("depth stream frame rate", ge=1, le=300)] = 30
    recording: Annotated[str, _m("play this recording (.db3 as SDK 2.58+ writes; an older SDK's .bag is "
                                 "untested) instead of a camera")] = ""
    recording_real_time: Annotated[bool, _m("play a recording at its recorded pace (false: a frame per read)")] = False
    depth_min_m: Annotated[float, _m("threshold filter: nearer depth is dropped", ge=0.0)] = 0.1
    depth_max_m: Annotated[float, _m("threshold filter: farther depth is dropped", gt=0.0)] = 2.0
    decimation: Annotated[int, _m("decimation filter magnitude (1 = off)", ge=1, le=8)] = 2
    disparity: Annotated[bool, _m("run spatial and temporal filters in the disparity domain (the SDK's advice)")] = True
    spatial: Annotated[bool, _m("spatial edge-preserving filter on (off by default: on a curved surface it shifted "
                                "depth by a median 2-5 mm, tests/scanner/test_realsense.py)")] = False
    spatial_alpha: Annotated[float, _m("spatial filter smooth alpha", ge=0.25, le=1.0)] = 0.5
    spatial_delta: Annotated[float, _m("spatial filter smooth delta (step that counts as an edge)", ge=1.0,
                                       le=50.0)] = 20.0
    spatial_iterations: Annotated[int, _m("spatial filter magnitude (passes)", ge=1, le=5)] = 2
    temporal: Annotated[bool, _m("temporal filter on")] = True
    temporal_alpha: Annotated[float, _m("temporal filter smooth alpha", ge=0.0, le=1.0)] = 0.4
    temporal_delta: Annotated[float, _m("temporal filter smooth delta", ge=1.0, le=100.0)] = 20.0
    hole_filling: Annotated[int, _m("hole filling: -1 off, 0 fill from left, 1 farthest around, 2 nearest around",
                                    ge=-1, le=2)] = 1
    frame_timeout_s: Annotated[float, _m("a camera without a frame this long has failed", gt=0.0, le=60.0)] = 2.0

    def __post_init__(self) -> None:
        if self.depth_min_m >= self.depth_max_m:
            raise ValueError("`depth_min_m` must be below `depth_max_m`")


class ScannerConfig(Section):
    """Scanner source and cloud processing (docs/design.md §5)."""

    source: Literal["virtual", "replay", "watch", "realsense"] = "virtual"
    rate_hz: Annotated[float, _m("frame rate published on scanner/cloud", gt=0.0, le=100.0)] = 10.0
    extrinsic: Annotated[list[Annotated[list[float], msgspec.Meta(min_length=4, max_length=4)]],
                         _m("4x4 scanner → mannequin transform, metres", min_length=4, max_length=4)] = _d([
        [1.0, 0.0, 0.0, 0.0],
        [0.0, -1.0, 0.0, 0.06],
        [0.0, 0.0, -1.0, 0.9],
        [0.0, 0.0, 0.0, 1.0],
    ])
    replay_path: Annotated[str, _m("replay: a folder or a file of PLY/PCD/OBJ scans")] = ""
    replay_loop: bool = True
    watch_dir: Annotated[str, _m("watch: folder the vendor software exports scans into")] = ""
    crop_min_m: Annotated[Vec3, _m("RoI box lower corner, mannequin frame")] = _d([-0.20, -0.12, -0.05])
    crop_max_m: Annotated[Vec3, _m("RoI box upper corner, mannequin frame")] = _d([0.20, 0.26, 0.35])
    outlier_neighbors: Annotated[int, _m("statistical outlier removal: neighbours (0 = off)", ge=0)] = 12
    outlier_std_ratio: Annotated[float, _m("statistical outlier removal: std ratio", gt=0.0)] = 2.5
    voxel_m: Annotated[float, _m("voxel size for downsampling (0 = off)", ge=0.0)] = 0.002
    max_points: Annotated[int, _m("point budget after downsampling (0 = no limit)", ge=0)] = 60_000
    normals_radius_m: Annotated[float, _m("normal estimation radius (0 = no normals)", ge=0.0)] = 0.01
    virtual: VirtualScannerConfig = msgspec.field(default_factory=VirtualScannerConfig)
    replay_files: Annotated[list[str], _m("replay: explicit scan files, played in this order (wins over "
                                          "replay_path)")] = _d([])
    apply_extrinsic: Annotated[bool, _m("map clouds into the mannequin frame (false: publish the scanner frame)")] = True
    crop: Annotated[bool, _m("crop to the RoI box (and polygon, if given)")] = True
    crop_polygon_m: Annotated[list[Annotated[list[float], msgspec.Meta(min_length=2, max_length=2)]],
                              _m("optional RoI polygon in the mannequin (x, y) plane, metres; [] = box only")] = _d([])
    watch_settle_s: Annotated[float, _m("watch: a file is complete once size and mtime hold this long",
                                        ge=0.0, le=60.0)] = 0.5
    watch_ignore_suffixes: Annotated[list[str], _m("watch: suffixes of files still being written")] = _d(
        [".tmp", ".part", ".partial", ".crdownload", ".lock", "~"])
    stall_s: Annotated[float, _m("a live source without a frame (virtual: without a surface) this long is stalled",
                                 gt=0.0, le=600.0)] = 3.0
    retry_min_s: Annotated[float, _m("first wait before reopening a failed source", gt=0.0)] = 0.5
    retry_max_s: Annotated[float, _m("longest wait between reopen attempts (doubling back-off)", gt=0.0)] = 10.0
    realsense_config: Annotated[str, _m("realsense: a camera preset JSON (advanced mode) loaded at open; "
                                        "empty = the camera's own")] = ""
    realsense: RealSenseConfig = msgspec.field(default_factory=RealSenseConfig)

    def __post_init__(self) -> None:
        if len(self.crop_polygon_m) and len(self.crop_polygon_m) < 3:
            raise ValueError("`crop_polygon_m` needs at least 3 corners (or none)")
        if self.retry_min_s > self.retry_max_s:
            raise ValueError("`retry_min_s` must not exceed `retry_max_s`")
        t = np.asarray(self.extrinsic, dtype=float)
        if not np.isfinite(t).all():
            raise ValueError("`extrinsic` holds a non-finite value")
        r = t[:3, :3]
        if not np.allclose(t[3], [0, 0, 0, 1]) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) \
                or np.linalg.det(r) < 0:
            raise ValueError("`extrinsic` must be a rigid 4x4 transform (orthonormal rotation, last row 0 0 0 1)")
        if any(lo >= hi for lo, hi in zip(self.crop_min_m, self.crop_max_m)):
            raise ValueError("`crop_min_m` must be below `crop_max_m` on every axis")

    def extrinsic_np(self) -> np.ndarray:
        return np.asarray(self.extrinsic, dtype=np.float64)


class SimulationConfig(Section):
    """The virtual rig: skin model, settling and geometry (docs/design.md §7; calibration in docs/skin.md)."""

    core_full_mesh: Annotated[str, _m("full base body (rigid core)")] = "../../data/bodies/mannequin_base_full.ply"
    core_roi_mesh: Annotated[str, _m("RoI patch of the base body")] = "../../data/bodies/mannequin_base_roi.ply"
    nodes: Annotated[int, _m("skin mesh resolution (nodes)", ge=100, le=20_000)] = 1500
    shear_modulus_kpa: Annotated[float, _m("Ogden shear modulus (Dragon Skin 20)", gt=0.0)] = 75.449
    ogden_alpha: Annotated[float, _m("Ogden exponent (Dragon Skin 20)", gt=0.0)] = 5.836
    thickness_mm: Annotated[float, _m("skin + bladder wall; calibrated with the pressure limits for 30-60 mm "
                                      "peak displacement", gt=0.0)] = 10.0
    prestretch: Annotated[float, _m("horizontal (around the torso), uniaxial pre-stretch of the stitched-on "
                                    "skin", ge=1.0, lt=1.5)] = 1.03
    opening_pressure_kpa: Annotated[float, _m("below this a chamber does not lift the stitched skin", ge=0.0)] = 2.0
    opening_smoothing_kpa: Annotated[float, _m("width of the smooth ramp around the opening pressure", ge=0.0)] = 1.0
    layer_smoothing_kpa: Annotated[float, _m("width of the smooth max where stacked chambers' pressures cross",
                                             ge=0.0)] = 0.5
    contact_stiffness_kpa_per_mm: Annotated[float, _m("core contact penalty, stiff already at zero gap",
                                                      gt=0.0)] = 300.0
    newton_max_iter: Annotated[int, _m("Newton iterations before a solve counts as failed", ge=1)] = 60
    residual_rtol: Annotated[float, _m("force residual / load scale at convergence", gt=0.0)] = 1e-7
    free_margin_m: Annotated[float, _m("free skin beyond the RoI's top and bottom edges", ge=0.0)] = 0.025
    bond_band_m: Annotated[float, _m("width of the bonded band outside the free skin", gt=0.0)] = 0.015
    lateral_margin_m: Annotated[float, _m("planar x margin of the patch beyond the (u, v) domain", ge=0.0)] = 0.03
    min_normal_z: Annotated[float, _m("the patch stops where the core turns away from the scanner", ge=0.0,
                                      lt=1.0)] = 0.2
    settle_tau_s: Annotated[float, _m("first-order settling time constant of the visible shape, real seconds",
                                      ge=0.0)] = 3.0
    time_scale: Annotated[float, _m("simulated seconds per wall second of the skin lag (>1 runs faster)",
                                    gt=0.0)] = 1.0
    hysteresis_mm: Annotated[float, _m("backlash-style hysteresis on the visible shape", ge=0.0)] = 0.0
    surface_rate_hz: Annotated[float, _m("sim/surface publication rate", gt=0.0, le=100.0)] = 10.0
    resolve_threshold_kpa: Annotated[float, _m("re-solve the skin when a true pressure moved more than this",
                                               gt=0.0)] = 0.05
    seed: Annotated[int, _m("random seed of the simulation", ge=0)] = 0
    physics: Annotated[Literal[PHYSICS], _m("the skin's physics: " + "; ".join(
        f"{k}: {v}" for k, v in PHYSICS_INFO.items()))] = DEFAULT_PHYSICS
    variant_seed: Annotated[int, _m("structural variant of a test plant (physics = \"cablenet\"): 0 is the "
                                    "nominal net, any other seed draws bonding, seams, footprints, stacking, "
                                    "pre-tension, fibre law, thickness, valve curves, wiring, hysteresis and "
                                    "drift (simulation/cablenet/variant.py)", ge=0, le=2**31 - 1)] = 0

    def __post_init__(self) -> None:
        if self.variant_seed and self.physics != "cablenet":
            raise ValueError(f"`variant_seed` = {self.variant_seed} needs physics = \"cablenet\" "
                             f"(physics is {self.physics!r})")


class EmulatorConfig(Section):
    """The microcontroller emulator of the virtual rig: syringe pneumatics, sensors, firmware timing."""

    syringe_ml: Annotated[float, _m("syringe volume over the full stroke", gt=0.0)] = 100.0
    stroke_mm: Annotated[float, _m("plunger stroke between the limit switches", gt=0.0)] = 100.0
    dead_ml: Annotated[float, _m("syringe dead volume", ge=0.0)] = 5.0
    tube_ml: Annotated[float, _m("tube volume between syringe and chamber", ge=0.0)] = 10.0
    chamber_ml: Annotated[float, _m("chamber volume at atmosphere", gt=0.0)] = 100.0
    compliance_ml_per_kpa: Annotated[float, _m("chamber volume growth per kPa", ge=0.0)] = 1.5
    motor_speed_mm_s: Annotated[float, _m("plunger speed at full duty, no load", gt=0.0)] = 40.0
    motor_tau_s: Annotated[float, _m("motor speed first-order lag", gt=0.0)] = 0.05
    stall_kpa: Annotated[float, _m("pressure at which a pushing motor stalls", gt=0.0)] = 80.0
    leak_tau_s: Annotated[float, _m("leak: pressure decay time constant at a fixed volume", gt=0.0)] = 300.0
    home_fraction: Annotated[float, _m("plunger position at power-up, share of the stroke", ge=0.0, le=1.0)] = 0.2
    noise_kpa: Annotated[float, _m("pressure sensor noise sigma", ge=0.0)] = 0.03
    adc_bits: Annotated[int, _m("ADC resolution", ge=8, le=16)] = 12
    sensor_offset_error_counts: Annotated[float, _m("true sensor offset minus the calibrated one (zeroing "
                                                    "removes it)")] = 0.0
    physics_dt_s: Annotated[float, _m("fixed physics step, simulated seconds", gt=0.0, le=0.01)] = 0.002
    report_period_us: Annotated[int, _m("sensor report period until the host configures one",
                                        ge=1000, le=1_000_000)] = 10_000
    time_scale: Annotated[float, _m("simulated seconds per wall second (>1 runs faster)", gt=0.0,
                                    le=100.0)] = 1.0
    seed: Annotated[int, _m("random seed of the sensor noise and byte corruption", ge=0)] = 0


class OptimizerConfig(Section):
    """The deformation-control algorithm (docs/design.md §6)."""

    solver: Annotated[Literal[SOLVERS], _m("default solver of a job (shared.registry lists them)")] = DEFAULT_SOLVER
    delta_kpa: Annotated[float, _m("forward-difference step Δ", gt=0.0)] = 1.0
    broyden_lambda: Annotated[float, _m("Broyden step length λ", gt=0.0, le=1.0)] = 0.1
    tau: Annotated[float, _m("stop when |D_{i+1} - D_i| / D_{i+1} <= tau", gt=0.0, lt=1.0)] = 0.01
    max_steps: Annotated[int, _m("i_max, most descent steps", ge=1, le=1000)] = 25
    normal_weight: Annotated[float, _m("ϖ, weight of the normal term in D, in mm² per unit normal difference "
                                       "(positions in mm; chosen by ablation, docs/BENCHMARKS.md)", ge=0.0)] = 3.0
    cond_max: Annotated[float, _m("condition-number guard of the Jacobian inverse", gt=1.0)] = 1e6
    pose_mode: Literal["free", "bounded", "fixed"] = "bounded"
    pose_bound_deg: Annotated[float, _m("bounded pose: largest rotation from the initial alignment", ge=0.0)] = 5.0
    pose_bound_mm: Annotated[float, _m("bounded pose: largest translation from the initial alignment", ge=0.0)] = 15.0
    incremental_step: Annotated[float, _m("baseline step, in units of Δ", gt=0.0)] = 1.0
    run_dir: Annotated[str, _m("where the reports of mannequin solve and reach go; " + RUN_DIR_HELP)] = ""
    line_step_kpa: Annotated[float, _m("first line-search step (largest pressure change), then adapted",
                                       gt=0.0)] = 4.0
    min_step_kpa: Annotated[float, _m("the line search gives up below this step", gt=0.0)] = 0.125
    response_min_mm: Annotated[float, _m("a probe of Δ that moves its region's samples less than this saw a flat "
                                         "(pre-tensioned) response", gt=0.0)] = 1.0
    align: Annotated[Literal["auto", "given", "coarse"],
                     _m("initial alignment: auto = coarse only for a target rotated beyond the pose bound")] = "auto"
    probe_kpa: Annotated[float, _m("lm: forward-difference probe per chamber (well above scan noise)", gt=0.0)] = 2.0
    model_step_kpa: Annotated[float, _m("model: finite-difference step on the skin model (no actuation)",
                                        gt=0.0)] = 0.25
    plan_iters: Annotated[int, _m("model: Gauss-Newton iterations of the first plan on the model", ge=1,
                                  le=100)] = 12
    replan_iters: Annotated[int, _m("model: Gauss-Newton iterations of each corrected re-plan", ge=1, le=100)] = 3


class JobsConfig(Section):
    """Shape jobs over Zenoh: how the optimizer service drives the rig and keeps its records."""

    setpoint_timeout_s: Annotated[float, _m("wait for the bridge to acknowledge a setpoint", gt=0.0)] = 5.0
    settle_timeout_s: Annotated[float, _m("wait for the bridge's settled signal", gt=0.0)] = 60.0
    shape_tol_mm: Annotated[float, _m("shape settled: median sample change between captures, in every region",
                                      gt=0.0)] = 0.25
    shape_interval_s: Annotated[float, _m("time between the captures compared for shape settling", gt=0.0)] = 0.5
    shape_timeout_s: Annotated[float, _m("give up waiting for the shape to settle (then use the last scan)",
                                         gt=0.0)] = 60.0
    capture_frames: Annotated[int, _m("frames fused per measurement", ge=1, le=64)] = 3
    capture_timeout_s: Annotated[float, _m("wait for one capture reply (the scanner caps a capture's wait at 30 s)",
                                           gt=0.0, le=30.0)] = 10.0
    pause_timeout_s: Annotated[float, _m("a job pauses this long for a missing service before it fails",
                                         gt=0.0)] = 120.0
    run_dir: Annotated[str, _m("where job run folders go; " + RUN_DIR_HELP)] = ""
    rest_kpa: Annotated[list[float], _m("pressures (kPa, one per chamber) a job leaves the rig at when it ends, "
                                        "however it ends; empty: vent to atmosphere", max_length=64)] = []
    rest_timeout_s: Annotated[float, _m("how long the end of a job waits for the rig to reach its rest", gt=0.0)] = 30.0
    rest_tol_kpa: Annotated[float, _m("a chamber within this of its rest pressure counts as at rest", gt=0.0)] = 0.3
    approach_undershoot_kpa: Annotated[float, _m(
        "approach every setpoint from below: a chamber whose pressure goes down first passes this far below its "
        "new setpoint (never below its min_kpa), so bladders with hysteresis end on one branch of it; 0: off",
        ge=0.0, le=5.0)] = 0.0
    refit_calibration: Annotated[bool, _m("after each job, refit the skin model's calibration with the job's log "
                                          "(mannequin calibrate's data plus the job's; adopted only when it predicts "
                                          "the held-out actuations better); skipped while a learned correction is "
                                          "in use (refit_correction relearns that)")] = False
    refit_correction: Annotated[bool, _m("after each job, relearn the skin model's learned correction (mannequin "
                                         "calibrate --correction) with the job's settled scans; adopted only when it "
                                         "predicts the held-out actuations better, else the one in use stays")] = True


class Calibration(Section):
    """A fitted skin model of this rig (``mannequin calibrate``), kept beside the rig file as
    ``<rig stem>.calibration.toml``; the ``model`` solver plans on it (optimizer_service.calibration)."""

    rig: Annotated[str, _m("rig name it was fitted on")]
    chambers: Annotated[list[str], _m("chamber names it was fitted on, in order")]
    created: Annotated[str, _m("when it was fitted, ISO 8601 UTC")] = ""
    nodes: Annotated[int, _m("skin mesh resolution it was fitted at (the calibrated model uses it)", ge=100,
                             le=20_000)] = 1500
    thickness_mm: Annotated[float, _m("membrane thickness (mu * t scale)", gt=0.0)] = 10.0
    prestretch: Annotated[float, _m("pre-stretch of the stitched skin", ge=1.0, le=1.5)] = 1.03
    opening_pressure_kpa: Annotated[float, _m("opening pressure", ge=0.0)] = 2.0
    gain: Annotated[list[Positive], _m("per chamber: measured = gain * true + offset")] = []
    offset_kpa: Annotated[list[float], _m("per chamber, kPa (absorbs the opening pressure's error)")] = []
    footprint_shift_mm: Annotated[list[Annotated[list[float], msgspec.Meta(min_length=2, max_length=2)]],
                                  _m("per chamber (dx, dy) of its footprint, mm")] = []
    camera_rotvec_deg: Annotated[Vec3, _m("residual scanner-extrinsic correction: rotation vector")] = _d([0.0] * 3)
    camera_translation_mm: Annotated[Vec3, _m("residual scanner-extrinsic correction: translation")] = _d([0.0] * 3)
    fit_mean_mm: float = float("nan")
    heldout_before_mm: Annotated[float, _m("held-out prediction error of the uncalibrated model, mean mm")] = \
        float("nan")
    heldout_after_mm: Annotated[float, _m("held-out prediction error of this calibration, mean mm")] = float("nan")
    actuations_fit: int = 0
    actuations_heldout: int = 0
    plant: str = ""
    runs: list[str] = []
    dropped: Annotated[list[str], _m("parameters left at the model's value (not identifiable from scans)")] = []
    samples_used: Annotated[int, _m("samples per actuation that count (where the core faces the scanner)", ge=0)] = 0
    uncertainty: Annotated[dict[str, list[float]], _m("1-sigma of every fitted parameter")] = {}
    conditioning: Annotated[dict[str, float], _m("variance inflation of each candidate parameter, condition number")] = {}

    def __post_init__(self) -> None:
        k = len(self.chambers)
        for name in ("gain", "offset_kpa", "footprint_shift_mm"):
            if len(getattr(self, name)) != k:
                raise ValueError(f"`{name}` has {len(getattr(self, name))} values, {k} chambers")


def _default_chambers() -> list[Chamber]:
    rect = lambda u0, u1, v0, v1: [[u0, v0], [u1, v0], [u1, v1], [u0, v1]]  # noqa: E731
    return [
        Chamber(name="chest", channel=0, footprint_uv=rect(0.10, 0.90, 0.62, 0.92), region_uv=rect(0, 1, 0.61, 1)),
        Chamber(name="upper_waist", channel=1, footprint_uv=rect(0.10, 0.90, 0.36, 0.60),
                region_uv=rect(0, 1, 0.35, 0.61)),
        Chamber(name="lower_waist", channel=2, footprint_uv=rect(0.10, 0.90, 0.08, 0.34),
                region_uv=rect(0, 1, 0, 0.35)),
        Chamber(name="belly", channel=3, footprint_uv=rect(0.30, 0.70, 0.12, 0.52),
                region_uv=rect(0.28, 0.72, 0.10, 0.54)),
    ]


class RigConfig(Section):
    """A whole rig: chambers, control, link, safety, scanner, Zenoh, simulation, optimizer."""

    rig: RigInfo = msgspec.field(default_factory=RigInfo)
    chambers: Annotated[list[Chamber], msgspec.Meta(min_length=1, max_length=64)] = \
        msgspec.field(default_factory=_default_chambers)
    roi: RoiConfig = msgspec.field(default_factory=RoiConfig)
    control: ControlConfig = msgspec.field(default_factory=ControlConfig)
    serial: SerialConfig = msgspec.field(default_factory=SerialConfig)
    safety: SafetyConfig = msgspec.field(default_factory=SafetyConfig)
    zenoh: ZenohConfig = msgspec.field(default_factory=ZenohConfig)
    scanner: ScannerConfig = msgspec.field(default_factory=ScannerConfig)
    simulation: SimulationConfig = msgspec.field(default_factory=SimulationConfig)
    optimizer: OptimizerConfig = msgspec.field(default_factory=OptimizerConfig)
    base_dir: Annotated[str, _m("set by load_rig: folder relative paths are resolved against")] = ""
    emulator: EmulatorConfig = msgspec.field(default_factory=EmulatorConfig)
    jobs: JobsConfig = msgspec.field(default_factory=JobsConfig)
    calibration: Calibration | None = None  # from <rig stem>.calibration.toml, when present
    correction_file: Annotated[str, _m("set by load_rig(calibration=True): the skin model's learned correction "
                                       "<rig stem>.correction.npz beside the rig file, when present")] = ""

    def __post_init__(self) -> None:
        names = [c.name for c in self.chambers]
        channels = [c.channel for c in self.chambers]
        for what, values in (("name", names), ("channel", channels)):
            dup = sorted({v for v in values if values.count(v) > 1})
            if dup:
                raise ValueError(f"`chambers`: {what} used twice: {dup}")
        if self.jobs.rest_kpa:
            try:
                self.check_pressures(self.jobs.rest_kpa, what="`jobs.rest_kpa`")
            except ValueError as exc:
                raise ValueError(str(exc)) from None

    # convenience views -------------------------------------------------------------------------------
    @property
    def name(self) -> str:
        return self.rig.name

    @property
    def k(self) -> int:
        """Number of independent chambers."""
        return len(self.chambers)

    @property
    def chamber_names(self) -> list[str]:
        return [c.name for c in self.chambers]

    def min_kpa(self) -> np.ndarray:
        return np.array([c.min_kpa for c in self.chambers], dtype=np.float64)

    def max_kpa(self) -> np.ndarray:
        return np.array([c.max_kpa for c in self.chambers], dtype=np.float64)

    def hard_max_kpa(self) -> np.ndarray:
        return np.array([c.hard_max_kpa for c in self.chambers], dtype=np.float64)

    def resolve(self, path: str | Path) -> Path:
        """A path from this config: absolute as given, relative to the rig file's folder otherwise.

        A default that names bundled data (the core meshes) is the package's own file wherever the rig
        file is: a copy of deploy/rigs/sim.toml edited in a home folder keeps finding the core.
        """
        p = Path(path).expanduser()
        if p.is_absolute():
            return p
        if str(path) in _bundled_defaults():
            return (RIGS_DIR / p).resolve()
        return (Path(self.base_dir) if self.base_dir else RIGS_DIR) / p

    def runs_dir(self, value: str) -> Path:
        """A run-folder root from this config (``jobs.run_dir``, ``optimizer.run_dir``) as an absolute path:
        empty is the per-user data folder (:func:`user_runs_dir`), relative is to the rig file's folder."""
        return (self.resolve(value) if value else user_runs_dir()).resolve()

    def path(self, key: str, *, must_exist: bool = True) -> Path:
        """The file named by ``key`` (``"simulation.core_full_mesh"``), resolved; a missing one is a
        ConfigError that names the key, its value and the file that was looked for."""
        section, _, field = key.partition(".")
        value = getattr(getattr(self, section), field)
        p = self.resolve(value)
        if must_exist and not p.is_file():
            where = f" (relative to {self.base_dir})" if not Path(value).is_absolute() and self.base_dir else ""
            raise ConfigError(f"[{section}].{field} = {value!r}: no such file {p}{where}")
        return p

    def check_pressures(self, pressure_kpa, *, what: str = "setpoint") -> np.ndarray:
        """Return the vector as an array if every value is finite and inside its chamber's limits.

        Raises ValueError naming the chamber otherwise; callers reject, they never clamp.
        """
        a = np.asarray(pressure_kpa, dtype=np.float64)
        if a.shape != (self.k,):
            raise ValueError(f"{what} has {a.size} values, rig {self.name!r} has {self.k} chambers "
                             f"({', '.join(self.chamber_names)})")
        for c, x in zip(self.chambers, a):
            if not math.isfinite(x):
                raise ValueError(f"{what} for chamber {c.name!r} is not finite ({x})")
            if not (c.min_kpa <= x <= c.max_kpa):
                # shortest round-trip repr: 10.000001 must not print as 10.000 beside a limit of 10.0
                raise ValueError(f"{what} for chamber {c.name!r} is {float(x)!r} kPa, outside its limits "
                                 f"[{c.min_kpa}, {c.max_kpa}] kPa")
        return a


def _bundled_defaults() -> set[str]:
    """Relative path defaults of the config that name files shipped with the package."""
    sim = SimulationConfig()
    return {sim.core_full_mesh, sim.core_roi_mesh}


def _key_path(msg: str) -> tuple[str, str]:
    """Split msgspec's "what - at `$.a.b[0]`" into ("a.b[0]", "what")."""
    m = re.search(r"^(.*) - at `\$\.?(.*)`$", msg)
    if m:
        return m.group(2) or "(top level)", m.group(1)
    return "(top level)", msg


def parse_rig(text: str | bytes, *, source: str = "<string>", base_dir: str | Path = "") -> RigConfig:
    """Decode rig TOML text; raise ConfigError naming ``source``, the key and the problem."""
    try:
        cfg = msgspec.toml.decode(text, type=RigConfig)
    except msgspec.ValidationError as exc:
        key, what = _key_path(str(exc))
        raise ConfigError(f"{source}: key `{key}`: {what}") from None
    except msgspec.DecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    return msgspec.structs.replace(cfg, base_dir=str(base_dir))


def load_rig(path: str | Path | None = None, *, calibration: bool = False) -> RigConfig:
    """Load a rig file (default: ``deploy/rigs/sim.toml``), the file alone.

    ``calibration=True`` also attaches the skin model's calibration beside it (:func:`with_calibration`):
    only what plans on the model asks for it (the optimizer, ``solve``, ``reach``, ``calibrate``), so a
    model file that does not load never stops the bridge, ``vent``, the scanner, the sim or the monitor.
    """
    p = Path(path) if path else DEFAULT_RIG
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read rig file: {exc.strerror or exc}") from None
    rig = parse_rig(data, source=str(p), base_dir=p.resolve().parent)
    return with_calibration(rig, p) if calibration else rig


def calibration_path(rig_path: str | Path) -> Path:
    """Where a rig file's calibration lives: ``<rig stem>.calibration.toml`` beside it (rigs in one folder do not collide)."""
    p = Path(rig_path)
    return p.with_name(p.stem + ".calibration.toml")


def correction_path(rig_path: str | Path) -> Path:
    """Where a rig file's learned correction of the skin model lives: ``<rig stem>.correction.npz`` beside it."""
    p = Path(rig_path)
    return p.with_name(p.stem + ".correction.npz")


def with_calibration(cfg: RigConfig, rig_path: Path) -> RigConfig:
    """The rig with its calibration file attached when there is one (a rig without one is as written), and the
    path of its learned correction (``correction_file``; read by what plans on the model,
    ``optimizer_service.skinmodel.learned.load_correction``).

    A file that does not load is a ConfigError naming it, what is wrong and how to get out of it.
    """
    corr = correction_path(rig_path)
    cfg = msgspec.structs.replace(cfg, correction_file=str(corr.resolve()) if corr.is_file() else "")
    cal = calibration_path(rig_path)
    if cfg.calibration is not None or not cal.is_file():
        return cfg
    way_out = "fix it or remove it (mannequin calibrate writes a new one)"
    try:
        c = msgspec.toml.decode(cal.read_bytes(), type=Calibration)
    except (msgspec.ValidationError, msgspec.DecodeError, ValueError, OSError) as exc:
        raise ConfigError(f"skin model calibration {cal} does not load: {exc}; {way_out}") from None
    if c.rig != cfg.name or c.chambers != cfg.chamber_names:
        raise ConfigError(f"skin model calibration {cal}: fitted on rig {c.rig!r} with chambers {c.chambers}, not "
                          f"on this rig ({cfg.name!r}, {cfg.chamber_names}); {way_out}")
    return msgspec.structs.replace(cfg, calibration=c)
