"""A segmentation network in a process of its own: frames in, masks out.

The scan hands each tick's frame to the network while the rig advances the next tick
(`learner.scan.policy`, one tick of image latency). In a thread of the same process that
overlap did not happen: torch needs the interpreter lock between operators, the rig's servo
and contact code holds it in Python, and a frame took 44 ms instead of 19 ms (the tick got
slower, not faster). A child process has its own interpreter lock.

`SegWorker(model_dir)` starts `python -m learner.seg.worker MODEL_DIR THREADS`, which loads the
model with `Segmenter.load`, runs it on a grey frame (`Segmenter.warm_up`: the first real frame
is then as fast as the rest) and answers requests on its stdin/stdout, one at a time and in
order: a request is a 12-byte header (magic, byte count, height, width) and the uint8 frame; an
answer is the same header and the mask packed one bit per pixel, or an error message. The masks
are those `Segmenter.predict` gives in the caller's own process (same code, same thread count).

`submit(frame)` sends a frame and returns at once; `result()` of what it returns waits for the
mask (one frame at a time). Calling the worker (`worker(frame)`) does both, so it serves
wherever a segmentation function `frame -> mask` is expected.
"""

from __future__ import annotations

import os
import select
import struct
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from typing import IO, BinaryIO

import numpy as np

from learner.errors import LearnerError

_HEADER = struct.Struct("<4sIHH")
_FRAME = b"FRM1"
_MASK = b"MSK1"
_ERROR = b"ERR1"
_READY = b"RDY1"
START_TIMEOUT_S = 120.0  # importing torch and loading a model on a busy machine
ANSWER_TIMEOUT_S = 60.0


class SegWorkerError(LearnerError):
    """The segmentation process could not start, failed on a frame, or went away."""


class _Pending:
    """One frame sent to the worker; `result()` waits for its mask."""

    def __init__(self, worker: SegWorker) -> None:
        self._worker = worker
        self._mask: np.ndarray | None = None
        self._error: BaseException | None = None
        self._done = False

    def result(self) -> np.ndarray:
        if not self._done:
            self._done = True
            try:
                self._mask = self._worker._read_answer()
            except BaseException as exc:
                self._error = exc
                self._worker._kill()  # out of step with its answers: not to be used again
        if self._error is not None:
            raise self._error
        assert self._mask is not None
        return self._mask


class SegWorker:
    """A `Segmenter` in a child process (see the module docstring).

    Args:
        model_dir: a segmentation model folder (`Segmenter.load` accepts it).
        threads: torch threads in the child.

    Raises:
        SegWorkerError: the child cannot be started (it reports a bad model on the first
            frame, with the child's own message).
    """

    def __init__(self, model_dir: str | Path, *, threads: int = 1) -> None:
        self.model_dir = str(model_dir)
        self._err = tempfile.TemporaryFile()
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "learner.seg.worker", self.model_dir, str(int(threads))],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=self._err,
            )
        except OSError as exc:
            self._err.close()
            raise SegWorkerError(f"could not start the segmentation process: {exc}") from None
        self._ready = False
        self._outstanding = 0
        self._lock = threading.Lock()

    @property
    def ready(self) -> bool:
        """Whether the child has said its model is loaded (see `wait_ready`)."""
        return self._ready and self.alive

    @property
    def alive(self) -> bool:
        """Whether the child is running and in step (a failed frame kills it)."""
        return self._proc.poll() is None

    def wait_ready(self) -> None:
        """Block until the child has loaded its model (a scan calls this before it starts).

        Raises:
            SegWorkerError: the model could not be loaded, or the child died.
        """
        with self._lock:
            if not self._ready:
                try:
                    self._read_greeting()
                except SegWorkerError:
                    self._kill()
                    raise

    # -- the segmentation function ---------------------------------------------------------

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        """The mask of one frame (waits for it)."""
        return self.submit(frame).result()

    def submit(self, frame: np.ndarray) -> _Pending:
        """Send one uint8 (H, W) frame; the returned object's `result()` is its bool mask."""
        arr = np.ascontiguousarray(frame)
        if arr.dtype != np.uint8 or arr.ndim != 2:
            raise SegWorkerError(f"frames must be uint8 (H, W), got {arr.dtype} {arr.shape}")
        stdin = self._pipe_in()
        with self._lock:
            if self._outstanding:
                raise SegWorkerError("one frame at a time: collect the previous mask first")
            try:
                stdin.write(_HEADER.pack(_FRAME, arr.nbytes, *arr.shape))
                stdin.write(arr.tobytes())
                stdin.flush()
            except (BrokenPipeError, OSError, ValueError):
                if not self._ready:  # it died starting: its greeting says why
                    self._read_greeting()
                raise self._gone("while sending a frame") from None
            self._outstanding += 1
        return _Pending(self)

    def close(self) -> None:
        """End the child process (it finishes the frame in hand first)."""
        proc = self._proc
        if proc.stdin is not None and not proc.stdin.closed:
            try:
                proc.stdin.close()
            except OSError:
                pass
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5.0)
        if proc.stdout is not None:
            proc.stdout.close()
        self._err.close()

    def __enter__(self) -> SegWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # a worker nobody closed must not outlive its owner
        self._kill()

    def _kill(self) -> None:
        proc = getattr(self, "_proc", None)
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()

    # -- the pipe --------------------------------------------------------------------------

    def _pipe_in(self) -> IO[bytes]:
        stdin = self._proc.stdin
        if stdin is None or stdin.closed:
            raise SegWorkerError("the segmentation process is closed")
        return stdin

    def _read_answer(self) -> np.ndarray:
        out = self._proc.stdout
        assert out is not None
        if not self._ready:
            self._read_greeting()
        magic, n, h, w = self._read_header(out, ANSWER_TIMEOUT_S, "on a frame")
        self._outstanding -= 1
        body = self._read_exact(out, n, ANSWER_TIMEOUT_S, "on a frame")
        if magic == _ERROR:
            raise SegWorkerError(body.decode("utf-8", "replace"))
        if magic != _MASK:
            raise self._gone("with a garbled answer")
        bits = np.frombuffer(body, dtype=np.uint8)
        return np.unpackbits(bits, count=h * w).reshape(h, w).astype(bool)

    def _read_greeting(self) -> None:
        out = self._proc.stdout
        assert out is not None
        magic, n, _, _ = self._read_header(out, START_TIMEOUT_S, "while starting")
        greeting = self._read_exact(out, n, START_TIMEOUT_S, "while starting")
        if magic == _ERROR:
            raise SegWorkerError(greeting.decode("utf-8", "replace"))
        if magic != _READY:
            raise self._gone("with a garbled greeting")
        self._ready = True

    def _read_header(
        self, out: IO[bytes], timeout_s: float, when: str
    ) -> tuple[bytes, int, int, int]:
        raw = self._read_exact(out, _HEADER.size, timeout_s, when)
        magic, n, h, w = _HEADER.unpack(raw)
        return magic, n, h, w

    def _read_exact(self, out: IO[bytes], n: int, timeout_s: float, when: str) -> bytes:
        buf = bytearray()
        fd = out.fileno()
        while len(buf) < n:
            ready, _, _ = select.select([fd], [], [], timeout_s)
            if not ready:
                raise SegWorkerError(
                    f"the segmentation process did not answer within {timeout_s:.0f} s {when}"
                )
            chunk = os.read(fd, n - len(buf))
            if not chunk:
                raise self._gone(when)
            buf += chunk
        return bytes(buf)

    def _gone(self, when: str) -> SegWorkerError:
        code = self._proc.poll()
        self._err.seek(0)
        tail = self._err.read()[-600:].decode("utf-8", "replace").strip()
        how = f"exited with code {code}" if code is not None else "stopped answering"
        detail = f": {tail.splitlines()[-1]}" if tail else ""
        return SegWorkerError(f"the segmentation process {how} {when}{detail}")


# ---- the child --------------------------------------------------------------------------------


def _serve(model_dir: str, threads: int, proto_in: BinaryIO, proto_out: BinaryIO) -> int:
    from learner.seg.infer import Segmenter

    def send(magic: bytes, body: bytes, h: int = 0, w: int = 0) -> None:
        proto_out.write(_HEADER.pack(magic, len(body), h, w))
        proto_out.write(body)
        proto_out.flush()

    try:
        seg = Segmenter.load(model_dir, threads=threads)
        seg.warm_up()  # ready means the first frame is as fast as the others
    except Exception as exc:  # told to the parent on its first frame
        send(_ERROR, f"could not load segmentation model {model_dir}: {exc}".encode())
        return 1
    send(_READY, b"")
    while True:
        raw = proto_in.read(_HEADER.size)
        if len(raw) < _HEADER.size:
            return 0  # the parent closed the pipe: done
        magic, n, h, w = _HEADER.unpack(raw)
        body = proto_in.read(n)
        if magic != _FRAME or len(body) != n or n != h * w:
            send(_ERROR, b"malformed frame request")
            return 2
        frame = np.frombuffer(body, dtype=np.uint8).reshape(h, w)
        try:
            mask = seg.predict(frame)
        except Exception as exc:
            send(_ERROR, f"segmentation failed: {type(exc).__name__}: {exc}".encode())
            continue
        send(_MASK, np.packbits(mask.reshape(-1)).tobytes(), h, w)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        print("usage: python -m learner.seg.worker MODEL_DIR THREADS", file=sys.stderr)
        return 2
    # the protocol owns the real stdout; anything printed goes to stderr
    proto_out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    return _serve(args[0], int(args[1]), sys.stdin.buffer, proto_out)


if __name__ == "__main__":
    sys.exit(main())
