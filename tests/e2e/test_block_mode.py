"""The block mode end to end: a packet a second (``--mode bapcast-dct``) between real encoder
and decoder processes, and the decoder playing every frame of each packet, not its last."""

from __future__ import annotations

from tests.e2e.procs import CLIP, free_port, needs_clip, stats, wait_for


def _st(url):
    return stats(url) or {}


@needs_clip
def test_block_mode_packets_play_at_the_frame_rate(procs):
    ep = f"tcp/127.0.0.1:{free_port()}"
    url = f"http://127.0.0.1:{free_port()}"
    enc = procs.start("encoder", "encode", "--listen", ep, "--mocap", str(CLIP), "--stream",
                      "blocks", "--mode", "bapcast-dct", "--quant", "8")
    dec = procs.start("decoder", "decode", "--connect", ep, "--stream", "blocks", "--http",
                      url.removeprefix("http://"))
    first = wait_for(lambda: (s := _st(url)).get("packets_received", 0) >= 2
                     and s.get("bdp_received") and s, 90, "two block packets and the BDP")
    later = wait_for(lambda: (s := _st(url)).get("packets_received", 0)
                     >= first["packets_received"] + 3 and s, 30, "three more packets")
    packets = later["packets_received"] - first["packets_received"]
    decoded = later["frames_decoded"] - first["frames_decoded"]
    published = later["frames_published"] - first["frames_published"]
    assert later["packets_corrupt"] == 0 and later["packets_lost"] == 0, later
    # Up to 25 frames a packet (the 66-frame clip loops: its third block holds 16, and the
    # restart's first frame is intra); each is shown (the renderer may drop some when it falls
    # behind), where showing each packet's newest pose alone gave one frame a packet. The
    # decoder counts a packet when it arrives and its frames once decoded, so either snapshot
    # may hold one packet whose frames are not counted yet (CI once read 82 frames for 3).
    assert 16 * (packets - 1) <= decoded <= 25 * (packets + 1), later
    assert published >= 5 * packets, (published, packets, later)
    for p in (enc, dec):
        assert procs.stop(p) == 0, procs.log(p)[-2000:]
