"""Progress that never goes silent: a tqdm bar on a terminal, a line per interval otherwise.

Two pieces:

:class:`Progress`
    Counted work (views, images, steps).  On a terminal it is a tqdm bar that a
    background thread refreshes every ``interval`` seconds, so elapsed time and ETA
    move even while one step takes longer than the interval (a 12 s training step).
    Elsewhere (a log file, a pipe, CI) it prints one line per interval::

        sr train: 3/200 steps (1.5%), 0:36 elapsed, ETA 39:24

:func:`heartbeat`
    Wraps a whole command (:func:`synxray.cli.main` uses it): from 2.5 intervals (5 s) after
    the start, whenever nothing has been written to stdout or stderr for ``interval``
    seconds, it prints what is running
    and for how long (``synxray carm: rendering (physics), 0:06 elapsed``), with an ETA
    when the stage was given an expected duration.  :func:`stage` names the current
    stage with one call.

The interval is 2 s, ``$SYNXRAY_PROGRESS_INTERVAL`` (seconds) overrides it.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import threading
import time

__all__ = ["Progress", "heartbeat", "stage", "quiet", "interval", "format_seconds"]


def interval() -> float:
    """Seconds between progress lines: ``$SYNXRAY_PROGRESS_INTERVAL`` or 2."""
    try:
        v = float(os.environ.get("SYNXRAY_PROGRESS_INTERVAL", "2"))
    except ValueError:
        return 2.0
    return v if math.isfinite(v) and v > 0 else 2.0


def format_seconds(s: float) -> str:
    """``m:ss`` or ``h:mm:ss`` (``?`` for an unknown or infinite time)."""
    if s is None or not math.isfinite(s) or s < 0:
        return "?"
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


def _isatty(f) -> bool:
    try:
        return bool(f.isatty())
    except (AttributeError, ValueError, OSError):
        return False


class Progress:
    """Counted progress with an ETA, never silent for more than ``interval`` seconds.

    Parameters
    ----------
    total : int or None
        Units of work expected (None: unknown, no ETA).
    desc : str
        What is being done, first on every line (``"sr train"``).
    unit : str
        Name of one unit (``"step"``, ``"img"``, ``"view"``).
    initial : int
        Units already done (a resumed run); the rate and ETA count only new units.
    file : text stream, optional
        Where to write (default ``sys.stderr`` at construction).
    enabled : bool
        False: a no-op (``--quiet``, DDP ranks other than 0).
    tty : bool, optional
        Force the terminal bar (True) or the line mode (False); default ``file.isatty()``.
    every : float, optional
        Seconds between lines or refreshes (default :func:`interval`).
    """

    def __init__(self, total=None, desc="", unit="it", *, initial=0, file=None, enabled=True, tty=None, every=None):
        self.total = None if total is None else int(total)
        self.desc, self.unit = desc, unit
        self.n = self._n0 = int(initial)
        self.file = file if file is not None else sys.stderr
        self.enabled = bool(enabled)
        self.every = float(every) if every is not None else interval()
        self.tty = _isatty(self.file) if tty is None else bool(tty)
        self.postfix = ""
        self._t0 = time.monotonic()
        self._last_line = self._t0
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._bar = None
        self._thread = None
        if not self.enabled:
            return
        if self.tty:
            from tqdm import tqdm

            self._bar = tqdm(
                total=self.total,
                initial=self.n,
                desc=desc,
                unit=unit,
                file=self.file,
                dynamic_ncols=True,
                mininterval=0.5,
            )
        self._thread = threading.Thread(target=self._tick, name=f"progress {desc}", daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------- state

    @property
    def elapsed(self) -> float:
        return time.monotonic() - self._t0

    def eta(self) -> float | None:
        """Seconds left at the rate of the units done so far (None before the first unit)."""
        done = self.n - self._n0
        if self.total is None or done <= 0:
            return None
        return max(self.total - self.n, 0) * self.elapsed / done

    def line(self) -> str:
        """The progress line: done/total, percentage, elapsed, ETA, postfix."""
        if self.total:
            head = f"{self.n}/{self.total} {self.unit}s ({100.0 * self.n / self.total:.1f}%)"
        else:
            head = f"{self.n} {self.unit}s"
        eta = self.eta()
        tail = f", ETA {format_seconds(eta)}" if eta is not None else (", ETA ?" if self.total else "")
        post = f", {self.postfix}" if self.postfix else ""
        return f"{self.desc}: {head}, {format_seconds(self.elapsed)} elapsed{tail}{post}"

    # ---------------------------------------------------------------- updates

    def update(self, n: int = 1) -> None:
        """``n`` more units done; in line mode prints a line when ``every`` seconds have passed."""
        if not self.enabled:
            return
        with self._lock:
            self.n += int(n)
            if self._bar is not None:
                self._bar.update(int(n))
            elif time.monotonic() - self._last_line >= self.every:
                self._emit()

    def set_postfix(self, text: str) -> None:
        """Extra text at the end of the line (``"loss 0.031"``)."""
        with self._lock:
            self.postfix = str(text)
            if self._bar is not None:
                self._bar.set_postfix_str(self.postfix, refresh=False)

    def write(self, msg: str) -> None:
        """Print a message line without breaking the bar."""
        if not self.enabled:
            print(msg, file=self.file, flush=True)
            return
        with self._lock:
            if self._bar is not None:
                self._bar.write(msg, file=self.file)
            else:
                print(msg, file=self.file, flush=True)

    def _emit(self) -> None:
        print(self.line(), file=self.file, flush=True)
        self._last_line = time.monotonic()

    def _tick(self) -> None:
        while not self._stop.wait(min(self.every, 0.25)):
            with self._lock:
                if self._stop.is_set():
                    return
                if time.monotonic() - self._last_line < self.every:
                    continue
                if self._bar is not None:
                    self._bar.refresh()  # elapsed and ETA move between slow steps
                    self._last_line = time.monotonic()
                else:
                    self._emit()

    def close(self) -> None:
        """Stop the refresher; in line mode print the final line."""
        if not self.enabled or self._stop.is_set():
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        with self._lock:
            if self._bar is not None:
                self._bar.close()
            else:
                self._emit()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


# ------------------------------------------------------------------ heartbeat of a whole command


class _Watched:
    """A text stream that records when it was last written to (the heartbeat reads it)."""

    def __init__(self, stream, beat):
        self._stream, self._beat = stream, beat

    def write(self, s):
        if s:
            self._beat._wrote(self._stream)
        return self._stream.write(s)

    def __getattr__(self, name):
        return getattr(self._stream, name)


class _Heartbeat:
    def __init__(self, desc, file, every):
        self.desc, self.file, self.every = desc, file, every
        self.stage, self.expected = "", None
        self.t0 = self._stage_t0 = self._last = time.monotonic()
        self._status_shown = False
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.tty = _isatty(file)

    def _wrote(self, stream):
        with self._lock:
            self._last = time.monotonic()
            if self._status_shown and stream is self.file:
                self.file.write("\r\033[K")  # clear the status line before other output
                self._status_shown = False

    def set_stage(self, name, expected):
        with self._lock:
            self.stage, self.expected, self._stage_t0 = name, expected, time.monotonic()

    def line(self) -> str:
        now = time.monotonic()
        what = f"{self.desc}: {self.stage}" if self.stage else f"{self.desc}: working"
        out = f"{what}, {format_seconds(now - self.t0)} elapsed"
        if self.expected:
            left = self.expected - (now - self._stage_t0)
            out += (
                f", ETA {format_seconds(left)}"
                if left > 0
                else f", taking longer than the usual {format_seconds(self.expected)}"
            )
        return out

    def run(self):
        while not self._stop.wait(0.25):
            with self._lock:
                now = time.monotonic()
                # the first status after 2.5 intervals (5 s): a command that ends sooner, or fails
                # on bad input after its imports, prints only its own line
                if now - self._last < self.every or now - self.t0 < 2.5 * self.every:
                    continue
                text = self.line()
                if self.tty:
                    self.file.write("\r\033[K" + text)
                    self._status_shown = True
                else:
                    self.file.write(text + "\n")
                self.file.flush()
                self._last = time.monotonic()

    def finish(self):
        self._stop.set()
        with self._lock:
            if self._status_shown:
                self.file.write("\r\033[K")
                self.file.flush()
                self._status_shown = False


_current: list = []  # the active heartbeat (innermost last)


@contextlib.contextmanager
def heartbeat(desc: str, *, enabled: bool = True, every: float | None = None):
    """Print what is running whenever stdout and stderr have been quiet for ``every`` seconds.

    ``sys.stdout`` and ``sys.stderr`` are wrapped for the duration (writes pass straight
    through; only their time is noted), and a daemon thread writes the status to stderr:
    a line per interval, or one status line rewritten in place on a terminal.
    """
    if not enabled:
        yield None
        return
    beat = _Heartbeat(desc, sys.stderr, every if every is not None else interval())
    old_out, old_err = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = _Watched(old_out, beat), _Watched(old_err, beat)
    beat.file = old_err
    thread = threading.Thread(target=beat.run, name=f"heartbeat {desc}", daemon=True)
    _current.append(beat)
    thread.start()
    try:
        yield beat
    finally:
        beat.finish()
        thread.join()
        _current.remove(beat)
        if isinstance(sys.stdout, _Watched) and sys.stdout._beat is beat:
            sys.stdout = old_out
        if isinstance(sys.stderr, _Watched) and sys.stderr._beat is beat:
            sys.stderr = old_err


def stage(name: str, expected_s: float | None = None) -> None:
    """Name the stage the heartbeat reports (``"loading the CT"``); ``expected_s`` gives it an ETA.

    A no-op outside :func:`heartbeat` (library use).
    """
    if _current:
        _current[-1].set_stage(name, expected_s)


def quiet() -> None:
    """End the heartbeat's status lines for the rest of the command (a server once it is ready)."""
    if _current:
        _current[-1].finish()
