"""What `run` watches while a stage works: the memory it takes, how it ended, and its progress bars.

Memory is sampled from /proc (Linux), so the figure for a stage includes the worker processes it
starts (the stereo's pool, Blender), which the process's own ru_maxrss leaves out; where /proc is
missing the figures are left out, not the run. Watches nest: reconstruct watches each of its steps
inside the watch `run` keeps on the whole stage (see MemoryWatch). Progress: the stages' tqdm bars redraw one line,
which a log file gets as one endless line or, since tqdm turns itself off where stderr is not a
terminal, not at all; `LineProgress` gives a log one line per few percent instead.
"""

from __future__ import annotations

import os
import re
import signal
import sys
import threading
import time
from pathlib import Path
from typing import IO

from ..pipeline.workdir import WorkDir

GB = 1024**3


def machine_memory() -> tuple[float, float] | None:
    """(in use, total) of this machine's memory in bytes from /proc/meminfo; None where there is none.
    In use is total less MemAvailable: what the kernel could not hand out without swapping or killing."""
    try:
        fields = dict(line.split(":", 1) for line in Path("/proc/meminfo").read_text().splitlines() if ":" in line)
        total = int(fields["MemTotal"].split()[0]) * 1024
        available = int(fields["MemAvailable"].split()[0]) * 1024
    except (OSError, KeyError, ValueError, IndexError):
        return None
    return float(total - available), float(total)


def _children(pid: int) -> list[int]:
    out: list[int] = []
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for task in tasks:
        try:
            out += [int(c) for c in Path(f"/proc/{pid}/task/{task}/children").read_text().split()]
        except (OSError, ValueError):
            continue
    return out


def tree_rss(pid: int | None = None) -> float | None:
    """Resident memory (bytes) of a process and all its descendants; None without /proc."""
    page = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096
    total, todo, seen = 0, [pid or os.getpid()], set()
    while todo:
        current = todo.pop()
        if current in seen:
            continue
        seen.add(current)
        try:
            total += int(Path(f"/proc/{current}/statm").read_text().split()[1]) * page
        except (OSError, ValueError, IndexError):
            if current == (pid or os.getpid()):
                return None
            continue  # a child that ended between the listing and the read
        todo += _children(current)
    return float(total)


_NESTING = threading.Lock()
_open_watches = 0


class MemoryWatch:
    """Peaks while a block runs: this process with its descendants, and the machine's memory in use.

    The outermost watch also has this process's own peak exactly, from the kernel's high-water mark
    (VmHWM), which it resets as it starts. A watch inside another one leaves the mark alone, or the
    outer watch would read the peak since the inner one started instead of its own: it has samples only.
    """

    def __init__(self, interval: float = 0.2) -> None:
        self.interval = interval
        self.stage_peak: float | None = None
        self.machine_peak: float | None = None
        self.machine_total: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._outermost = False

    def sample(self) -> None:
        rss = tree_rss()
        if rss is not None:
            self.stage_peak = max(self.stage_peak or 0.0, rss)
        machine = machine_memory()
        if machine is not None:
            self.machine_peak = max(self.machine_peak or 0.0, machine[0])
            self.machine_total = machine[1]

    def _loop(self) -> None:
        while not self._stop.wait(self.interval):
            self.sample()

    def __enter__(self) -> MemoryWatch:
        global _open_watches
        with _NESTING:
            self._outermost = _open_watches == 0
            _open_watches += 1
        if self._outermost:
            try:  # this process's own peak from here on, exactly (Linux 4.0+: "5" resets VmHWM)
                Path("/proc/self/clear_refs").write_text("5")
            except OSError:
                pass
        self.sample()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        global _open_watches
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.sample()
        with _NESTING:
            _open_watches -= 1
        if not self._outermost:
            return
        # A peak between two samples: this process's own is known exactly, its workers' are not.
        try:
            status = Path("/proc/self/status").read_text()
            own = int(next(line for line in status.splitlines() if line.startswith("VmHWM:")).split()[1]) * 1024
        except (OSError, StopIteration, ValueError, IndexError):
            return
        self.stage_peak = max(self.stage_peak or 0.0, float(own))

    def record(self) -> dict:
        """The peaks for run.json, in GB (what is unknown is left out)."""
        out = {}
        if self.stage_peak is not None:
            out["peak_memory_gb"] = round(self.stage_peak / GB, 2)
        if self.machine_peak is not None:
            out["machine_memory_in_use_gb"] = round(self.machine_peak / GB, 2)
        return out


def describe_exit(code: int, watch: MemoryWatch | None = None) -> str:
    """How a stage's process ended, in words: a negative code is the signal that ended it (subprocess)."""
    if code >= 0:
        return f"it stopped with exit code {code}"
    number = -code
    try:
        name = signal.Signals(number).name
    except ValueError:
        name = f"signal {number}"
    if number == getattr(signal, "SIGKILL", 9):
        # The kernel's out-of-memory killer sends SIGKILL and nothing else does unless a person does.
        words = f"it was killed by the system ({name}), probably for lack of memory"
        if watch is not None and watch.machine_peak is not None and watch.machine_total:
            words += (f": {watch.machine_peak / GB:.1f} GB of the machine's {watch.machine_total / GB:.1f} GB in use "
                      "at the time")  # fmt: skip
            if watch.stage_peak:
                words += f", {watch.stage_peak / GB:.1f} GB of it this stage's"
        return words + "; try --memory or a smaller --dense-size"
    if number in (getattr(signal, "SIGSEGV", 11), getattr(signal, "SIGBUS", 7), getattr(signal, "SIGABRT", 6)):
        return f"it crashed ({name})"
    return f"it was stopped by a signal ({name})"


_STATUS = re.compile(r"^(?P<desc>[^:|]*?):?\s*(?P<pct>\d{1,3})%\|")
_ESCAPE = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


class LineProgress:
    """A stand-in for stderr while `run`'s stages work with it going to a file or pipe.

    It says it is a terminal, so that tqdm draws its bars, and turns each bar's redraws into whole
    lines: one whenever the bar has moved `step` percent since its last line (or, for a bar without
    a total, `every` seconds since), and its last state when it closes. Anything else passes through.
    """

    def __init__(self, stream: IO[str], step: int = 5, every: float = 60.0) -> None:
        self.stream = stream
        self.step = step
        self.every = every
        self._last: dict[str, tuple[int, float]] = {}  # bar -> (percent or -1, time) of its last line
        self._buffer = ""

    def isatty(self) -> bool:
        return True

    def fileno(self) -> int:
        return self.stream.fileno()

    def flush(self) -> None:
        self.stream.flush()

    @property
    def encoding(self) -> str:
        return getattr(self.stream, "encoding", "utf-8")

    def __getattr__(self, name: str) -> object:  # buffer, errors, ...: the stream's own
        return getattr(self.stream, name)

    def write(self, text: str) -> int:
        self._buffer += _ESCAPE.sub("", text)
        # A redraw ends with the next "\r"; a plain line ends with "\n".
        while True:
            cut = min((i for i in (self._buffer.find("\r"), self._buffer.find("\n")) if i >= 0), default=-1)
            if cut < 0:
                break
            piece, ending, self._buffer = self._buffer[:cut], self._buffer[cut], self._buffer[cut + 1 :]
            self._piece(piece.strip(), ending)
        return len(text)

    def _piece(self, piece: str, ending: str) -> None:
        if not piece:
            return  # a bar with leave=False wiping itself
        match = _STATUS.match(piece)
        if match is None and ending == "\n":
            self.stream.write(piece + "\n")  # ordinary text
            return
        # A redraw, ended by the next one's "\r" or, where bars are stacked (tqdm's position), by the
        # "\n" that moves to the next bar's line. The bar's name is what comes before its first colon.
        bar = (match.group("desc") if match else piece.split(":", 1)[0]).strip()
        pct = int(match.group("pct")) if match else -1
        now = time.monotonic()
        last = self._last.get(bar)
        if pct >= 0:
            # A new bar of the same name starts lower than the last one ended: a new series.
            due = last is None or pct < last[0] or pct >= last[0] + self.step or (pct == 100 and last[0] != 100)
        else:
            due = last is None or now - last[1] >= self.every
        if due:
            self._last[bar] = (pct, now)
            self.stream.write(piece + "\n")
            self.stream.flush()

    def finish(self) -> None:
        """Write what is left of a line not ended yet."""
        rest, self._buffer = self._buffer.strip(), ""
        if _STATUS.match(rest):
            self._piece(rest, "\r")  # a bar's last redraw: a line only if due
        elif rest:
            self.stream.write(rest + "\n")
        self.stream.flush()

    def reset(self) -> None:
        """Forget the bars (a stage ended): the next stage's bars of the same name start a new series."""
        self._last.clear()


def renders_missing(workdir: Path) -> str | None:
    """Why WORKDIR has no renders of its current results, as `run` recorded it in run.json; None if it did not."""
    import json

    try:
        reason = json.loads(WorkDir(workdir).run_record.read_text()).get("renders_missing")
    except (OSError, ValueError, AttributeError):
        return None
    return str(reason) if reason else None


def line_progress_needed(stream: IO[str] | None = None) -> bool:
    stream = stream or sys.stderr
    try:
        return not stream.isatty()
    except (AttributeError, ValueError):
        return True


__all__ = ["GB", "LineProgress", "MemoryWatch", "describe_exit", "line_progress_needed", "machine_memory",
           "renders_missing", "tree_rss"]


PLAN_MEMORY_SHARE = 0.6  # of the machine's memory: what a stage plans for without --memory (fusion's share too)


def memory_budget(memory_gb: float | None, share: float = PLAN_MEMORY_SHARE) -> float:
    """The bytes a stage plans its work for: `memory_gb` (its --memory) when given, else `share` of this machine's
    physical memory (project and measure; fusion takes the same share, stages/fusion.py)."""
    if memory_gb is not None:
        return float(memory_gb) * GB
    try:
        total = float(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):  # no sysconf (Windows): /proc's figure, else no limit
        machine = machine_memory()
        total = machine[1] if machine else float("inf")
    return share * total
