"""Message schemas: round trips, zero-copy arrays, and one PayloadError for every kind of bad payload."""

import math

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from shared import messages as m
from shared.errors import PayloadError


def cloud(n=10, normals=True, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3)).astype(np.float32)
    nr = rng.normal(size=(n, 3)).astype(np.float32) if normals else None
    return m.CloudFrame(seq=3, stamp_ns=10, frame_id="mannequin", source="virtual",
                        points=m.NDArray.from_numpy(p), normals=None if nr is None else m.NDArray.from_numpy(nr))


def mesh():
    return m.MeshData(vertices=m.NDArray.from_numpy(np.eye(3)), triangles=m.NDArray.from_numpy(
        np.array([[0, 1, 2]], np.int32)), name="tri")


EXAMPLES = [
    m.BridgeState(seq=1, stamp_ns=2, mono_ns=3, mode="active", measured_kpa=[1.0, 2.0], setpoint_kpa=[1.5, 2.0],
                  duty=[0.1, -0.2], settled=True, faults=["overpressure:chest"]),
    m.SetpointRequest(pressure_kpa=[1.0, 2.0, 3.0, 4.0], source="test", request_id="r1"),
    m.SetpointReply(accepted=False, reason="chest above 20 kPa", request_id="r1"),
    m.EstopRequest(action="reset", source="operator"),
    m.EstopReply(engaged=False),
    m.Event(stamp_ns=5, service="bridge", kind="fault", code="overpressure", message="chest 26 kPa", severity="critical"),
    m.ServiceStatus(service="bridge", rig="sim", stamp_ns=1, info={"frames": 10, "port": "/dev/pts/3"}),
    cloud(),
    m.CaptureRequest(after_ns=123, n_frames=3, timeout_s=2.5),
    m.CaptureReply(ok=True, frame=cloud(normals=False)),
    mesh(),
    m.SimSurface(seq=1, stamp_ns=1, mesh=mesh(), pressure_kpa=[0.0, 1.0]),
    m.JobSubmit(target_path="/tmp/t.ply", solver="gds", options={"delta_kpa": 1.0, "icp": True}, initial_kpa=[0, 0]),
    m.JobSubmit(target=mesh(), target_name="inline"),
    m.JobCancel(job_id="j1"),
    m.JobStatusQuery(),
    m.JobReply(ok=True, job=m.JobStatus(job_id="j1", state="running", D=0.5, mean_err_mm=3.0)),
    m.JobProgress(job_id="j1", stamp_ns=1, actuation=4, step=1, kind="probe", a_kpa=[1.0], D=0.1, mean_err_mm=2.0,
                  max_err_mm=9.0, d=[0.1], pose=[float(x) for x in np.eye(4).ravel()]),
    m.JobResult(job_id="j1", state="done", solver="hybrid", actuations=12, steps=3, a_opt_kpa=[1.0],
                D_history=[1.0, 0.5], mean_err_history_mm=[4.0, 3.0], wall_s=1.5),
]


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda x: type(x).__name__)
def test_round_trip(msg):
    back = m.decode(m.encode(msg), type(msg))
    assert back == msg
    assert back.schema == m.SCHEMA_VERSION


def test_job_requests_dispatch_on_their_tag():
    for msg in (m.JobSubmit(target_path="x.ply"), m.JobCancel(job_id="a"), m.JobStatusQuery(job_id="b")):
        assert type(m.decode(m.encode(msg), m.JobRequest)) is type(msg)
    for msg in (EXAMPLES[-2], EXAMPLES[-1]):
        assert type(m.decode(m.encode(msg), m.OptimizerUpdate)) is type(msg)


def test_arrays_decode_without_a_copy():
    payload = m.encode(cloud(1000))
    frame = m.decode(payload, m.CloudFrame)
    pts = frame.points_np()
    assert pts.dtype == np.float32 and pts.shape == (1000, 3)
    assert not pts.flags.writeable  # a view on the received bytes
    assert frame.points.data.obj is payload  # ... of the payload itself, not of a copy
    assert np.shares_memory(pts, np.frombuffer(payload, np.uint8))


def test_big_endian_and_non_contiguous_arrays_are_normalised():
    a = np.arange(12, dtype=">f8").reshape(3, 4)[:, :3]
    nd = m.decode(m.encode(m.NDArray.from_numpy(a)), m.NDArray)
    assert nd.dtype == "<f8"
    np.testing.assert_array_equal(nd.to_numpy(), a)


def _raw(msg):
    return msgspec.msgpack.decode(m.encode(msg))


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.update(schema=99), "schema"),
    (lambda d: d.update(measured_kpa=[1.0, float("nan")]), "measured_kpa"),
    (lambda d: d.update(setpoint_kpa=[1.0]), "setpoint_kpa"),
    (lambda d: d.update(duty=[0.1, 3.0]), "duty"),
    (lambda d: d.update(seq=-1), "seq"),
    (lambda d: d.update(mode="flying"), "mode"),
    (lambda d: d.pop("stamp_ns"), "stamp_ns"),
])
def test_bad_bridge_state_names_the_field(mutate, field):
    d = _raw(EXAMPLES[0])
    mutate(d)
    with pytest.raises(PayloadError, match=field):
        m.decode(msgspec.msgpack.encode(d), m.BridgeState)


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d["points"].update(shape=[11, 3]), "data"),
    (lambda d: d["points"].update(shape=[5, 6]), "points"),
    (lambda d: d["points"].update(dtype="<c16"), "dtype"),
    (lambda d: d["normals"].update(shape=[5, 3], data=d["normals"]["data"][:60]), "normals"),
])
def test_bad_cloud_arrays_are_rejected(mutate, field):
    d = _raw(cloud())
    mutate(d)
    with pytest.raises(PayloadError, match=field):
        m.decode(msgspec.msgpack.encode(d), m.CloudFrame)


def test_non_finite_points_are_rejected():
    p = np.zeros((4, 3), np.float32)
    p[2, 1] = np.inf
    d = _raw(cloud(4))
    d["points"]["data"] = p.tobytes()
    with pytest.raises(PayloadError, match="points.*non-finite"):
        m.decode(msgspec.msgpack.encode(d), m.CloudFrame)


def test_a_non_finite_cloud_is_rejected_where_it_arrives_also_inside_a_capture_reply():
    nr = np.ones((4, 3), np.float32)
    nr[3, 0] = np.nan
    frame = m.CloudFrame(seq=1, stamp_ns=1, frame_id="mannequin", source="virtual",
                         points=m.NDArray.from_numpy(np.zeros((4, 3), np.float32)), normals=m.NDArray.from_numpy(nr))
    with pytest.raises(PayloadError, match=r"CloudFrame: invalid field: `normals` holds a non-finite value at flat index 9"):
        m.decode(m.encode(frame), m.CloudFrame)
    with pytest.raises(PayloadError, match=r"CaptureReply: invalid field: `normals` holds a non-finite"):
        m.decode(m.encode(m.CaptureReply(ok=True, frame=frame)), m.CaptureReply)
    m.decode(m.encode(m.CaptureReply(ok=False, reason="busy")), m.CaptureReply)  # no frame: nothing to check


def test_the_buffered_encoder_gives_the_same_bytes_and_reuses_its_buffer():
    enc = m.BufferedEncoder()
    big, small = cloud(500), cloud(3, seed=1)
    first = enc.encode(big)
    assert bytes(first) == m.encode(big)
    again = enc.encode(small)
    assert again is first and bytes(again) == m.encode(small)  # the same buffer, now the smaller message
    assert m.decode(bytes(again), m.CloudFrame) == m.decode(m.encode(small), m.CloudFrame)


def test_out_of_range_pressure_and_capture_fields():
    with pytest.raises(PayloadError, match=r"pressure_kpa\[1\]"):
        m.decode(msgspec.msgpack.encode({"pressure_kpa": [1.0, 5000.0]}), m.SetpointRequest)
    with pytest.raises(PayloadError, match="n_frames"):
        m.decode(msgspec.msgpack.encode({"after_ns": 0, "n_frames": 0}), m.CaptureRequest)
    with pytest.raises(PayloadError, match="timeout_s"):
        m.decode(msgspec.msgpack.encode({"after_ns": 0, "timeout_s": -1.0}), m.CaptureRequest)
    with pytest.raises(PayloadError, match="target"):
        m.decode(msgspec.msgpack.encode({"type": "submit"}), m.JobRequest)
    with pytest.raises(PayloadError, match="triangles"):
        d = _raw(mesh())
        d["triangles"]["data"] = np.array([[0, 1, 7]], np.int32).tobytes()
        m.decode(msgspec.msgpack.encode(d), m.MeshData)
    with pytest.raises(PayloadError, match="D"):
        d = _raw(EXAMPLES[-2])
        d["D"] = float("nan")
        m.decode(msgspec.msgpack.encode(d), m.JobProgress)


MESSAGE_TYPES = [m.BridgeState, m.SetpointRequest, m.CloudFrame, m.CaptureRequest, m.JobRequest, m.JobResult,
                 m.SimSurface, m.Event, m.OptimizerUpdate]


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=512), type_index=st.integers(0, len(MESSAGE_TYPES) - 1))
def test_random_bytes_only_raise_payload_error(data, type_index):
    try:
        m.decode(data, MESSAGE_TYPES[type_index])
    except PayloadError:
        pass


@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_mutated_valid_payloads_only_raise_payload_error(data):
    msg = data.draw(st.sampled_from(EXAMPLES))
    raw = bytearray(m.encode(msg))
    for _ in range(data.draw(st.integers(1, 4))):
        raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    try:
        m.decode(bytes(raw), type(msg))
    except PayloadError:
        pass


finite = st.floats(min_value=-100.0, max_value=999.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(k=st.integers(1, 16), data=st.data())
def test_bridge_state_round_trip_property(k, data):
    vec = st.lists(finite, min_size=k, max_size=k)
    msg = m.BridgeState(seq=data.draw(st.integers(0, 2**63 - 1)), stamp_ns=data.draw(st.integers(0, 2**63 - 1)),
                        mono_ns=0, mode=data.draw(st.sampled_from(["inactive", "active", "fault", "estop"])),
                        measured_kpa=data.draw(vec), setpoint_kpa=data.draw(vec),
                        duty=data.draw(st.lists(st.floats(-1, 1), min_size=k, max_size=k)))
    assert m.decode(m.encode(msg), m.BridgeState) == msg


@settings(max_examples=100, deadline=None)
@given(arr=hnp.arrays(np.float32, hnp.array_shapes(min_dims=2, max_dims=2, min_side=0, max_side=50).map(
    lambda s: (s[0], 3)), elements=st.floats(-10, 10, width=32)))
def test_cloud_round_trip_property(arr):
    msg = m.CloudFrame(seq=0, stamp_ns=0, frame_id="scanner", source="t", points=m.NDArray.from_numpy(arr))
    back = m.decode(m.encode(msg), m.CloudFrame)
    np.testing.assert_array_equal(back.points_np(), arr)
    assert all(math.isfinite(x) for x in back.points_np().ravel())
