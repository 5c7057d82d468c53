"""Foxglove outputs: the MCAP file read back with the mcap reader (every
frame's pose, decoded with the schema the file carries), a file whose writer
was never closed, and the live server to a WebSocket client on localhost."""

import json
import shutil

import numpy as np
import pytest

pytest.importorskip("foxglove")
mcap_reader = pytest.importorskip("mcap.reader")
from abot_cli import main  # noqa: E402
from abot_edge.foxglove_sink import FoxgloveSink, parse_host_port  # noqa: E402
from abot_edge.reconstructor import FrameResult  # noqa: E402
from abot_edge.se3 import quat_xyzw_to_rot  # noqa: E402
from abot_edge.trajectory import read_tum  # noqa: E402


def decoder(schema):
    """A protobuf message class from the FileDescriptorSet an MCAP schema carries."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def read_messages(path, streaming=False):
    with open(path, "rb") as f:
        if streaming:  # a file without its summary (a killed writer): read records until they end
            out, schemas, channels = [], {}, {}
            try:
                for rec in mcap_reader.StreamReader(f, skip_magic=False).records:
                    name = type(rec).__name__
                    if name == "Schema":
                        schemas[rec.id] = rec
                    elif name == "Channel":
                        channels[rec.id] = rec
                    elif name == "Message":
                        ch = channels[rec.channel_id]
                        out.append((schemas[ch.schema_id], ch, rec))
            except Exception:  # the truncated tail
                pass
            return out
        return list(mcap_reader.make_reader(f).iter_messages())


def frame(i, rng, dense=True):
    T = np.eye(4)
    T[:3, 3] = [0.1 * i, 0.02 * i, 0.0]
    H, W = 12, 16
    return FrameResult(
        index=i,
        timestamp=100.0 + i / 15,
        T_world_cam=T,
        image=rng.random((H, W, 3)).astype(np.float32),
        points_world=rng.normal(size=(H, W, 3)).astype(np.float32) if dense else None,
        conf=rng.random((H, W)).astype(np.float32) if dense else None,
    )


def test_run_writes_an_mcap_with_every_frames_pose(tiny_package, tmp_path):
    out = tmp_path / "o"
    path = tmp_path / "run.mcap"
    args = ["run", "sim:room?frames=10", "--model", str(tiny_package), "--out", str(out), "--mcap", str(path)]
    assert main([*args, "--conf", "0.0", "--track-refine", "off"]) == 0
    msgs = read_messages(path)
    by_topic = {}
    for schema, ch, m in msgs:
        by_topic.setdefault(ch.topic, []).append((schema, m))
    assert {ch for ch in by_topic} == {"/abot/pose", "/tf", "/abot/image", "/abot/points"}
    t, T = read_tum(out / "trajectory_tum.txt")
    assert len(by_topic["/abot/pose"]) == len(t) == 10
    for (schema, m), ti, Ti in zip(by_topic["/abot/pose"], t, T, strict=True):
        assert schema.name == "foxglove.PoseInFrame"
        p = decoder(schema).FromString(m.data)
        assert m.log_time == round(ti * 1e9)
        np.testing.assert_allclose([p.pose.position.x, p.pose.position.y, p.pose.position.z], Ti[:3, 3], atol=1e-6)
        o = p.pose.orientation
        np.testing.assert_allclose(quat_xyzw_to_rot([o.x, o.y, o.z, o.w]), Ti[:3, :3], atol=1e-6)
    schema, m = by_topic["/abot/points"][0]
    cloud = decoder(schema).FromString(m.data)
    assert cloud.point_stride == 16 and len(cloud.data) % 16 == 0 and cloud.frame_id == "world"
    s = json.loads((out / "summary.json").read_text())
    assert s["foxglove"]["frames"] == 10 and s["foxglove"]["point_clouds"] == 10


def test_an_unclosed_mcap_keeps_every_flushed_frame(tmp_path, rng):
    path = tmp_path / "live.mcap"
    sink = FoxgloveSink(path)
    for i in range(5):
        sink.log(frame(i, rng, dense=i % 2 == 0))
    killed = tmp_path / "killed.mcap"
    shutil.copyfile(path, killed)  # the bytes on disk as a SIGKILL would leave them: no summary, no footer
    sink.close()
    poses = [m for _, ch, m in read_messages(killed, streaming=True) if ch.topic == "/abot/pose"]
    assert len(poses) == 5
    assert len([1 for _, ch, _ in read_messages(path) if ch.topic == "/abot/points"]) == 3


def test_live_server_sends_poses_to_a_client_and_a_silent_client_does_not_stall(rng):
    ws_client = pytest.importorskip("websockets.sync.client")
    sink = FoxgloveSink(live="127.0.0.1:0", backlog=8)
    try:
        with ws_client.connect(f"ws://127.0.0.1:{sink.port}", subprotocols=["foxglove.sdk.v1"]) as ws:
            info = json.loads(ws.recv(timeout=5))
            assert info["op"] == "serverInfo"
            chans = {}
            while "/abot/pose" not in chans:
                msg = json.loads(ws.recv(timeout=5))
                if msg["op"] == "advertise":
                    chans.update({c["topic"]: c for c in msg["channels"]})
            assert chans["/abot/pose"]["schemaName"] == "foxglove.PoseInFrame"
            ws.send(
                json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": chans["/abot/pose"]["id"]}]})
            )
            got = None
            for i in range(200):
                sink.log(frame(i, rng, dense=False))
                try:
                    data = ws.recv(timeout=0.05)
                except TimeoutError:
                    continue
                if isinstance(data, bytes) and data[0] == 1:  # MessageData: opcode, subscription id, log time, payload
                    got = data
                    break
            assert got is not None and int.from_bytes(got[1:5], "little") == 7
            # a client that stops reading: the bounded queue drops for it, logging goes on
            for i in range(2000):
                sink.log(frame(i, rng, dense=False))
            assert sink.stats["frames"] >= 2000
    finally:
        sink.close()


def test_live_address_parsing():
    assert parse_host_port(None) == ("127.0.0.1", 8765)
    assert parse_host_port("9000") == ("127.0.0.1", 9000)
    assert parse_host_port("0.0.0.0:9001") == ("0.0.0.0", 9001)
    from abot_edge import InputError

    with pytest.raises(InputError, match="HOST:PORT"):
        parse_host_port("host:port")
