"""The silhouettes' refinement on a worker process (encoder/refine_worker.py): the same poses
as inline, and a worker that dies or fails costs nothing but speed."""

from __future__ import annotations

import logging
import signal

import cv2
import numpy as np
import pytest

from encoder.refine_worker import RefineRunner
from encoder.service import MotionPipeline
from encoder.silhouette import RefineJob
from tests.encoder.test_silhouette import LEFT_LEG, _held


def _outputs(seq, process: bool):
    kp, _ids, parts, start = seq.keypoints()
    pipe = MotionPipeline(seq.rig, kp, parts, window=4, start_frames=start, smooth_lag=0,
                          texture=False, background=seq.background, refine_process=process)
    assert pipe._runner.worker is process
    proc = pipe._runner._proc
    out = []
    try:
        for i in range(10):
            out += pipe.process(i, seq.images[i])
        out += pipe.flush()
    finally:
        pipe.close()
    if proc is not None:
        assert proc.poll() == 0  # stopped, cleanly
    counts = (pipe.limbs.frames_moved, pipe.limbs.seen_moved, pipe.limbs.seen_rejected)
    return out, counts


def test_the_worker_refines_each_frame_as_inline_does(studio16):
    """The same frames, bit for bit, and the same counts of what the refinement moved; OpenCV's
    threads in this process are one while the worker runs and back after it."""
    threads = cv2.getNumThreads()
    inline, counts = _outputs(studio16, False)
    worker, worker_counts = _outputs(studio16, True)
    assert cv2.getNumThreads() == threads
    assert [o[0] for o in worker] == [o[0] for o in inline] == list(range(10))
    for a, b in zip(inline, worker, strict=True):
        assert np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2])
    assert worker_counts == counts and counts[0] + counts[1] > 0  # the refinement did move


@pytest.fixture(scope="module")
def held(studio16):
    """A job whose left leg is held and turned away (the refinement moves it back), and its
    inline result."""
    fitter, _fitted, turned = _held(studio16, 8, LEFT_LEG, 4, -0.25)
    runner = RefineRunner(studio16.rig, studio16.background)
    job = RefineJob.of(fitter, turned)
    runner.submit(job, studio16.images[8])
    params, unseen = runner.result()
    assert not np.array_equal(params, turned)
    return job, params, unseen


def test_a_dead_worker_leaves_the_frames_to_the_encoder(studio16, held, caplog):
    job, params, unseen = held
    runner = RefineRunner(studio16.rig, studio16.background, process=True)
    assert runner.worker and cv2.getNumThreads() == 1
    runner.submit(job, studio16.images[8])  # one refined on the worker...
    assert runner.pending
    assert np.array_equal(runner.result()[0], params)
    runner._proc.kill()  # ...then it dies
    runner._proc.wait()
    with caplog.at_level(logging.WARNING):
        runner.submit(job, studio16.images[8])
        got, got_unseen = runner.result()
    assert np.array_equal(got, params) and np.array_equal(got_unseen, unseen)
    assert not runner.worker and "refined inline" in caplog.text
    runner.submit(job, studio16.images[8])  # the rest inline
    assert np.array_equal(runner.result()[0], params)
    runner.close()


def test_ctrl_c_leaves_the_worker_to_the_encoder(studio16, held):
    """Ctrl-C in a terminal reaches the worker too: it goes on (no traceback of its own) and
    ends when the encoder stops it."""
    job, params, _unseen = held
    runner = RefineRunner(studio16.rig, studio16.background, process=True)
    runner.submit(job, studio16.images[8])
    assert np.array_equal(runner.result()[0], params)  # running: its handler is in place
    runner._proc.send_signal(signal.SIGINT)
    runner.submit(job, studio16.images[8])
    assert np.array_equal(runner.result()[0], params) and runner.worker
    proc = runner._proc
    runner.close()
    assert proc.poll() == 0


def test_a_worker_that_dies_with_a_frame_in_hand_loses_nothing(studio16, held):
    job, params, _unseen = held
    runner = RefineRunner(studio16.rig, studio16.background, process=True)
    runner.submit(job, studio16.images[8])
    runner._proc.kill()
    assert np.array_equal(runner.result()[0], params)  # refined again, inline
    assert not runner.worker
    runner.close()


def test_a_frame_the_refinement_fails_on_raises_its_own_error(studio16, held):
    job, _params, _unseen = held
    runner = RefineRunner(studio16.rig, studio16.background, process=True)
    runner.submit(job, studio16.images[8][:2])  # two views of three
    with pytest.raises(ValueError, match=r"one frame per camera.*got \(2, 480, 640\)"):
        runner.result()  # raised inline, where the worker failed first
    assert not runner.worker  # and the worker was let go
    runner.close()


def test_the_runner_takes_one_frame_at_a_time(studio16, held):
    job, _params, _unseen = held
    runner = RefineRunner(studio16.rig, studio16.background)
    with pytest.raises(RuntimeError, match="no frame"):
        runner.result()
    runner.submit(job, studio16.images[8])
    with pytest.raises(RuntimeError, match="not been collected"):
        runner.submit(job, studio16.images[8])
