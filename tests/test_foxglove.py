"""The live view in Foxglove over the real ``foxglove-sdk`` WebSocket server, read by a
client speaking Foxglove's WebSocket protocol (serverInfo, advertise, subscribe, binary
message data): each channel's payloads decode against the schema the server advertised
(protobuf FileDescriptorSets for the well-known schemas, JSON Schema for the JSON
channels) and carry the values the service published."""

from __future__ import annotations

import base64
import json
import math
import re
import signal
import struct
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import cv2
import jsonschema
import numpy as np
import pytest
from conftest import free_port, journal_event_count, query_json, sigint_not_ignored, wait_until
from mcap.reader import make_reader
from test_service import PAPER, Mission
from test_sim_mavproxy import Lines

pytest.importorskip("foxglove")
websockets_sync = pytest.importorskip("websockets.sync.client")
from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory

from robustloc.bridges import keys
from robustloc.bridges.camera import Equirectangular360
from robustloc.bridges.frames import FrameMeta, encode_frame
from robustloc.bridges.geodesy import ARDUPILOT_SITL_HOME, local_to_geodetic
from robustloc.bridges.messages import Estimate, Plan
from robustloc.bridges.zenoh_session import ZenohSettings, open_session
from robustloc.demo import DemoOptions, run_demo_mission
from robustloc.errors import ConfigError
from robustloc.graphs.criteria import parse_criterion
from robustloc.graphs.planner import candidate_headings
from robustloc.service import foxglove as fx
from robustloc.service.daemon import Service
from robustloc.sim.render import render_frame

SCHEMAS = Path(__file__).resolve().parents[1] / "docs" / "schemas"
#: the SDK's name for the ws-protocol (identical to foxglove.websocket.v1, which older clients offer)
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
OP_MESSAGE_DATA = 1
#: the SDK's status when a subscribe names a channel it has not put in the client's map yet
UNKNOWN_CHANNEL = re.compile(r"Unknown channel ID: (\d+)$")
MAX_RESUBSCRIBES = 20   # per channel
RESUBSCRIBE_PAUSE = 0.005   # s, times the attempt: 1 s in all after 20
CAMERA = Equirectangular360(360, 60)



def _message_class(name: str, schema: bytes):
    """The message class of a channel's advertised protobuf schema (a FileDescriptorSet),
    from one descriptor pool for every channel: a file the pool holds already (the Foxglove
    schemas' shared ones, ``foxglove/Pose.proto`` and the like) is taken as it is when the
    advertised one is the same, byte for byte. A pool a channel, each with its own copy of
    the shared files, crashed upb twice in full runs on 2026-12-17 (a segfault in
    MessageToDict reading a nested message's DESCRIPTOR, the service's threads encoding
    beside it), with every pool kept alive; a schema that differs from the pool's file of
    its name gets a pool of its own."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema)
    with _POOL_LOCK:
        pool = _POOL
        for f in fds.file:
            try:
                have = pool.FindFileByName(f.name)
            except KeyError:
                pool.Add(f)
                continue
            held = descriptor_pb2.FileDescriptorProto()
            have.CopyToProto(held)
            if held != f:   # another schema of that name: a pool of its own, kept alive
                pool = descriptor_pool.DescriptorPool()
                for g in fds.file:
                    pool.Add(g)
                _OTHER_POOLS.append(pool)
                break
        return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


#: the one pool of :func:`_message_class`, and the pools of schemas that differ from it
_POOL = descriptor_pool.DescriptorPool()
_POOL_LOCK = threading.Lock()
_OTHER_POOLS: list[object] = []


class WsClient:
    """A Foxglove WebSocket client: subscribes to every channel as it is advertised and
    decodes each binary message-data frame against its channel's advertised schema.

    A subscribe the server refuses as "Unknown channel ID" for a channel it advertised
    (and has not unadvertised) is sent again: foxglove-sdk's server sends a new channel's
    advertise before it enters the channel in the client's map, so a client that
    subscribes at once can be refused under load (``refused`` lists those channel ids)."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.ws = None
        self._open = threading.Event()
        self.server_info: dict | None = None
        self.channels: dict[int, dict] = {}    # channel id -> advertised channel
        self.subs: dict[int, int] = {}         # subscription id -> channel id
        self.messages: dict[str, list] = defaultdict(list)   # topic -> [(log_time ns, decoded)]
        self.errors: list[str] = []
        self.refused: list[int] = []           # channel ids whose subscribe the server refused (then sent again)
        self._gone: set[int] = set()           # channel ids unadvertised
        self._decoders: dict[int, object] = {}
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        assert self._open.wait(10), f"no WebSocket connection: {self.errors}"

    def _decoder(self, ch: dict):
        if ch["encoding"] == "protobuf":
            cls = _message_class(ch["schemaName"], base64.b64decode(ch["schema"]))

            def decode(data: bytes) -> dict:
                msg = cls()
                msg.ParseFromString(data)
                assert msg.SerializeToString() == data or msg.ByteSize() == len(data)
                return json_format.MessageToDict(msg, preserving_proto_field_name=True)
            return decode
        assert ch["encoding"] == "json", ch
        schema = json.loads(ch["schema"]) if ch.get("schema") else None

        def decode_json(data: bytes) -> dict:
            obj = json.loads(data)
            if schema:
                jsonschema.validate(obj, schema)
            return obj
        return decode_json

    def _run(self) -> None:
        try:
            with websockets_sync.connect(f"ws://127.0.0.1:{self.port}", subprotocols=SUBPROTOCOLS,
                                         open_timeout=10) as ws:
                self.ws = ws
                self._open.set()
                self._read(ws)
        except Exception as exc:  # noqa: BLE001 - the connection closes at the end of the test
            if "1000" not in str(exc) and "closed" not in str(exc).lower():
                self.errors.append(repr(exc))

    def _read(self, ws) -> None:
        for frame in ws:
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "serverInfo":
                    self.server_info = msg
                elif msg["op"] == "advertise":
                    subs = []
                    with self._lock:
                        for ch in msg["channels"]:
                            self.channels[ch["id"]] = ch
                            sid = len(self.subs) + 1
                            self.subs[sid] = ch["id"]
                            subs.append({"id": sid, "channelId": ch["id"]})
                    # at once, as the Foxglove app does; the decoders are made before the next frame is read
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    for ch in msg["channels"]:
                        self._decoders[ch["id"]] = self._decoder(ch)
                elif msg["op"] == "unadvertise":
                    with self._lock:
                        self._gone.update(msg["channelIds"])
                elif msg["op"] == "status" and (m := UNKNOWN_CHANNEL.match(msg.get("message", ""))):
                    cid = int(m[1])
                    with self._lock:
                        self.refused.append(cid)
                        again = [{"id": sid, "channelId": c} for sid, c in self.subs.items()
                                 if c == cid and cid in self.channels and cid not in self._gone
                                 and self.refused.count(cid) <= MAX_RESUBSCRIBES]
                    if again:   # after a pause: the server enters the channel once its thread runs again
                        time.sleep(RESUBSCRIBE_PAUSE * self.refused.count(cid))
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": again}))
                    else:
                        self.errors.append(f"subscribe refused: {msg['message']}")
                continue
            op, sid, log_time = struct.unpack_from("<BIQ", frame)
            if op != OP_MESSAGE_DATA:
                continue
            with self._lock:
                cid = self.subs[sid]
                topic = self.channels[cid]["topic"]
            try:
                decoded = self._decoders[cid](frame[13:])
            except Exception as exc:  # noqa: BLE001 - collected, the test fails on it
                self.errors.append(f"{topic}: {exc!r}")
                continue
            with self._lock:
                self.messages[topic].append((log_time, decoded))

    def topics(self) -> set[str]:
        with self._lock:
            return {ch["topic"] for ch in self.channels.values()}

    def latest(self, topic: str):
        with self._lock:
            return self.messages[topic][-1][1] if self.messages[topic] else None

    def close(self) -> None:
        if self.ws is not None:
            self.ws.close()
        self._thread.join(5)


def _validate(obj: dict, name: str) -> None:
    jsonschema.validate(obj, json.loads((SCHEMAS / f"{name}.schema.json").read_text()))


def test_serve_hook_streams_every_channel_with_payloads_that_decode(tmp_path):
    # long enough for the source to enter: before, its covariance is unknown (no ellipse)
    m = Mission(tmp_path, steps=60, plan_candidates=fx.FAN_CANDIDATES)   # as serve --foxglove sets it
    view = fx.FoxgloveView(0, record=tmp_path / "live.mcap")
    client = None
    try:
        with view, Service(m.config, session=m.pair.a) as svc:
            svc.add_listener(view.publish)   # what `serve --foxglove` does
            subs = fx.subscribe(view, m.pair.b, "robustloc", service=False)   # the truth, where it is known
            client = WsClient(view.port)
            initial = (fx.SCENE, fx.TF, fx.LOG, fx.METRICS, *fx.RAW.values())
            assert wait_until(lambda: all(view.has_subscriber(t) for t in initial), 10), client.topics()
            report = wait_until(svc.waiting_report, 10)
            view.log_line("warning", report)   # what the serve loop does with it
            def refused():   # refused: diagnostics, and a log line (a put before b has heard the
                if svc.core.counters.get("rejected.bearing"):   # service's subscriber has no route: again)
                    return True
                m.pair.b.put(keys.bearing("robustloc", 1), b"{not json")
                return False
            assert wait_until(refused, 15, interval=0.5), "no bad bearing reached the service"
            m.start_sims()
            assert svc.wait(timeout=60), "mission did not complete"
            assert wait_until(lambda: len(m.estimates) >= 8, 10)
            last = m.estimates[-1]
            assert last.source is not None and last.source_cov is not None, last
            want = {fx.SCENE, fx.TF, fx.LOG, fx.METRICS, *fx.RAW.values(), fx.vehicle_topic(1, "fix"),
                    fx.vehicle_topic(1, "fix_true")}

            def scene_source():
                scene = client.latest(fx.SCENE)
                ents = {} if scene is None else {e["id"]: e for e in scene["entities"]}
                if "source/estimate" not in ents:
                    return None
                pos = ents["source/estimate"]["spheres"][0]["pose"]["position"]
                return pos.get("x", 0.0), pos.get("y", 0.0)

            def settled():   # every channel heard, and the scene drawn after the last estimate
                got = {t for t in want if client.messages[t]}
                est = client.latest(fx.RAW["estimate"])
                return got == want and est is not None and est["step"] == last.step and \
                    scene_source() == pytest.approx(last.source, abs=1e-12)
            assert wait_until(settled, 15), (want - {t for t in want if client.messages[t]}, client.errors)
            for s in subs:
                s.undeclare()
        m.stop_sims()
    finally:
        if client is not None:
            client.close()
        m.close()
    assert not client.errors, client.errors
    assert client.server_info["name"] == "robustloc"
    ch = {c["topic"]: c for c in client.channels.values()}
    assert ch[fx.SCENE]["schemaName"] == "foxglove.SceneUpdate" and ch[fx.SCENE]["encoding"] == "protobuf"
    assert ch[fx.vehicle_topic(1, "fix")]["schemaName"] == "foxglove.LocationFix"
    assert ch[fx.LOG]["schemaName"] == "foxglove.Log" and ch[fx.TF]["schemaName"] == "foxglove.FrameTransforms"

    # the JSON channels: the payloads as published, valid against docs/schemas
    est = client.latest(fx.RAW["estimate"])
    _validate(est, "estimate")
    assert Estimate.from_dict(est) == last
    _validate(client.latest(fx.RAW["plan"]), "plan")
    _validate(client.latest(fx.RAW["diagnostics"]), "diagnostics")

    # metrics: sigma of the last estimate's covariance, error against the true source
    metrics = client.latest(fx.METRICS)
    lam = np.linalg.eigvalsh(np.asarray(last.source_cov))
    assert metrics["step"] == last.step and metrics["observable"] is last.observable
    assert metrics["sigma_max"] == pytest.approx(math.sqrt(lam[1]), rel=1e-9)
    assert metrics["sigma_min"] == pytest.approx(math.sqrt(lam[0]), rel=1e-6)
    assert metrics["error"] == pytest.approx(math.dist(last.source, PAPER.source), rel=1e-9)

    # the scene: the estimate and its ellipse where the service put them, in the NED frame
    scene = client.latest(fx.SCENE)
    ents = {e["id"]: e for e in scene["entities"]}
    assert {"source/estimate", "source/true", "vehicle-1/believed", "vehicle-1/true"} <= set(ents)
    src = ents["source/estimate"]
    assert src["frame_id"] == fx.WORLD_FRAME
    pos = src["spheres"][0]["pose"]["position"]
    assert (pos.get("x", 0.0), pos.get("y", 0.0)) == pytest.approx(last.source, abs=1e-12)
    ell = np.array([[p.get("x", 0.0), p.get("y", 0.0)] for p in src["lines"][0]["points"]])
    d = ell - np.asarray(last.source)
    maha = np.einsum("ij,jk,ik->i", d, np.linalg.inv(np.asarray(last.source_cov)), d)
    assert maha == pytest.approx(fx.ELLIPSE_SIGMA ** 2, rel=1e-6)   # every point on the 3-sigma ellipse
    believed = ents["vehicle-1/believed"]["lines"][0]["points"]
    assert (believed[-1].get("x", 0.0), believed[-1].get("y", 0.0)) == pytest.approx(last.poses[1][:2], abs=1e-12)
    assert len(ents["vehicle-1/true"]["lines"][0]["points"]) > 5
    # the candidates of the last plan: every 5th heading of the 360-grid, a segment each from the
    # vehicle, the best-scored (by the criterion used) in the scale's best colour, the worst in its worst
    plan = m.plans[-1]
    assert Plan.from_dict(client.latest(fx.RAW["plan"])) == plan
    assert np.array_equal(plan.candidates, candidate_headings(360)[::5]) and len(plan.candidate_scores) == 72
    sign = -1.0 if parse_criterion(plan.criterion).maximise else 1.0   # sign * score: the lower the better
    scores = sign * np.array([np.nan if v is None else v for v in plan.candidate_scores])
    assert np.isfinite(scores).sum() > 36
    fan = ents["vehicle-1/candidates"]["lines"][0]
    pts = np.array([[p.get("x", 0.0), p.get("y", 0.0)] for p in fan["points"]])
    assert pts.shape == (144, 2) and fan.get("type") == "LINE_LIST"
    assert pts[0::2] == pytest.approx(np.tile(last.poses[1][:2], (72, 1)), abs=1e-12)
    ray = pts[1::2] - pts[0::2]
    assert np.arctan2(ray[:, 1], ray[:, 0]) == pytest.approx(np.array(plan.candidates), abs=1e-9)
    cols = np.array([[c.get("r", 0.0), c.get("g", 0.0), c.get("b", 0.0)] for c in fan["colors"][0::2]])
    assert cols[np.nanargmin(scores)] == pytest.approx(fx.FAN_COLORS[-1], abs=1e-6)
    assert cols[np.nanargmax(scores)] == pytest.approx(fx.FAN_COLORS[0], abs=1e-6)
    tf = client.latest(fx.TF)["transforms"][0]
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == (fx.DISPLAY_FRAME, fx.WORLD_FRAME)

    # the map: the estimated position through the home origin
    fix = client.latest(fx.vehicle_topic(1, "fix"))
    lat, lon = local_to_geodetic(last.poses[1][0], last.poses[1][1], *ARDUPILOT_SITL_HOME[:2])
    assert (fix["latitude"], fix["longitude"]) == pytest.approx((lat, lon), abs=1e-12)

    # the recording: the same channels, the same schemas, what the client saw last recorded last
    with (tmp_path / "live.mcap").open("rb") as fh:
        recorded = defaultdict(list)
        schemas = {}
        for schema, channel, message in make_reader(fh).iter_messages():
            recorded[channel.topic].append(message.data)
            schemas[channel.topic] = (schema.name, channel.message_encoding)
    assert want <= set(recorded), want - set(recorded)
    assert schemas[fx.SCENE] == ("foxglove.SceneUpdate", "protobuf")
    assert schemas[fx.vehicle_topic(1, "fix")] == ("foxglove.LocationFix", "protobuf")
    assert Estimate.from_dict(json.loads(recorded[fx.RAW["estimate"]][-1])) == last
    assert len(recorded[fx.METRICS]) == len(client.messages[fx.METRICS])   # every estimate's metrics

    # the log: the waiting line
    logs = [msg for _t, msg in client.messages[fx.LOG]]
    assert any("waiting for the heartbeat of vehicle 1" in msg["message"] and msg["level"] == "WARNING"
               for msg in logs), logs
    assert any(msg["message"].startswith("rejected bearing") for msg in logs), logs


def test_view_over_zenoh_forwards_camera_frames_and_health(tmp_path):
    """``robustloc view``'s loop on a session of its own: the service's outputs from Zenoh
    (the latest at once from its cache, the mission being over), camera frames as
    CompressedImage and the service's health in the log."""
    m = Mission(tmp_path, steps=3)
    rng = np.random.default_rng(0)
    frame = encode_frame(render_frame(0.3, CAMERA, rng), FrameMeta(time=1.0, vehicle=2, camera=CAMERA, seq=1))
    # a camera, as the SITL publishes it, on the session the operator connects to (peers do not forward)
    camera = m.pair.a.declare_publisher(keys.camera("robustloc", 2))
    stop = threading.Event()
    view = fx.FoxgloveView(0, name="robustloc view")
    client = None
    try:
        with Service(m.config, session=m.pair.a) as svc:
            m.start_sims()
            assert svc.wait(timeout=60), "mission did not complete"
            assert wait_until(lambda: len(m.estimates) >= 3, 10)
            # the operator's process: its own session, connected to the service's
            with open_session(ZenohSettings(connect=(m.pair.endpoint,))) as operator, view:
                client = WsClient(view.port)
                assert wait_until(lambda: view.has_subscriber(fx.LOG), 10), client.topics()
                runner = threading.Thread(target=fx.run_view, args=(operator, "robustloc", view, stop), daemon=True)
                runner.start()
                topic = fx.vehicle_topic(2, "camera")

                def received():   # the camera channel is advertised at the first frame, then subscribed
                    camera.put(frame)
                    return client.messages[topic] and client.messages[fx.RAW["estimate"]] and client.messages[fx.LOG]
                assert wait_until(received, 30, interval=0.05), (
                    client.topics(), {k: len(v) for k, v in client.messages.items()}, client.errors, view.dropped)
                late = WsClient(view.port)   # nothing changes any more: a late client still gets the picture
                try:
                    assert wait_until(lambda: late.messages[fx.SCENE] and late.messages[fx.vehicle_topic(1, "fix")],
                                      10), late.topics()
                    assert not late.errors, late.errors
                finally:
                    late.close()
                stop.set()
                runner.join(10)
        m.stop_sims()
    finally:
        stop.set()
        if client is not None:
            client.close()
        m.close()
    assert not client.errors, client.errors
    assert Estimate.from_dict(client.latest(fx.RAW["estimate"])) == m.estimates[-1]   # from the cache
    img = client.latest(topic)
    assert img["format"] in ("jpeg", "png") and img["frame_id"] == "vehicle-2/camera"
    pixels = cv2.imdecode(np.frombuffer(base64.b64decode(img["data"]), np.uint8), cv2.IMREAD_UNCHANGED)
    assert pixels is not None and pixels.shape[:2] == (CAMERA.height, CAMERA.width)
    logs = [msg["message"] for _t, msg in client.messages[fx.LOG]]
    assert any(line.startswith("service ok: mission completed") for line in logs), logs


def test_a_client_connected_while_channels_appear_gets_every_one():
    """300 channels made one after another on a foxglove-sdk server (as the view makes a
    vehicle's channels at its first fix or frame) while a client is connected that
    subscribes to each at its advertise, as the Foxglove app does: every channel streams to
    it. The SDK sends a new channel's advertise before the channel is in the client's map,
    so some of those subscribes are refused ("Unknown channel ID", a few percent beside
    two busy cores); the client sends them again (``WsClient.refused``)."""
    import foxglove

    ctx = foxglove.Context()
    server = foxglove.start_server(name="channels", host="127.0.0.1", port=0, context=ctx)
    client = WsClient(server.port)
    channels = []
    try:
        for i in range(300):
            channels.append(foxglove.Channel(f"/made/{i}", message_encoding="json", context=ctx))
            time.sleep(0.002)

        def every_channel_streams():   # a message again on each channel not heard yet
            missing = [ch for ch in channels if not client.messages[ch.topic()]]
            for ch in missing:
                ch.log({"n": 1})
            return not missing
        assert wait_until(every_channel_streams, 60, 0.05), (
            [ch.topic() for ch in channels if not client.messages[ch.topic()]], client.refused, client.errors)
    finally:
        client.close()
        server.stop()
    assert not client.errors, client.errors
    print(f"subscribes refused by the server and sent again: {len(client.refused)}")


def test_camera_frames_never_crowd_out_the_estimates_and_keep_one_frame_a_vehicle(tmp_path):
    """Frames far beyond the view's queue, from three vehicles, with the view's thread not
    draining (a slow scene, no client): at most one frame a vehicle is held and one queue
    item a vehicle; every estimate after them still finds room. Then, running, a client
    subscribed to a camera channel gets that vehicle's latest frame."""
    rng = np.random.default_rng(0)
    image = render_frame(0.3, CAMERA, rng)
    frames = {v: [encode_frame(image, FrameMeta(time=1.0 + k, vehicle=v, camera=CAMERA, seq=k)) for k in range(3)]
              for v in (1, 2, 3)}
    view = fx.FoxgloveView(0, name="robustloc view")
    n_frames = 3 * fx.MAX_QUEUE
    for k in range(n_frames):
        view.camera(frames[1 + k % 3][k % 3])
    assert view.dropped == 0 and view._queue.qsize() == 3
    assert len(view._frames) == 3 and view.frames_skipped == n_frames - 3
    estimate = Estimate(step=1, time=1.0, source=(1.0, 2.0), source_cov=((1.0, 0.0), (0.0, 1.0))).to_bytes()
    for _ in range(fx.MAX_QUEUE - 3):
        view.publish("estimate", estimate)
    assert view.dropped == 0 and view._queue.qsize() == fx.MAX_QUEUE
    client = None
    try:
        with view:
            assert wait_until(lambda: view._queue.qsize() == 0 and not view._frames, 30), view._queue.qsize()
            topic = fx.vehicle_topic(2, "camera")
            client = WsClient(view.port)   # subscribes to the camera channels the first frames made
            assert wait_until(lambda: view.has_subscriber(topic), 10), client.topics()

            def received():
                view.camera(frames[2][2])
                return bool(client.messages[topic])
            assert wait_until(received, 30, interval=0.05), (client.topics(), view.frames_skipped)
            assert len(view._frames) <= 3
    finally:
        if client is not None:
            client.close()
    assert not client.errors, client.errors
    assert client.latest(topic)["frame_id"] == "vehicle-2/camera"


def test_bad_flags_are_one_line_errors():
    with pytest.raises(ConfigError, match="LAT,LON"):
        fx.parse_home("north")
    with pytest.raises(ConfigError, match="LAT,LON"):
        fx.parse_home("91,0")
    with pytest.raises(ConfigError, match="TCP port"):
        fx.FoxgloveView(70000)
    with pytest.raises(ConfigError, match="--foxglove PORT or --foxglove-record"):
        fx.FoxgloveView(None)
    with pytest.raises(ConfigError, match="exists"):
        fx.FoxgloveView(None, record=Path(__file__))
    with fx.FoxgloveView(0) as a, pytest.raises(ConfigError, match="cannot serve Foxglove"):
        fx.FoxgloveView(a.port).start()


def test_shipped_layout_is_current_and_names_the_views_topics():
    shipped = json.loads((Path(__file__).resolve().parents[1] / "docs" / "foxglove-layout.json").read_text())
    assert shipped == fx.layout(), "regenerate: robustloc view --print-layout > docs/foxglove-layout.json"
    text = json.dumps(shipped)
    for topic in (fx.SCENE, fx.METRICS, fx.LOG, fx.RAW["estimate"], fx.vehicle_topic(1, "fix"),
                  fx.vehicle_topic(1, "camera")):
        assert f'"{topic}' in text, topic
    for field in ("sigma_max", "sigma_min", "error"):
        assert field in fx.METRICS_SCHEMA["properties"] and f"{fx.METRICS}.{field}" in text


def _serve(tmp_path, endpoint: str, *flags: str) -> tuple[subprocess.Popen, str]:
    """``robustloc serve`` listening on ``endpoint``, and its first output line."""
    proc = subprocess.Popen([sys.executable, "-m", "robustloc", "serve", "--zenoh-listen", endpoint,
                             "--journal", str(tmp_path / f"j{free_port()}.db"), *flags],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    return proc, proc.stdout.readline()


def _stop(proc: subprocess.Popen) -> str:
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0 and "robustloc serve: stopped cleanly" in out, out
    return out


def test_serve_with_foxglove_flag_logs_its_waiting_lines_and_forwards_camera_frames(tmp_path):
    """``robustloc serve --foxglove 0`` as an operator starts it: the WebSocket it prints
    serves the channels, the serve loop's "waiting for the heartbeat" line reaches the
    Log channel, a vehicle's camera frames (``<prefix>/<id>/camera``, as the SITL
    publishes them) arrive as CompressedImage, and SIGTERM stops both cleanly. Without
    --foxglove the daemon does not subscribe to the frames at all."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rng = np.random.default_rng(1)
    frame = encode_frame(render_frame(-1.0, CAMERA, rng), FrameMeta(time=2.0, vehicle=2, camera=CAMERA, seq=4))
    proc, first = _serve(tmp_path, endpoint, "--foxglove", "0")
    client = None
    try:
        port = re.search(r"foxglove ws://127\.0\.0\.1:(\d+)", first)
        assert port, first
        client = WsClient(int(port[1]))

        def waiting_logged():
            return any("waiting for the heartbeat of vehicle 1" in msg["message"]
                       for _t, msg in list(client.messages[fx.LOG]))
        assert wait_until(waiting_logged, 30, 0.1), client.topics()
        assert {fx.SCENE, fx.METRICS, fx.LOG} <= client.topics()
        with open_session(ZenohSettings(connect=(endpoint,))) as vehicle:
            camera = vehicle.declare_publisher(keys.camera("robustloc", 2))
            topic = fx.vehicle_topic(2, "camera")

            def received():   # the channel is advertised at the first frame, then subscribed
                camera.put(frame)
                return bool(client.messages[topic])
            assert wait_until(received, 30, 0.05), (client.topics(), client.errors)
            assert camera.matching_status.matching
            camera.undeclare()
            # the view asked for the scored candidates on every plan
            config = query_json(vehicle, keys.service_queryable("robustloc", "config"))
            assert config["plan_candidates"] == fx.FAN_CANDIDATES
    finally:
        if client is not None:
            client.close()
        _stop(proc)
    assert not client.errors, client.errors
    img = client.latest(topic)
    assert img["format"] in ("jpeg", "png") and img["frame_id"] == "vehicle-2/camera"
    pixels = cv2.imdecode(np.frombuffer(base64.b64decode(img["data"]), np.uint8), cv2.IMREAD_UNCHANGED)
    assert pixels is not None and pixels.shape[:2] == (CAMERA.height, CAMERA.width)

    # no view, no subscription: once the daemon's bearing subscriber is seen, no camera one is
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc, first = _serve(tmp_path, endpoint)
    try:
        assert first.startswith("robustloc serve:"), first
        with open_session(ZenohSettings(connect=(endpoint,))) as vehicle:
            bearing = vehicle.declare_publisher(keys.bearing("robustloc", 2))
            camera = vehicle.declare_publisher(keys.camera("robustloc", 2))
            assert wait_until(lambda: bearing.matching_status.matching, 20)
            assert not camera.matching_status.matching
            assert query_json(vehicle, keys.service_queryable("robustloc", "config"))["plan_candidates"] == 0
            bearing.undeclare()
            camera.undeclare()
    finally:
        _stop(proc)


def test_demo_feeds_the_view_the_truth_and_the_camera(tmp_path):
    """``robustloc demo --camera --foxglove-record FILE``: the demo's view gets the service's
    outputs, the truth and the camera frames; the recording holds them all."""
    view = fx.FoxgloveView(None, record=tmp_path / "demo.mcap")
    with view:
        result = run_demo_mission(DemoOptions(out=tmp_path / "out", steps=4, camera=True, quiet=True), view)
    assert result.completed
    with (tmp_path / "demo.mcap").open("rb") as fh:
        counts = defaultdict(int)
        for _schema, channel, _message in make_reader(fh).iter_messages():
            counts[channel.topic] += 1
    for topic in (fx.SCENE, fx.METRICS, fx.RAW["estimate"], fx.vehicle_topic(1, "fix"),
                  fx.vehicle_topic(1, "fix_true"), fx.vehicle_topic(1, "camera")):
        assert counts[topic] > 0, (topic, dict(counts))
    assert counts[fx.vehicle_topic(1, "camera")] >= 4   # a frame at each look


@pytest.mark.parametrize("sig, when", [(signal.SIGTERM, "mission"), (signal.SIGINT, "mission"),
                                       (signal.SIGTERM, "view stays")])
def test_demo_stopped_by_a_signal_leaves_a_complete_recording(tmp_path, sig, when):
    """``robustloc demo --foxglove-record FILE`` stopped by SIGTERM (a supervisor, ``kill``)
    unwinds as Ctrl-C does, during the mission or while its live view stays up after it:
    the service stops, and FILE is a whole MCAP (summary, footer, the view's channels)."""
    record, out = tmp_path / "demo.mcap", tmp_path / "out"
    steps = "100000" if when == "mission" else "2"
    cmd = [sys.executable, "-m", "robustloc", "demo", "--quiet", "--steps", steps, "--out", str(out),
           "--foxglove-record", str(record)] + (["--foxglove", "0"] if when == "view stays" else [])
    with sigint_not_ignored():   # Ctrl-C's signal reaches the demo as a terminal's would
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = Lines(proc.stdout)
        if when == "mission":   # a few steps journaled: the mission is under way
            assert wait_until(lambda: journal_event_count(out / "journal.db", "update") >= 3 or proc.poll() is not None, 120, 0.1)
        else:
            assert lines.wait_for("the live view stays on", 120), lines.lines
        assert proc.poll() is None, lines.lines
        proc.send_signal(sig)
        code = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code == (0 if when == "view stays" else 130), (code, lines.lines)
    assert not any("Traceback" in line for line in lines.lines), lines.lines
    with record.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        topics = {channel.topic for _schema, channel, _message in reader.iter_messages()}
    assert summary is not None and summary.statistics.message_count > 0
    assert record.read_bytes().endswith(b"\x89MCAP0\r\n")   # the closing magic: the file was finished
    assert {fx.SCENE, fx.METRICS, fx.RAW["estimate"]} <= topics, topics


SECOND_SIGTERM = r"""
import os, signal, sys
from robustloc import cli
from robustloc.service import foxglove
close = foxglove.FoxgloveView.close


def closing(view, *args, **kwargs):   # a supervisor's second SIGTERM, as the demo unwinds
    if not getattr(foxglove, "_signalled", False):
        foxglove._signalled = True
        os.kill(os.getpid(), signal.SIGTERM)
    return close(view, *args, **kwargs)


foxglove.FoxgloveView.close = closing
sys.exit(cli.main(sys.argv[1:]))
"""


def test_a_second_sigterm_while_the_demo_unwinds_from_its_live_view_leaves_a_complete_recording(tmp_path):
    """The demo's live view stopped by SIGTERM, and another SIGTERM while the view closes
    (``sigterm_as_ctrl_c``: a second one is ignored while it unwinds): exit 0, FILE a whole
    MCAP. The view's wait took the first from the wakeup pipe (robustloc.signals) and put
    back the handler that turns the next into a KeyboardInterrupt, which cut the close."""
    record, out = tmp_path / "demo.mcap", tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", SECOND_SIGTERM, "demo", "--quiet", "--steps", "2", "--out", str(out),
                             "--foxglove-record", str(record), "--foxglove", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = Lines(proc.stdout)
        assert lines.wait_for("the live view stays on", 120), lines.lines
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code == 0, (code, lines.lines)
    assert not any("Traceback" in line for line in lines.lines), lines.lines
    with record.open("rb") as fh:
        assert make_reader(fh).get_summary() is not None
    assert record.read_bytes().endswith(b"\x89MCAP0\r\n")   # the closing magic: the file was finished


def test_serve_and_sim_stop_on_sigterm_as_on_ctrl_c(tmp_path):
    """``robustloc serve --foxglove-record FILE`` and ``robustloc sim`` stopped by SIGTERM:
    exit 0 after their orderly stop, and serve's recording is a whole MCAP."""
    record = tmp_path / "serve.mcap"
    proc, first = _serve(tmp_path, f"tcp/127.0.0.1:{free_port()}", "--foxglove-record", str(record))
    assert first.startswith("robustloc serve:"), first
    _stop(proc)
    with record.open("rb") as fh:
        assert make_reader(fh).get_summary() is not None
    assert record.read_bytes().endswith(b"\x89MCAP0\r\n")
    sim = subprocess.Popen([sys.executable, "-m", "robustloc", "sim", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"],
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = Lines(sim.stdout)
        assert lines.wait_for("running", 120), lines.lines
        sim.send_signal(signal.SIGTERM)
        assert sim.wait(timeout=60) == 0, lines.lines
    finally:
        if sim.poll() is None:
            sim.kill()
    assert not any("Traceback" in line for line in lines.lines), lines.lines
