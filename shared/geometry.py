"""Meshes and point-cloud file I/O (PLY, OBJ, STL; PCD/XYZ for clouds) with unit detection.

Everything in the project is in metres. A file in millimetres is recognised from its size (a human
torso spans 0.05–3 m, i.e. 50–3000 mm) and converted; a size that fits neither is rejected unless the
caller names the units. The rigid transforms live in :mod:`shared.transforms` (pure numpy, no files);
their names are re-exported here for older imports.

A file's vertex (point) and triangle counts are read from its header (PLY, OFF, binary STL, PCD, glTF's
accessors) or counted in its text (OBJ, ASCII STL, XYZ) before anything is loaded: a mesh beyond
:data:`shared.messages.MAX_POINTS`, more than any message may carry, is refused at once instead of
after minutes and gigabytes of loading.
"""

from __future__ import annotations

import json
import re
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from .errors import GeometryError
from .messages import MAX_POINTS
from .transforms import (invert_transform, make_transform, pose_delta, rotation_about,  # noqa: F401 (re-exported)
                         transform_normals, transform_points)

MESH_SUFFIXES = {".ply", ".obj", ".stl", ".off", ".gltf", ".glb"}
CLOUD_SUFFIXES = {".ply", ".pcd", ".xyz", ".xyzn", ".xyzrgb", ".pts"}
Units = Literal["auto", "m", "mm", "cm"]
_SCALE = {"m": 1.0, "cm": 0.01, "mm": 0.001}

# plausible largest extent of a body part, per unit
METRE_EXTENT = (0.05, 3.0)
MM_EXTENT = (50.0, 3000.0)


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh in metres: vertices (N, 3) float64, triangles (M, 3) int32."""

    vertices: np.ndarray
    triangles: np.ndarray
    name: str = ""

    def __post_init__(self) -> None:
        v, t = np.asarray(self.vertices), np.asarray(self.triangles)
        if v.ndim != 2 or v.shape[1] != 3:
            raise GeometryError(f"mesh {self.name!r}: vertices have shape {v.shape}, expected (N, 3)")
        if t.ndim != 2 or t.shape[1] != 3:
            raise GeometryError(f"mesh {self.name!r}: triangles have shape {t.shape}, expected (M, 3)")
        if not np.isfinite(v).all():
            raise GeometryError(f"mesh {self.name!r}: vertices hold NaN or inf")
        if t.size and (t.min() < 0 or t.max() >= len(v)):
            raise GeometryError(f"mesh {self.name!r}: a triangle indexes a vertex that does not exist")

    def transformed(self, transform: np.ndarray) -> "Mesh":
        return Mesh(transform_points(transform, self.vertices), self.triangles, self.name)

    def to_open3d(self):
        """An ``open3d.geometry.TriangleMesh`` (imported lazily: services that never mesh skip Open3D)."""
        import open3d as o3d

        # Open3D's vectors need writeable arrays (a received mesh is a read-only view): copy
        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(self.vertices, np.float64)),
                                      o3d.utility.Vector3iVector(np.array(self.triangles, np.int32)))
        return m

    def to_message(self):
        """As a :class:`shared.messages.MeshData` (float32 vertices on the wire are not precise enough
        for sub-millimetre work over a metre, so vertices travel as float64)."""
        from .messages import MeshData, NDArray

        return MeshData(vertices=NDArray.from_numpy(np.asarray(self.vertices, np.float64)),
                        triangles=NDArray.from_numpy(np.asarray(self.triangles, np.int32)), name=self.name)

    @classmethod
    def from_message(cls, msg) -> "Mesh":
        # copies: the received arrays are read-only views on the payload
        return cls(np.array(msg.vertices.to_numpy(), np.float64), np.array(msg.triangles.to_numpy(), np.int32), msg.name)


def detect_scale(extent: float, units: Units = "auto", *, what: str = "geometry") -> float:
    """Scale factor to metres for a geometry whose largest bounding-box extent is ``extent``."""
    if units != "auto":
        return _SCALE[units]
    if not np.isfinite(extent) or extent <= 0:
        raise GeometryError(f"{what}: empty or degenerate (largest extent {extent})")
    if METRE_EXTENT[0] <= extent <= METRE_EXTENT[1]:
        return 1.0
    if MM_EXTENT[0] <= extent <= MM_EXTENT[1]:
        return 0.001
    raise GeometryError(
        f"{what}: largest extent {extent:g} fits neither metres ({METRE_EXTENT[0]}–{METRE_EXTENT[1]}) nor "
        f"millimetres ({MM_EXTENT[0]:g}–{MM_EXTENT[1]:g}); name the units explicitly (m, cm or mm)")


def _extent(points: np.ndarray) -> float:
    return float(np.ptp(points, axis=0).max()) if len(points) else 0.0


HEADER_MAX_BYTES = 1 << 16  # a PLY/OFF/PCD header longer than this is not one
SCAN_CHUNK_BYTES = 1 << 23  # text formats are counted in chunks of this size (bounded memory)
STL_HEADER_BYTES, STL_FACET_BYTES = 84, 50  # binary STL: 80-byte header + uint32 count, 50 bytes a facet
# The shortest text a vertex (point, facet) can take in a text format: a file smaller than the cap times
# this cannot exceed the cap and is not counted.
MIN_TEXT_BYTES = {"obj": len("v 0 0 0\n"), "stl": len("facet normal 0 0 0 outer loop vertex 0 0 0 "
                                                     "vertex 0 0 0 vertex 0 0 0 endloop endfacet "),
                  "xyz": len("0 0 0\n")}
_PLY_ELEMENT = re.compile(rb"^element[ \t]+(\w+)[ \t]+(\d+)", re.M)
_PCD_POINTS = re.compile(rb"^POINTS[ \t]+(\d+)", re.M)


def _count_tokens(p: Path, tokens: tuple[bytes, ...]) -> list[int]:
    """Occurrences of each token in the file, read in bounded chunks; the file's start counts as
    following a newline (so b"\\nv " counts a first line "v ...")."""
    counts = [0] * len(tokens)
    tails = [b"\n"] * len(tokens)
    with open(p, "rb") as f:
        while chunk := f.read(SCAN_CHUNK_BYTES):
            for i, token in enumerate(tokens):
                text = tails[i] + chunk
                counts[i] += text.count(token)
                # shorter than the token: no whole one is counted twice, one cut by the chunk's end is next
                tails[i] = text[len(text) - (len(token) - 1):]
    return counts


def _header(p: Path) -> bytes:
    with open(p, "rb") as f:
        return f.read(HEADER_MAX_BYTES)


def _ply_counts(p: Path) -> tuple[int, int]:
    head = _header(p)
    end = head.find(b"end_header")
    elements = {name: int(n) for name, n in _PLY_ELEMENT.findall(head if end < 0 else head[:end])}
    return elements.get(b"vertex", 0), elements.get(b"face", 0)  # a polygon face is ≥ 1 triangle


def _off_counts(p: Path) -> tuple[int, int]:
    words = [w for ln in _header(p).splitlines() for w in ln.split(b"#")[0].split()][:3]
    if len(words) < 3 or not words[0].endswith(b"OFF"):  # "OFF", then the vertex and face counts
        return 0, 0
    try:
        return int(words[1]), int(words[2])
    except ValueError:
        return 0, 0


def _stl_counts(p: Path, size: int) -> tuple[int, int]:
    head = _header(p)[:STL_HEADER_BYTES]
    if len(head) == STL_HEADER_BYTES:
        n = struct.unpack_from("<I", head, 80)[0]
        if size == STL_HEADER_BYTES + STL_FACET_BYTES * n:  # binary (even one whose header says "solid")
            return 0, n  # its vertices (≤ 3 a facet, merged when loaded) are bounded by the facets
    if size < MAX_POINTS * MIN_TEXT_BYTES["stl"]:
        return 0, 0
    return 0, _count_tokens(p, (b"endfacet",))[0]


def _gltf_counts(p: Path) -> tuple[int, int]:
    """Vertices: the POSITION accessors' counts; triangles: the index accessors' counts / 3."""
    try:
        if p.suffix.lower() == ".glb":  # 12-byte header, then the JSON chunk: length, b"JSON", text
            with open(p, "rb") as f:
                length = struct.unpack_from("<I", f.read(20), 12)[0]
                doc = json.loads(f.read(min(length, HEADER_MAX_BYTES << 10)))
        else:
            doc = json.loads(p.read_bytes())
        accessors = doc.get("accessors", [])
        vertices = triangles = 0
        for mesh in doc.get("meshes", []):
            for prim in mesh.get("primitives", []):
                if (i := prim.get("attributes", {}).get("POSITION")) is not None:
                    vertices += int(accessors[i]["count"])
                if (i := prim.get("indices")) is not None:
                    triangles += int(accessors[i]["count"]) // 3
        return vertices, triangles
    except (ValueError, KeyError, IndexError, TypeError, AttributeError, struct.error):
        return 0, 0  # not glTF as read here: Open3D says what is wrong with it


def _file_counts(p: Path) -> tuple[int, int]:
    """(vertices or points, triangles) as far as the file tells without loading it; 0 where it does not."""
    suffix, size = p.suffix.lower(), p.stat().st_size
    if suffix == ".ply":
        return _ply_counts(p)
    if suffix == ".off":
        return _off_counts(p)
    if suffix == ".stl":
        return _stl_counts(p, size)
    if suffix in (".gltf", ".glb"):
        return _gltf_counts(p)
    if suffix == ".pcd":
        m = _PCD_POINTS.search(_header(p))
        return (int(m.group(1)) if m else 0), 0
    if suffix == ".obj":
        if size < MAX_POINTS * MIN_TEXT_BYTES["obj"]:
            return 0, 0
        vertices, faces = _count_tokens(p, (b"\nv ", b"\nf "))
        return vertices, faces
    if size < MAX_POINTS * MIN_TEXT_BYTES["xyz"]:  # .xyz, .xyzn, .xyzrgb, .pts: a point a line
        return 0, 0
    return _count_tokens(p, (b"\n",))[0], 0


def check_size(path: str | Path, *, what: str = "vertices") -> None:
    """GeometryError if the file holds more vertices (``what``: points) or triangles than
    :data:`~shared.messages.MAX_POINTS`, as read from its header or counted in its text, never loaded."""
    p = Path(path)
    vertices, triangles = _file_counts(p)
    for n, name in ((vertices, what), (triangles, "triangles")):
        if n > MAX_POINTS:
            raise GeometryError(f"{p}: {n:,} {name}, more than the {MAX_POINTS:,} a mesh or cloud may have "
                                "(decimate it first)")


PLY_MAGIC = b"ply"  # the first line of every PLY file


def _head(path: Path, n: int) -> bytes:
    with open(path, "rb") as f:
        return f.read(n)


def load_mesh(path: str | Path, units: Units = "auto") -> Mesh:
    """Read a triangle mesh and return it in metres; GeometryError names the file and the problem."""
    import open3d as o3d

    p = Path(path)
    if p.suffix.lower() not in MESH_SUFFIXES:
        raise GeometryError(f"{p}: unsupported mesh format {p.suffix!r} (use one of {sorted(MESH_SUFFIXES)})")
    if not p.is_file():
        raise GeometryError(f"{p}: no such mesh file")
    check_size(p)
    if p.suffix.lower() == ".ply" and _head(p, len(PLY_MAGIC)) != PLY_MAGIC:
        # Open3D's PLY reader prints its own "RPly: Wrong magic number" on such a file, whatever the verbosity
        raise GeometryError(f"{p}: not a PLY file (a PLY file begins with the line 'ply')")
    # Open3D prints a warning and returns an empty mesh on a bad file instead of raising.
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        m = o3d.io.read_triangle_mesh(str(p))
    v = np.asarray(m.vertices, dtype=np.float64)
    t = np.asarray(m.triangles, dtype=np.int32)
    if len(v) == 0 or len(t) == 0:
        raise GeometryError(f"{p}: not a readable triangle mesh (no vertices or no triangles)")
    if not np.isfinite(v).all():
        raise GeometryError(f"{p}: vertices hold NaN or inf")
    scale = detect_scale(_extent(v), units, what=str(p))
    return Mesh(v * scale, t, p.stem)


def load_point_cloud(path: str | Path, units: Units = "auto") -> tuple[np.ndarray, np.ndarray | None]:
    """Read a point cloud (or a mesh's vertices) → (points (N, 3) float64 in metres, normals or None)."""
    import open3d as o3d

    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in CLOUD_SUFFIXES | MESH_SUFFIXES:
        raise GeometryError(f"{p}: unsupported point-cloud format {suffix!r}")
    if not p.is_file():
        raise GeometryError(f"{p}: no such point-cloud file")
    check_size(p, what="points")
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        if suffix in MESH_SUFFIXES - CLOUD_SUFFIXES:
            m = o3d.io.read_triangle_mesh(str(p))
            pts, nrm = np.asarray(m.vertices, np.float64), None
        else:
            c = o3d.io.read_point_cloud(str(p))
            pts = np.asarray(c.points, np.float64)
            nrm = np.asarray(c.normals, np.float64) if c.has_normals() else None
    if len(pts) == 0:
        raise GeometryError(f"{p}: not a readable point cloud (no points)")
    if not np.isfinite(pts).all():
        raise GeometryError(f"{p}: points hold NaN or inf")
    scale = detect_scale(_extent(pts), units, what=str(p))
    return pts * scale, nrm


def save_mesh(path: str | Path, mesh: Mesh) -> None:
    """Write a mesh (format from the suffix); raises GeometryError if Open3D cannot."""
    import open3d as o3d

    p = Path(path)
    m = mesh.to_open3d()
    m.compute_triangle_normals()  # STL stores facet normals and refuses to write without them
    if not o3d.io.write_triangle_mesh(str(p), m):
        raise GeometryError(f"{p}: could not write mesh")


def save_point_cloud(path: str | Path, points: np.ndarray, normals: np.ndarray | None = None) -> None:
    """Write a point cloud (PLY/PCD from the suffix)."""
    import open3d as o3d

    c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    if normals is not None:
        c.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    if not o3d.io.write_point_cloud(str(path), c):
        raise GeometryError(f"{path}: could not write point cloud")


def bodies_dir() -> Path:
    """The bundled body meshes (the mannequin core and development targets)."""
    return Path(__file__).resolve().parent.parent / "data" / "bodies"
