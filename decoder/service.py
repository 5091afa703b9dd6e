"""The decoder process: subscribe, query the BDP, decode, pose the BDP body, render, serve HTTP.

Loss handling (:class:`LossAwareDecoder`): sequence gaps are counted by the packet decoder;
until the next intra frame the pose is extrapolated from the last decoded frames (damped, then
held: :class:`Concealment`), so the video keeps moving; a desynchronised decoder asks the
encoder for an intra frame on ``bapcast/<stream>/keyframe`` (:class:`KeyframeRequester`); a new
stream id in the packets means the encoder restarted: decoding starts afresh and the BDP is
queried again.
"""

from __future__ import annotations

import collections
import logging
import queue
import struct
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from protocol.bdp import Bdp
from protocol.codec import BapDecoder
from protocol.keys import bap_key, bdp_key, keyframe_key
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
    conceal: str = "extrapolate"  # or "hold": the pose shown while frames cannot be decoded
    keyframe_requests: bool = True  # ask the encoder for an intra frame when out of sync
    drop_rate: float = 0.0  # testing: drop this fraction of received packets
    drop_burst: int = 1  # testing: packets dropped per loss event
    drop_seed: int | None = None  # testing: seed of the dropping
    connect_retries: int = 5  # attempts to reach the Zenoh endpoints at start
    token: str | None = None  # HTTP bearer token (every route but /health), or ?token=
    rig: str | None = None  # rig file whose cameras are the views (default: the studio's)
    view: str | None = None  # first view: a rig camera or "orbit" (default: the centre)
    record_seconds: float = 30.0  # the ring GET /recording.mp4 serves from
    lighting: str = "vertex"  # or "pbr": pyrender's per-pixel shader, ~3x slower


def parse_http(address: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port), ValueError naming the option when malformed."""
    host, sep, port = str(address).rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--http must be HOST:PORT, got {address!r}")
    return host.strip("[]"), int(port)


class Concealment:
    """The pose to show for frames that could not be decoded (lost, or waiting for an intra).

    ``extrapolate`` continues the last decoded frames' velocity, damped by ``damping`` per
    frame (so it comes to rest at ``damping / (1 - damping)`` frames' worth of motion), per
    BAP; a BAP moving faster than ``max_step`` units a frame (1.5 rad or 1.5 m: a wrap-around
    or a jump) is held. (``bapcast bench loss`` chose the default damping: on a CMU walk with
    10 % loss the concealed poses' MPJPE to the lossless decode is a quarter lower than
    holding's on average, 70 % lower in the median.)
    ``hold`` repeats the last decoded frame.

    Parameters
    ----------
    mode : {"extrapolate", "hold"}
    damping : float
        Velocity kept from one concealed frame to the next, 0 <= damping < 1.
    max_step : float
        BAP units per frame above which a BAP's velocity is not trusted.
    """

    MODES = ("extrapolate", "hold")

    def __init__(self, mode: str = "extrapolate", *, damping: float = 0.9,
                 max_step: float = 150000.0) -> None:
        if mode not in self.MODES:
            raise ValueError(f"conceal must be one of {self.MODES}, got {mode!r}")
        if not 0.0 <= damping < 1.0:
            raise ValueError(f"damping must be in [0, 1), got {damping!r}")
        self.mode = mode
        self.damping = float(damping)
        self.max_step = float(max_step)
        self.reset()

    def reset(self) -> None:
        """Forget the history (a new stream)."""
        self._last: np.ndarray | None = None
        self._velocity: np.ndarray | None = None
        self._last_index = 0
        self._last_pts = 0
        self._pts_step = 40000  # µs, until two decoded frames tell

    @property
    def last_index(self) -> int:
        """Frame number of the last decoded frame."""
        return self._last_index

    @property
    def ready(self) -> bool:
        """Whether a frame was decoded, so that there is a pose to conceal with."""
        return self._last is not None

    def decoded(self, values: np.ndarray, index: int, pts: int) -> None:
        """Record a decoded frame: ``values`` (296,) BAP units, ``index`` its frame number."""
        v = np.asarray(values, dtype=np.float64)
        if self._last is not None and index > self._last_index:
            n = index - self._last_index
            vel = (v - self._last) / n
            vel[np.abs(vel) > self.max_step] = 0.0
            self._velocity = vel
            if pts > self._last_pts:
                self._pts_step = max(1, (int(pts) - self._last_pts) // n)
        else:
            self._velocity = None
        self._last, self._last_index, self._last_pts = v, index, int(pts)

    def conceal(self, index: int) -> tuple[np.ndarray, int]:
        """The pose (296,) int32 and pts of frame ``index`` (> the last decoded one)."""
        if self._last is None:
            raise ValueError("no decoded frame to conceal with")
        k = max(index - self._last_index, 0)
        pts = self._last_pts + k * self._pts_step
        if self.mode == "hold" or self._velocity is None or k == 0:
            return np.rint(self._last).astype(np.int32), pts
        d = self.damping
        gain = d * (1.0 - d ** k) / (1.0 - d)  # sum of d^i for i = 1..k
        return np.rint(self._last + self._velocity * gain).astype(np.int32), pts


@dataclass(frozen=True)
class Pose:
    """One frame to show: BAP ``values`` (296,) int32, ``pts`` µs, and how it came about."""

    values: np.ndarray
    pts: int
    concealed: bool
    seq: int


class LossAwareDecoder:
    """Packets in, poses out (every frame a packet carries), despite loss, corruption and
    encoder restarts.

    Wraps :class:`protocol.codec.BapDecoder` (gap detection, intra resynchronisation) with
    :class:`Concealment`, and follows the stream id: a packet of a new stream id starts a
    fresh packet decoder (the encoder restarted) and raises ``restarted`` until cleared.

    Attributes
    ----------
    stream_id : int or None
        Stream id of the packets followed.
    restarts : int
        Stream id changes seen.
    frames_decoded, frames_concealed, packets_lost, packets_corrupt : int
        Totals over every stream followed.
    """

    def __init__(self, *, conceal: str = "extrapolate") -> None:
        self.concealment = Concealment(conceal)
        self.decoder = BapDecoder()
        self.stream_id: int | None = None
        self.restarts = 0
        self.restarted = False
        self.frames_decoded = 0
        self.frames_concealed = 0
        self._lost_before = 0  # packets lost (and corrupt) under earlier streams
        self._corrupt_before = 0
        self._index: int | None = None  # unwrapped frame number of the last packet

    @property
    def packets_lost(self) -> int:
        return self._lost_before + self.decoder.packets_lost

    @property
    def packets_corrupt(self) -> int:
        return self._corrupt_before + self.decoder.corrupt_packets

    @property
    def synchronised(self) -> bool:
        """Whether the next inter frame can be decoded (else an intra frame is needed)."""
        return self.decoder.synchronised

    def _frame_index(self, seq: int) -> int:
        """Unwrapped frame number of a 16-bit sequence number (nearest to the last one)."""
        if self._index is None:
            self._index = seq
        else:
            delta = (seq - self._index) & 0xFFFF
            self._index += delta - 0x10000 if delta >= 0x8000 else delta
        return self._index

    def push(self, data: bytes) -> Pose | None:
        """Decode one packet: the pose to show now (its last frame, or a concealed one), or None
        before anything could be decoded; see :meth:`push_all`."""
        poses = self.push_all(data)
        return poses[-1] if poses else None

    def push_all(self, data: bytes) -> list[Pose]:
        """Decode one packet: a pose for each frame it carries (several in packets of several
        frames), one concealed pose when it could not be decoded, or none before anything
        could be.

        Raises ``BitstreamError`` for a corrupt packet (counted; the last pose stays).
        """
        try:
            header = self.decoder.header(data)  # a short packet: read in the stream's context
        except BitstreamError:
            # Raises the same again: the decoder counts it (and, for a short packet, stops
            # following the stream, whose context it no longer matches).
            self.decoder.decode(data)
            raise
        if header is None:  # a short inter packet before any full one: nothing to show yet
            self.decoder.decode(data)  # counted as a dropped frame
            return []
        if self.stream_id is not None and header.stream_id != self.stream_id:
            log.info("new stream id %d (was %d): the encoder restarted; following it",
                     header.stream_id, self.stream_id)
            self._lost_before += self.decoder.packets_lost
            self._corrupt_before += self.decoder.corrupt_packets
            self.decoder = BapDecoder()
            self.concealment.reset()
            self._index = None
            self.restarts += 1
            self.restarted = True
        self.stream_id = header.stream_id
        index = self._frame_index(header.seq)
        frames = self.decoder.decode(data)  # BitstreamError: counted by the decoder
        if frames:
            frame = frames[-1]
            self.frames_decoded += len(frames)
            self.concealment.decoded(frame.values, index, frame.pts)
            return [Pose(f.values, f.pts, False, header.seq) for f in frames]
        if not self.concealment.ready or index <= self.concealment.last_index:
            return []  # nothing decoded yet, or a late packet
        values, pts = self.concealment.conceal(index)
        self.frames_concealed += 1
        return [Pose(values, pts, True, header.seq)]


class Playout:
    """Shows the frames of a packet at their own pace: frame ``k`` is due ``(pts_k - pts_0)``
    after the packet was decoded (at most :data:`MAX_OFFSET_S`), so a packet of a second's
    frames plays over that second instead of showing its last frame only. A packet decoded
    while frames of the one before are still waiting replaces them (``dropped`` counts them):
    the newest pose wins, and the delay stays one packet.

    The attachment's capture time is the packet's last frame's (the encoder sends a packet
    when its last frame is coded); each frame's is that less its pts difference.
    """

    MAX_OFFSET_S = 5.0

    def __init__(self) -> None:
        self._queue: collections.deque = collections.deque()
        self.dropped = 0

    def add(self, poses: list[Pose], capture_time: float | None, now: float) -> None:
        """Schedule one packet's poses (in order), decoded at ``now`` (monotonic seconds)."""
        if not poses:
            return
        self.dropped += len(self._queue)
        self._queue.clear()
        first, last = poses[0].pts, poses[-1].pts
        for p in poses:
            offset = min(max((p.pts - first) / 1e6, 0.0), self.MAX_OFFSET_S)
            ct = None if capture_time is None else capture_time - max(last - p.pts, 0) / 1e6
            self._queue.append((now + offset, p, ct))

    def take(self, now: float) -> tuple[Pose, float | None] | None:
        """The latest due (pose, capture time), or None; earlier due ones are skipped."""
        out = None
        while self._queue and self._queue[0][0] <= now:
            if out is not None:
                self.dropped += 1
            _, pose, ct = self._queue.popleft()
            out = (pose, ct)
        return out

    def wait(self, now: float) -> float | None:
        """Seconds until the next frame is due (0 if one is), None when none is waiting."""
        return max(self._queue[0][0] - now, 0.0) if self._queue else None


class KeyframeRequester:
    """When to ask the encoder for an intra frame: at once on a new loss, else every
    ``interval`` seconds while the decoder is out of sync."""

    def __init__(self, interval: float = 0.25) -> None:
        self.interval = float(interval)
        self._last_at: float | None = None
        self._lost = 0
        self.requests = 0

    def due(self, now: float, synchronised: bool, packets_lost: int) -> bool:
        """Whether to send a request now (counts it when True)."""
        if synchronised:
            self._lost = packets_lost
            return False
        new_loss = packets_lost > self._lost
        self._lost = packets_lost
        if new_loss or self._last_at is None or now - self._last_at >= self.interval:
            self._last_at = now
            self.requests += 1
            return True
        return False


def _decoder_stats(stream: str):
    """The hub's Stats with the loss handler's counters added to ``/stats``."""
    from decoder.hub import Stats

    class DecoderStats(Stats):
        def __init__(self, **kw) -> None:
            super().__init__(**kw)
            self.extra: dict = {"frames_concealed": 0, "stream_restarts": 0, "stream_id": None,
                                "synchronised": False, "keyframe_requests": 0,
                                "packets_dropped_injected": 0}
            self._extra_lock = threading.Lock()

        def update_extra(self, **values) -> None:
            with self._extra_lock:
                self.extra.update(values)

        def snapshot(self):
            snap = super().snapshot()
            with self._extra_lock:
                snap.update(self.extra)
            return snap

    return DecoderStats(stream=stream)


def run_decoder(s: DecoderSettings, stop: threading.Event, *, on_ready=None) -> dict:
    """Run the decoder until ``stop`` is set; ``on_ready(url)`` once HTTP is listening."""
    from decoder.http import HttpServer, HttpSettings, create_app
    from decoder.hub import FrameHub
    from decoder.view import FramePipeline, ViewSelector, default_rig
    from shared.rigfiles import load_rig
    from shared.transport import LossInjector, open_session

    host, port = parse_http(s.http)
    stats = _decoder_stats(s.stream)
    hub = FrameHub(stats=stats, record_seconds=s.record_seconds)
    views = ViewSelector(load_rig(s.rig) if s.rig else default_rig(s.width, s.height),
                         s.width, s.height, initial=s.view)
    http_settings = HttpSettings(host=host, port=port, max_clients=s.max_clients,
                                 token=s.token, max_connections=max(256, 4 * s.max_clients))
    http = HttpServer(create_app(hub, http_settings, views), http_settings)
    packets: queue.Queue = queue.Queue(maxsize=1000)
    dropper = LossInjector(s.drop_rate, s.drop_burst, s.drop_seed) if s.drop_rate > 0 else None
    overflow = [0]

    def on_sample(sample) -> None:
        if dropper is not None and dropper.drop():
            return
        try:
            att = sample.attachment
            t = CAPTURE_TIME.unpack(bytes(att.to_bytes()))[0] if att is not None else None
        except (struct.error, ValueError):
            t = None
        try:
            packets.put_nowait((sample.payload.to_bytes(), t))
        except queue.Full:
            overflow[0] += 1  # counted as lost by the sequence gap it leaves

    bdp_lock = threading.Lock()
    bdp_pushed: list[bytes | None] = [None]  # the latest BDP sample, for the decoder loop

    def on_bdp(sample) -> None:
        with bdp_lock:
            bdp_pushed[0] = bytes(sample.payload.to_bytes())

    decoder = LossAwareDecoder(conceal=s.conceal)
    playout = Playout()
    requester = KeyframeRequester()
    rendered = 0
    with open_session(listen=s.listen, connect=s.connect, retries=s.connect_retries) as session:
        view = FramePipeline(hub.publish, views, jpeg_quality=s.jpeg_quality,
                             lighting=s.lighting).start()
        http.start()
        try:
            sub = session.declare_subscriber(bap_key(s.stream), on_sample)
            # BDPs the encoder puts (its first, and where it changed: the texture refined);
            # a decoder started later asks the queryable instead.
            bdp_sub = session.declare_subscriber(bdp_key(s.stream), on_bdp)
            ask = session.declare_publisher(keyframe_key(s.stream))
            stats.set_connected(True)
            if on_ready is not None:
                on_ready(http.url)
            log.info("decoder subscribed to %s; video at %s", bap_key(s.stream), http.url)
            bdp: Bdp | None = None
            next_query = 0.0
            lost_before = corrupt_before = 0
            while not stop.is_set():
                got = None
                with bdp_lock:
                    pushed, bdp_pushed[0] = bdp_pushed[0], None
                if pushed is not None:
                    try:
                        got = Bdp.from_bytes(pushed)
                    except BitstreamError as exc:
                        log.warning("bad BDP sample ignored: %s", exc)
                if got is None and bdp is None and time.monotonic() >= next_query:
                    got = _query_bdp(session, s.stream)
                    next_query = time.monotonic() + 1.0
                if got is not None and got != bdp:
                    view.set_bdp(got)
                    stats.set_bdp_received(True, texture=got.texture is not None)
                    log.info("BDP %s: %d joints, height %.2f m, %s",
                             "received" if bdp is None else "updated", len(got.joint_names),
                             got.height or float("nan"),
                             "no texture" if got.texture is None
                             else f"texture {len(got.texture)} bytes")
                    bdp = got
                wait = playout.wait(time.monotonic())
                try:
                    batch = [packets.get(timeout=0.1 if wait is None else min(wait, 0.1))]
                except queue.Empty:
                    batch = []
                # Decode every waiting packet (prediction needs them all); play the newest's
                # frames at their pace.
                while batch:
                    try:
                        batch.append(packets.get_nowait())
                    except queue.Empty:
                        break
                newest = None
                for data, capture_time in batch:
                    stats.record_packet(len(data))
                    try:
                        poses = decoder.push_all(data)
                    except BitstreamError as exc:
                        log.warning("corrupt packet skipped: %s", exc)
                        continue
                    if poses:
                        newest = (poses, capture_time)
                        decoded = sum(not p.concealed for p in poses)
                        if decoded:
                            stats.record_decoded(decoded)
                if newest is not None:
                    playout.add(*newest, time.monotonic())
                if decoder.restarted:
                    decoder.restarted = False
                    bdp, next_query = None, 0.0  # a restarted encoder may have a new body
                    stats.set_bdp_received(False)
                if bdp is None:
                    next_query = min(next_query, time.monotonic() + 0.2)
                lost, corrupt = decoder.packets_lost, decoder.packets_corrupt
                if lost > lost_before:
                    stats.record_lost(lost - lost_before)
                if corrupt > corrupt_before:
                    stats.record_corrupt(corrupt - corrupt_before)
                lost_before, corrupt_before = lost, corrupt
                if s.keyframe_requests and requester.due(time.monotonic(),
                                                          decoder.synchronised, lost):
                    ask.put(b"k")
                    log.debug("keyframe requested (packets lost so far: %d)", lost)
                stats.update_extra(frames_concealed=decoder.frames_concealed,
                                   stream_restarts=decoder.restarts, stream_id=decoder.stream_id,
                                   synchronised=decoder.synchronised,
                                   keyframe_requests=requester.requests,
                                   frames_skipped_in_playout=playout.dropped,
                                   packets_dropped_injected=dropper.dropped if dropper else 0)
                due = playout.take(time.monotonic())
                if due is not None:
                    pose, capture_time = due
                    # Posed here; rendered and JPEG-encoded in the pipeline's threads, which
                    # drop (never queue) poses they cannot keep up with.
                    view.submit(pose.values, frame_index=rendered, pts_us=pose.pts,
                                capture_time=capture_time)
                    rendered += 1
            sub.undeclare()
            bdp_sub.undeclare()
            ask.undeclare()
        finally:
            hub.close()
            http.stop()
            view.close()
    return {"frames_rendered": rendered, "frames_decoded": decoder.frames_decoded,
            "frames_concealed": decoder.frames_concealed, "packets_lost": decoder.packets_lost,
            "stream_restarts": decoder.restarts}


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
