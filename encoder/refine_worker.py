"""The silhouettes' refinement of a frame: inline, or on a worker process one frame behind
the fit.

On the tracking bench's 40-point path the steady frame is the tracker (about 55 ms of 90)
and the refinement of the fitted pose by the silhouettes (about 35 ms,
:class:`encoder.silhouette.HeldLimbRefiner`). Neither needs the other's result of the same
frame: the refined pose is the frame's output, and what it feeds back (the limbs' offsets
taken from the refined poses every ``OUTLINE_EVERY`` frames,
:data:`encoder.service.OUTLINE_OFFSETS`) is needed only by the next frame's tracking. So
:class:`encoder.service.MotionPipeline` hands frame i's refinement to a :class:`RefineRunner`
after fitting it; inline it collects the result at once, and with ``process=True`` (``encode
--refine-process``) a worker process refines while frame i+1 is tracked, on the other core,
and the result is collected after that tracking (before it, where the frame's pose renews
the limbs' offsets), so both ways give the same output, bit for bit, the worker's a frame
later. OpenCV's threads in this process are one while the worker runs: with the tracker's
two OpenCV threads beside it the worker gained nothing measurable on the 2-core reference
machine; one thread each, 0-15 % a frame where it gained at all (the machine's hour swings
more than that: docs/ARCHITECTURE.md). A worker thread gained nothing (the refinement holds
the GIL as the tracker does).

The worker is ``python -m encoder.refine_worker`` (a process of its own: no start method of
:mod:`multiprocessing` re-imports the caller's main script, as ``spawn`` would, nor forks a
process that holds Zenoh's and OpenCV's threads), fed pickles over a pair of pipes: the rig and
the plates once, then each frame's :class:`encoder.silhouette.RefineJob` and images; it answers
with the refined pose. A worker that fails or dies costs nothing but speed: the runner logs
it, refines that frame inline (an error of the refinement itself then raises here, with its
own traceback) and goes on without the worker.
"""

from __future__ import annotations

import logging
import os
import pickle
import signal
import subprocess
import sys
import traceback
import weakref
from pathlib import Path

import cv2
import numpy as np

from encoder.silhouette import HeldLimbRefiner, RefineJob
from shared.camera import Rig

log = logging.getLogger(__name__)

_COUNTERS = ("frames_moved", "seen_moved", "seen_rejected")


class RefineRunner:
    """Refines one frame at a time, one frame behind: :meth:`submit` a frame's job and its
    images, then :meth:`result` gives the refined pose (P,) and the held rotations no view
    showed (``HeldLimbRefiner.last_unseen``) before the next is submitted. ``refiner`` is the
    inline :class:`HeldLimbRefiner` (its counters count the worker's frames too)."""

    def __init__(self, rig: Rig, background: np.ndarray, *, process: bool = False) -> None:
        self.refiner = HeldLimbRefiner(rig, background)
        self._pending: tuple | None = None
        self._proc: subprocess.Popen | None = None
        self._to = self._from = None
        if process:
            self._start(rig, np.asarray(background))

    @property
    def pending(self) -> bool:
        """A frame has been submitted and its result not yet taken."""
        return self._pending is not None

    @property
    def worker(self) -> bool:
        """The frames go to a worker process."""
        return self._proc is not None

    def _start(self, rig: Rig, background: np.ndarray) -> None:
        job_r, job_w = os.pipe()
        out_r, out_w = os.pipe()
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[1])  # the checkout or site-packages
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "encoder.refine_worker", str(job_r), str(out_w)],
                pass_fds=(job_r, out_w), env=env, stdin=subprocess.DEVNULL)
        except OSError as exc:
            for fd in (job_r, job_w, out_r, out_w):
                os.close(fd)
            log.warning("the limb refinement's worker process did not start (%s): the "
                        "frames are refined inline", exc)
            return
        finally:
            if self._proc is not None:
                os.close(job_r)
                os.close(out_w)
        self._to, self._from = os.fdopen(job_w, "wb"), os.fdopen(out_r, "rb")
        # One core each: OpenCV's own threads in this process would contend with the worker
        # (the module's docstring).
        self._cv_threads = cv2.getNumThreads()
        cv2.setNumThreads(1)
        self._finalizer = weakref.finalize(self, _stop, self._proc, self._to, self._from,
                                           self._cv_threads)
        if not self._send(("init", rig, background)):
            self._lost("it did not take the rig")

    def _send(self, message) -> bool:
        try:
            pickle.dump(message, self._to, protocol=pickle.HIGHEST_PROTOCOL)
            self._to.flush()
            return True
        except OSError:  # BrokenPipeError: the worker is gone
            return False

    def _lost(self, why: str) -> None:
        proc, self._proc = self._proc, None
        self._finalizer()
        log.warning("the limb refinement's worker process %s (exit code %s): this frame and "
                    "the rest are refined inline", why, proc.poll())

    def submit(self, job: RefineJob, images: np.ndarray) -> None:
        if self._pending is not None:
            raise RuntimeError("the last frame's refinement has not been collected")
        if self._proc is not None:
            if self._send(("job", job, images)):
                self._pending = ("sent", job, images)
                return
            self._lost("has gone")
        self._pending = ("done", self.refiner.run(job, images), self.refiner.last_unseen.copy())

    def result(self) -> tuple[np.ndarray, np.ndarray]:
        if self._pending is None:
            raise RuntimeError("no frame's refinement is pending")
        kind, a, b = self._pending
        self._pending = None
        if kind == "done":
            return a, b
        try:
            reply = pickle.load(self._from)
        except (EOFError, OSError, pickle.UnpicklingError):
            reply = ("died",)
        if reply[0] == "ok":
            _, params, unseen, counts = reply
            for name, n in zip(_COUNTERS, counts, strict=True):
                setattr(self.refiner, name, getattr(self.refiner, name) + n)
            self.refiner.last_unseen = unseen
            return params, unseen
        if reply[0] == "error":
            log.debug("the limb refinement's worker failed:\n%s", reply[1])
            self._lost("failed on a frame")
        else:
            self._lost("died")
        params = self.refiner.run(a, b)  # the refinement's own error raises here
        return params, self.refiner.last_unseen.copy()

    def close(self) -> None:
        """Stops the worker (a pending result is dropped)."""
        self._pending = None
        if self._proc is not None:
            self._proc = None
            self._finalizer()


def _stop(proc: subprocess.Popen, to, from_, cv_threads: int) -> None:
    """Ends the worker: the stop message, its pipes closed, then waited for (killed if it
    hangs); OpenCV's threads in this process back to ``cv_threads``."""
    cv2.setNumThreads(cv_threads)
    try:
        pickle.dump(("stop",), to)
        to.flush()
    except (OSError, ValueError):
        pass
    for f in (to, from_):
        try:
            f.close()
        except OSError:
            pass
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def main(argv: list[str] | None = None) -> int:
    """The worker: ``python -m encoder.refine_worker JOB_FD RESULT_FD``; ends at "stop" or
    when the encoder's end of the pipe closes."""
    job_fd, out_fd = (int(a) for a in (sys.argv[1:] if argv is None else argv))
    # Ctrl-C reaches the whole process group: the encoder stops the worker (or closes the
    # pipe) as it shuts down, and the worker prints no traceback of its own meanwhile.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    cv2.setNumThreads(1)  # the encoder's process has the other core
    src, dst = os.fdopen(job_fd, "rb"), os.fdopen(out_fd, "wb")
    refiner: HeldLimbRefiner | None = None
    while True:
        try:
            message = pickle.load(src)
        except EOFError:
            return 0
        if message[0] == "stop":
            return 0
        if message[0] == "init":
            refiner = HeldLimbRefiner(message[1], message[2])
            continue
        _, job, images = message
        before = [getattr(refiner, name) for name in _COUNTERS]
        try:
            params = refiner.run(job, images)
            counts = [getattr(refiner, name) - b for name, b in zip(_COUNTERS, before,
                                                                   strict=True)]
            reply = ("ok", params, refiner.last_unseen, counts)
        except Exception:  # noqa: BLE001 - the encoder refines the frame again, and raises
            reply = ("error", traceback.format_exc())
        try:
            pickle.dump(reply, dst, protocol=pickle.HIGHEST_PROTOCOL)
            dst.flush()
        except OSError:  # the encoder has gone
            return 0


if __name__ == "__main__":
    sys.exit(main())
