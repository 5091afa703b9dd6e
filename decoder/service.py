"""The decoder process: subscribe, query the BDP, decode, pose the BDP body, render, serve HTTP."""

from __future__ import annotations

import logging
import queue
import struct
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from protocol.bdp import Bdp
from protocol.codec import BapDecoder
from protocol.keys import bap_key, bdp_key
from shared.errors import BitstreamError
from shared.transport import CAPTURE_TIME

log = logging.getLogger(__name__)



@dataclass
class DecoderSettings:
    """Options of ``bapcast decode`` (every field is also a TOML key in ``[decoder]``)."""

    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    stream: str = "studio"
    http: str = "127.0.0.1:8080"
    width: int = 640
    height: int = 480
    jpeg_quality: int = 85
    max_clients: int = 16


def parse_http(address: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port), ValueError naming the option when malformed."""
    host, sep, port = str(address).rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--http must be HOST:PORT, got {address!r}")
    return host.strip("[]"), int(port)


class BodyView:
    """Poses the BDP-customised body from BAP values and renders it to JPEG."""

    def __init__(self, width: int, height: int, *, jpeg_quality: int = 85) -> None:
        from shared.body import noise_texture
        from shared.camera import look_at
        from shared.render import Renderer

        grey = noise_texture(1280, seed=11, scales=(2.0, 6.0), contrast=0.35)
        # Clothing-like tint of the body texture; a calm floor and wall.
        tex = np.stack([grey * 0.55 + 40, grey * 0.75 + 30, grey * 0.95 + 20], -1)
        floor = np.stack([noise_texture(256, seed=12, contrast=0.2)] * 3, -1) * [0.8, 0.78, 0.72]
        wall = np.stack([noise_texture(256, seed=13, contrast=0.15)] * 3, -1) * [0.55, 0.6, 0.7]
        self.renderer = Renderer(width, height, np.clip(tex, 0, 255).astype(np.uint8),
                                 background_textures=(floor.astype(np.uint8),
                                                      wall.astype(np.uint8)), ambient=0.45)
        K = np.array([[760.0, 0, (width - 1) / 2], [0, 760.0, (height - 1) / 2], [0, 0, 1]])
        self.camera = look_at("viewer", (0.0, 1.0, 4.0), (0.0, 0.9, 0.0), K=K,
                              size=(width, height))
        self.quality = jpeg_quality
        self.set_bdp(None)

    def set_bdp(self, bdp: Bdp | None) -> None:
        from shared.body import build_body
        from shared.skeleton import DEFAULT_CENTRES, JOINT_INDEX

        centres = DEFAULT_CENTRES.copy()
        if bdp is not None:
            for name, c in zip(bdp.joint_names, bdp.centres):
                if name in JOINT_INDEX:
                    centres[JOINT_INDEX[name]] = c
        self.centres = centres
        self.body = build_body(centres)

    def render(self, values: np.ndarray) -> bytes:
        """JPEG of the body posed by BAP values (296,) in BAP units."""
        import cv2

        from shared.body import skin, vertex_normals
        from shared.skeleton import bap_units_to_si, baps_to_pose_batch, forward_kinematics

        rots, trans = baps_to_pose_batch(bap_units_to_si(values))
        pos, glob = forward_kinematics(rots, trans, self.centres)
        v = skin(self.body, pos, glob)
        self.renderer.set_body(v, self.body.faces, self.body.uv,
                               vertex_normals(v, self.body.faces, self.body.merge))
        colour, _ = self.renderer.render(self.camera, depth=False)
        ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(colour, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        return jpg.tobytes()

    def close(self) -> None:
        self.renderer.close()


def run_decoder(s: DecoderSettings, stop: threading.Event, *, on_ready=None) -> dict:
    """Run the decoder until ``stop`` is set; ``on_ready(url)`` once HTTP is listening."""
    from decoder.http import HttpServer, HttpSettings, create_app
    from decoder.hub import FrameHub, Stats
    from shared.transport import open_session

    host, port = parse_http(s.http)
    stats = Stats(stream=s.stream)
    hub = FrameHub(stats=stats)
    http = HttpServer(create_app(hub, HttpSettings(host=host, port=port,
                                                   max_clients=s.max_clients)),
                      HttpSettings(host=host, port=port, max_clients=s.max_clients))
    http.start()
    packets: queue.Queue = queue.Queue(maxsize=1000)

    def on_sample(sample) -> None:
        try:
            att = sample.attachment
            t = CAPTURE_TIME.unpack(bytes(att.to_bytes()))[0] if att is not None else None
        except (struct.error, ValueError):
            t = None
        try:
            packets.put_nowait((sample.payload.to_bytes(), t))
        except queue.Full:
            stats.record_lost(1)

    view = BodyView(s.width, s.height, jpeg_quality=s.jpeg_quality)
    decoder = BapDecoder()
    rendered = 0
    try:
        with open_session(listen=s.listen, connect=s.connect) as session:
            sub = session.declare_subscriber(bap_key(s.stream), on_sample)
            stats.set_connected(True)
            if on_ready is not None:
                on_ready(http.url)
            log.info("decoder subscribed to %s; video at %s", bap_key(s.stream), http.url)
            bdp: Bdp | None = None
            next_query = 0.0
            lost_before = 0
            while not stop.is_set():
                if bdp is None and time.monotonic() >= next_query:
                    bdp = _query_bdp(session, s.stream)
                    next_query = time.monotonic() + 1.0
                    if bdp is not None:
                        view.set_bdp(bdp)
                        stats.set_bdp_received(True)
                        log.info("BDP received: %d joints, height %.2f m", len(bdp.joint_names),
                                 bdp.height or float("nan"))
                try:
                    data, capture_time = packets.get(timeout=0.1)
                except queue.Empty:
                    continue
                if bdp is None:
                    next_query = 0.0  # packets flow, so the encoder has a body: ask again now
                # Decode every waiting packet (prediction needs them all); render the newest.
                batch = [(data, capture_time)]
                while True:
                    try:
                        batch.append(packets.get_nowait())
                    except queue.Empty:
                        break
                newest = None
                for data, capture_time in batch:
                    stats.record_packet(len(data))
                    try:
                        frames = decoder.decode(data)
                    except BitstreamError as exc:
                        stats.record_corrupt(1)
                        log.warning("corrupt packet skipped: %s", exc)
                        continue
                    if frames:
                        stats.record_decoded(len(frames))
                        newest = (frames[-1], capture_time)
                lost = decoder.packets_lost
                if lost > lost_before:
                    stats.record_lost(lost - lost_before)
                    lost_before = lost
                if newest is not None:
                    frame, capture_time = newest
                    jpeg = view.render(frame.values)
                    hub.publish(jpeg, frame_index=rendered, pts_us=frame.pts,
                                capture_time=capture_time)
                    stats.record_frame(capture_time=capture_time)
                    rendered += 1
            sub.undeclare()
    finally:
        hub.close()
        http.stop()
        view.close()
    return {"frames_rendered": rendered, "frames_decoded": decoder.frames_decoded}


def _query_bdp(session, stream: str) -> Bdp | None:
    """Ask the encoder's queryable for the BDP; None when nobody answers yet."""
    try:
        replies = session.get(bdp_key(stream), timeout=0.5)
        for reply in replies:
            if reply.ok is not None:
                try:
                    return Bdp.from_bytes(reply.ok.payload.to_bytes())
                except BitstreamError as exc:
                    log.warning("bad BDP reply ignored: %s", exc)
    except Exception as exc:  # zenoh raises its own ZError types  # noqa: BLE001
        log.debug("BDP query failed: %s", exc)
    return None
