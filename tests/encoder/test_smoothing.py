"""The fixed-lag smoother of the fitted BAP values (encoder.smoothing)."""

import numpy as np
import pytest

from encoder.smoothing import FixedLagSmoother
from protocol.bap_table import BAPS, NUM_BAPS

TURN = next(b.id - 1 for b in BAPS if b.name == "HumanoidRoot_rt_body_turn")
KNEE = next(b.id - 1 for b in BAPS if b.name == "l_knee_flexion")
LATERAL = next(b.id - 1 for b in BAPS if b.name == "HumanoidRoot_tr_lateral")
HALF_TURN = np.pi * 1e5  # pi in BAP units


def _mask(*ids):
    m = np.zeros(NUM_BAPS, bool)
    m[list(ids)] = True
    return m


def _run(sm, frames):
    """Push (index, values, mask) frames, then flush; every output frame in order."""
    out = []
    for f in frames:
        out += sm.push(*f)
    return out + sm.flush()


def test_every_frame_comes_out_once_lag_frames_late_in_order():
    sm = FixedLagSmoother(lag=2, sigma=1.0)
    mask = _mask(KNEE)
    emitted = [[i for i, _v, _m in sm.push(k, np.zeros(NUM_BAPS), mask)] for k in range(6)]
    assert emitted == [[], [], [0], [1], [2], [3]]
    assert [i for i, _v, _m in sm.flush()] == [4, 5]
    assert sm.flush() == []
    # A frame that does not follow the last (a loop restart) first gives the held ones.
    sm.push(0, np.zeros(NUM_BAPS), mask)
    sm.push(1, np.zeros(NUM_BAPS), mask)
    assert [i for i, _v, _m in sm.push(0, np.zeros(NUM_BAPS), mask)] == [0, 1]
    assert [i for i, _v, _m in sm.flush()] == [0]


def test_lag_zero_passes_frames_through():
    sm = FixedLagSmoother(lag=0)
    v = np.random.default_rng(0).normal(size=NUM_BAPS)
    (i, got, m), = sm.push(3, v, _mask(KNEE))
    assert i == 3 and np.array_equal(got, v) and m[KNEE] and m.sum() == 1
    assert sm.flush() == []


@pytest.mark.parametrize("order", [1, 2])
def test_steady_motion_is_kept_exactly_also_at_the_ends_of_a_run(order):
    """A joint at a steady rate (order 1) or a steady acceleration (order 2) comes out
    unchanged in every frame, the first and last (one-sided windows) included; a constant
    stays constant."""
    sm = FixedLagSmoother(lag=3, sigma=1.5, order=order)
    mask = _mask(KNEE, LATERAL)
    frames = []
    for k in range(11):
        v = np.zeros(NUM_BAPS)
        v[KNEE] = 2000.0 + 350.0 * k + (-40.0 * k * k if order == 2 else 0.0)
        v[LATERAL] = -1234.0
        frames.append((k, v, mask))
    out = _run(sm, frames)
    assert [i for i, _v, _m in out] == list(range(11))
    for (_, v, _), (_, w, m) in zip(frames, out):
        np.testing.assert_allclose(w, v, atol=1e-6)
        assert np.array_equal(m, mask)


def test_jitter_is_reduced_and_a_walking_swing_kept():
    """White noise on a 1 Hz swing of 0.4 rad (a hip in a walk, 25 fps), the default
    smoother: the noise's RMS falls to the norm of the local fit's equivalent kernel, the
    swing keeps 99 % of its amplitude."""
    from encoder.smoothing import SMOOTH_LAG, SMOOTH_ORDER

    rng = np.random.default_rng(1)
    T = 2000
    t = np.arange(T) / 25.0
    swing = 0.4e5 * np.sin(2 * np.pi * t)
    noise = rng.normal(0, 1000.0, T)
    mask = _mask(KNEE)

    def smooth(signal):
        frames = []
        for k in range(T):
            v = np.zeros(NUM_BAPS)
            v[KNEE] = signal[k]
            frames.append((k, v, mask))
        return np.array([v[KNEE] for _, v, _ in _run(FixedLagSmoother(), frames)])

    inner = slice(SMOOTH_LAG, T - SMOOTH_LAG)
    # The estimate at the centre is h . y, h the first row of the weighted pseudo-inverse.
    d = np.arange(-SMOOTH_LAG, SMOOTH_LAG + 1, dtype=float)
    root = np.sqrt(np.exp(-0.5 * (d / (SMOOTH_LAG / 2)) ** 2))  # sigma: half the lag
    A = np.vander(d, SMOOTH_ORDER + 1, increasing=True)
    h = (np.linalg.pinv(A * root[:, None]) * root)[0]
    assert h.sum() == pytest.approx(1.0)
    residual = smooth(noise)[inner]
    assert abs(residual.std() / noise[inner].std() - np.linalg.norm(h)) < 0.03
    assert np.linalg.norm(h) < 0.75
    kept = smooth(swing)[inner]
    gain = np.abs(kept).max() / np.abs(swing[inner]).max()
    assert 0.99 < gain <= 1.0


def test_a_root_turn_crossing_a_half_turn_is_not_averaged_through_zero():
    sm = FixedLagSmoother(lag=2)
    mask = _mask(TURN)
    angles = [HALF_TURN - 2000.0, HALF_TURN - 1000.0, -HALF_TURN, -HALF_TURN + 1000.0,
              -HALF_TURN + 2000.0]  # a steady turn through +-pi
    frames = []
    for k, a in enumerate(angles):
        v = np.zeros(NUM_BAPS)
        v[TURN] = a
        frames.append((k, v, mask))
    out = _run(sm, frames)
    for (_, v, _), (_, w, _) in zip(frames, out):
        d = (w[TURN] - v[TURN] + HALF_TURN) % (2 * HALF_TURN) - HALF_TURN
        assert abs(d) < 1e-6


def test_a_bap_is_smoothed_only_over_the_frames_that_carry_it():
    """A BAP absent from a neighbour's mask takes no value from it; BAPs outside the frame's
    own mask pass unchanged; the frame keeps its own mask."""
    sm = FixedLagSmoother(lag=1, sigma=1.0, order=1)
    full, only_lat = _mask(KNEE, LATERAL), _mask(LATERAL)
    v0, v1, v2 = np.zeros(NUM_BAPS), np.zeros(NUM_BAPS), np.zeros(NUM_BAPS)
    v0[KNEE], v1[KNEE], v2[KNEE] = 100.0, 50_000.0, 300.0  # frame 1 does not carry the knee
    v0[LATERAL], v1[LATERAL], v2[LATERAL] = 0.0, 30.0, 0.0
    v1[TURN] = 777.0  # in no mask
    out = _run(sm, [(0, v0, full), (1, v1, only_lat), (2, v2, full)])
    (_, w0, m0), (_, w1, m1), (_, w2, _) = out
    assert np.array_equal(m0, full) and np.array_equal(m1, only_lat)
    # Frame 0's knee: frames 0 and 2 (a line through both), never frame 1's 50000.
    assert w0[KNEE] == pytest.approx(100.0)
    assert w1[KNEE] == 50_000.0 and w1[TURN] == 777.0  # not in frame 1's mask: as it was
    assert w2[KNEE] == pytest.approx(300.0)
    w = np.exp(-0.5)
    assert w1[LATERAL] == pytest.approx(30.0 / (1 + 2 * w))


@pytest.mark.parametrize("kwargs", [{"lag": -1}, {"lag": 1.5}, {"lag": True},
                                    {"sigma": 0}, {"sigma": float("nan")}, {"order": 3}])
def test_bad_settings_are_refused(kwargs):
    with pytest.raises(ValueError):
        FixedLagSmoother(**kwargs)


def test_frames_of_the_wrong_shape_are_refused():
    sm = FixedLagSmoother()
    with pytest.raises(ValueError, match="shape"):
        sm.push(0, np.zeros(10), np.zeros(10, bool))


def test_guessed_values_give_way_to_the_frames_that_saw_the_limb():
    """A knee at a steady rate whose frames 5-7 were guessed (nothing in their images placed
    it) far off the motion: those frames come out near the motion their neighbours show, as
    a weighted fit with the guesses at GUESSED_WEIGHT gives it (worked out here by hand),
    and a BAP the guess does not mark (the lateral translation, guessed wrong the same way)
    is smoothed as before. All frames guessed alike is no guess at all."""
    from encoder.smoothing import GUESSED_WEIGHT

    lag, sigma = 3, 1.5
    mask = _mask(KNEE, LATERAL)
    hidden = _mask(KNEE)
    frames, plain = [], []
    for k in range(13):
        v = np.zeros(NUM_BAPS)
        v[KNEE] = v[LATERAL] = 1000.0 * k + (20000.0 if 5 <= k <= 7 else 0.0)
        frames.append((k, v, mask, hidden if 5 <= k <= 7 else None))
        plain.append((k, v, mask))
    out = _run(FixedLagSmoother(lag, sigma), frames)
    ref = _run(FixedLagSmoother(lag, sigma), plain)
    for k in range(13):
        d = np.arange(max(0, k - lag), min(13, k + lag + 1))
        w = np.exp(-0.5 * ((d - k) / sigma) ** 2) * np.where((d >= 5) & (d <= 7),
                                                              GUESSED_WEIGHT, 1.0)
        y = 1000.0 * d + np.where((d >= 5) & (d <= 7), 20000.0, 0.0)
        A = np.vander(d - k, 3, increasing=True) * np.sqrt(w)[:, None]
        expect = np.linalg.lstsq(A, y * np.sqrt(w), rcond=None)[0][0]
        assert out[k][1][KNEE] == pytest.approx(expect, abs=1e-6)
        assert out[k][1][LATERAL] == pytest.approx(ref[k][1][LATERAL], abs=1e-6)
    # The guesses give way: frames 5 and 7 come out 6278 units off the motion (15450
    # unweighted), frame 6, which the parabola bends to, 12608 (20453).
    for k in (5, 6, 7):
        assert abs(out[k][1][KNEE] - 1000.0 * k) < 0.7 * abs(ref[k][1][KNEE] - 1000.0 * k)
    everything = [(k, v, m, hidden) for k, v, m in plain]
    same = _run(FixedLagSmoother(lag, sigma), everything)
    assert np.allclose([f[1] for f in same], [f[1] for f in ref], atol=1e-6)


def test_guessed_mask_of_the_wrong_shape_is_refused():
    with pytest.raises(ValueError, match="guessed"):
        FixedLagSmoother(2).push(0, np.zeros(NUM_BAPS), _mask(KNEE), np.zeros(3, bool))
