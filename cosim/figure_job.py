"""Figures 4 and 5 drawn by a child process that loads matplotlib while the run goes.

matplotlib takes about as long to import as the whole 20 s hover run takes to set up and
fly, so a run that writes figures starts the child first (:meth:`FigureJob.start`, which
imports the standard library only): the child imports numpy, matplotlib and
:mod:`quadcosim.cosim.plots` and loads the font on one processor while the run goes on
the other, then waits for the recorded columns. :meth:`FigureJob.submit` sends them when
the run ends and :meth:`FigureJob.wait` returns the paths of the two PNGs once both are
written, or raises: :class:`OSError` (with the file's name) when a PNG cannot be written,
:class:`FigureError` for any other failure of the child, with its message.
:meth:`FigureJob.close` ends a child that was given nothing to draw (a failed set-up).

The child is a new interpreter (``python -P -m quadcosim.cosim.figure_job``), or, for
``quadcosim run`` on Linux, a fork of the run's process made once numpy is imported
(``FigureJob.start(fork=True)``: no second interpreter, no second numpy import). It
draws the two figures in two processes where ``os.fork`` exists (it forks once its
imports are done, so the second process costs no second import), else one after the
other. It runs in a session of its own: Ctrl-C at the terminal reaches the run, which
stops at a communication point and then has its figures drawn, not the child. If the
parent dies, the child's input closes and it exits without drawing.

The wire, per run: one line of JSON (the output folder, the title, the saturation levels,
the column names, the number of rows), then the columns as native float64, one after the
other; the child draws each run as it arrives, until its input closes. The answer: one
line of JSON per run on the child's stdout, ``{"paths": [...]}`` or
``{"error": ..., "errno": ..., "filename": ...}``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path

#: the columns figures 4 and 5 need (plots.REQUIRED_COLUMNS; defined here, where the
#: parent reads it before it has imported numpy)
REQUIRED_COLUMNS: tuple[str, ...] = (
    "time",
    "x", "y", "z", "psi", "theta", "phi",
    "x_ref", "y_ref", "z_ref", "psi_ref",
    "u", "tau_psi", "tau_theta", "tau_phi",
    "w1", "w2", "w3", "w4",
)
#: the columns sent to the child: those, and the saturation flags of fig. 5
COLUMNS: tuple[str, ...] = (
    *REQUIRED_COLUMNS, *(f"sat{i}_{a}" for a in ("theta", "phi") for i in range(1, 5)))
#: the longest wait for the child's answer once it has the data [s]
TIMEOUT = 300.0


class FigureError(RuntimeError):
    """The figures could not be drawn (the message says why); the run's other files are
    written."""


class FigureJob:
    """One child process that draws fig4.png and fig5.png of a run (or of several runs,
    in turn)."""

    def __init__(self, proc: subprocess.Popen | None):
        self.proc = proc
        self._jobs: list[tuple] = []  # per submitted run: its folder (and its data, drawn
        # here, if there is no child)

    @classmethod
    def start(cls, fork: bool = False) -> FigureJob:
        """Start the child; it loads matplotlib at once. If no child can be started, the
        job draws in this process when :meth:`wait` is called.

        ``fork=True`` (the ``quadcosim run`` and ``verify`` commands, which know their
        process) makes the child a fork of this process where that is safe: on Linux,
        with this thread the only one. The fork loads no second interpreter, and what this
        process has imported (numpy) is not imported again. Otherwise, and if the fork
        fails, the child is a new interpreter."""
        if fork and _can_fork():
            try:
                return cls(_Forked())
            except OSError:
                pass
        # one BLAS thread (unless the environment says otherwise): the child does no
        # linear algebra, and numpy starts faster
        env = {"OPENBLAS_NUM_THREADS": "1", **os.environ}
        try:
            proc = subprocess.Popen(
                [sys.executable, "-P", "-m", __name__],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                start_new_session=True, env=env)
        except OSError:
            proc = None
        return cls(proc)

    def submit(self, results: Mapping, out_dir: str | Path, title: str | None = None,
               saturation: Mapping[str, float] | None = None) -> None:
        """Send the recorded columns (``{name: 1-D array}``, the same length each) and what
        the figures need; the child draws them while this process goes on. Columns other
        than COLUMNS are not sent. A job may be given the data of several runs, one after
        the other (each into its own folder): the child draws them in turn."""
        out = Path(out_dir)
        if self.proc is None:  # no child: wait() draws here
            self._jobs.append((out, results, title, saturation))
            return
        self._jobs.append((out,))
        import numpy as np

        names = [c for c in COLUMNS if c in results]
        n = len(results["time"]) if "time" in results else 0
        head = {"out": str(out), "title": title,
                "saturation": {k: float(v) for k, v in (saturation or {}).items()},
                "columns": names, "rows": n}
        body = b"".join(np.ascontiguousarray(results[c], dtype=np.float64).tobytes()
                        for c in names)
        try:
            self.proc.stdin.write(json.dumps(head).encode() + b"\n" + body)
            self.proc.stdin.flush()
        except OSError:  # the child has died: wait() says why
            pass

    @property
    def submitted(self) -> int:
        """Runs submitted and not yet waited for."""
        return len(self._jobs)

    def wait(self, timeout: float = TIMEOUT) -> list[Path]:
        """Wait until the PNGs of every run submitted are written: their paths (fig4 and
        fig5 of each run, in order). Raises OSError or FigureError for the first run whose
        figures failed, once the others are written."""
        if not self._jobs:
            raise FigureError("no data was sent to the figure process")
        jobs, self._jobs = self._jobs, []
        if self.proc is None:
            from .plots import write_figures

            return [p for out, results, title, saturation in jobs
                    for p in write_figures(None, out, title=title, saturation=saturation,
                                           results=results)]
        proc, self.proc = self.proc, None
        try:
            out, err = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            raise FigureError(f"the figure process did not finish within {timeout:g} s")\
                from None
        answers = _answers(out)
        if isinstance(proc, _Forked):  # one pipe for both: the child's stderr is in out
            err = out
        for k in range(len(jobs)):
            answer = answers[k] if k < len(answers) else {}
            if answer.get("paths"):
                continue
            if answer.get("errno") is not None:
                raise OSError(answer["errno"], answer.get("strerror") or answer.get("error"),
                              answer.get("filename"))
            why = answer.get("error") or _last_line(err) or f"exit status {proc.returncode}"
            raise FigureError(f"the figures could not be drawn: {why}")
        return [folder / f"{w}.png" for (folder,) in jobs for w in ("fig4", "fig5")]

    def close(self) -> None:
        """End the child if it is still running (given nothing, or not waited for)."""
        proc, self.proc = self.proc, None
        if proc is not None and proc.poll() is None:
            proc.kill()
        if proc is not None:
            proc.communicate()

    def __enter__(self) -> FigureJob:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _can_fork() -> bool:
    import threading

    return sys.platform.startswith("linux") and threading.active_count() == 1


class _Forked:
    """The figure child as a fork of this process, with the part of ``subprocess.Popen``
    that :class:`FigureJob` uses: ``stdin`` (binary), ``communicate``, ``poll``, ``kill``,
    ``returncode``. The child's stdout and stderr are one pipe; it runs in a session of
    its own, as the new interpreter does, and it ends with ``os._exit`` (none of this
    process's exit handlers run in it)."""

    def __init__(self):
        r_in, w_in = os.pipe()
        r_out, w_out = os.pipe()
        for f in (sys.stdout, sys.stderr):  # nothing buffered is written twice
            if f is not None:  # (None: started without it)
                try:
                    f.flush()
                except (OSError, ValueError):
                    pass
        try:
            pid = os.fork()
        except OSError:
            for fd in (r_in, w_in, r_out, w_out):
                os.close(fd)
            raise
        if pid == 0:  # the child
            code = 1
            try:
                os.setsid()
                # the pipes' ends above 2 first (where this process was started without
                # a stdin, stdout or stderr, a pipe may have got 0, 1 or 2), then on 0-2
                import fcntl

                inp = fcntl.fcntl(r_in, fcntl.F_DUPFD, 3)
                out = fcntl.fcntl(w_out, fcntl.F_DUPFD, 3)
                os.dup2(inp, 0)
                os.dup2(out, 1)
                os.dup2(out, 2)
                for fd in {r_in, w_in, r_out, w_out, inp, out} - {0, 1, 2}:
                    os.close(fd)
                # the streams over the new 0, 1, 2, whatever this process's were
                sys.stdin = open(0, closefd=False)  # noqa: SIM115
                sys.stdout = open(1, "w", closefd=False)  # noqa: SIM115
                sys.stderr = open(2, "w", closefd=False)  # noqa: SIM115
                code = _child()
                sys.stdout.flush()
            except BaseException:  # noqa: BLE001 - never return into the parent's code
                import traceback

                traceback.print_exc()
                sys.stderr.flush()
            os._exit(code)
        os.close(r_in)
        os.close(w_out)
        self.pid = pid
        self.returncode: int | None = None
        self.stdin = os.fdopen(w_in, "wb")
        self._out = r_out
        self._read = bytearray()

    def poll(self) -> int | None:
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def kill(self) -> None:
        if self.poll() is None:
            try:
                os.kill(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass

    def communicate(self, timeout: float | None = None) -> tuple[bytes, bytes]:
        """The child's output to its end, then its exit status (``subprocess``'s
        TimeoutExpired if the output has not ended within ``timeout`` seconds)."""
        import select
        import time

        if self.stdin is not None:
            try:
                self.stdin.close()
            except OSError:
                pass
            self.stdin = None
        deadline = None if timeout is None else time.monotonic() + timeout
        while self._out is not None:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise subprocess.TimeoutExpired("figure process", timeout)
            ready, _, _ = select.select([self._out], [], [], left)
            if not ready:
                continue
            chunk = os.read(self._out, 65536)
            if chunk:
                self._read += chunk
            else:
                os.close(self._out)
                self._out = None
        if self.returncode is None:
            self.returncode = os.waitstatus_to_exitcode(os.waitpid(self.pid, 0)[1])
        return bytes(self._read), b""


def _answers(out: bytes) -> list[dict]:
    """The child's answers, one JSON object a job, in order (other lines: a traceback)."""
    found = []
    for line in out.decode("utf-8", "replace").splitlines():
        try:
            value = json.loads(line)
        except ValueError:
            continue
        if isinstance(value, dict):
            found.append(value)
    return found


def _last_line(err: bytes) -> str:
    lines = [s for s in err.decode("utf-8", "replace").splitlines() if s.strip()]
    return lines[-1].strip() if lines else ""


# ---- the child -----------------------------------------------------------------------

def _read_exactly(f, n: int) -> bytes | None:
    data = f.read(n)
    return data if len(data) == n else None


def _draw(which: str, results, head: dict) -> dict:
    """Draw one figure; {} or the error as a dict for the answer."""
    from . import plots

    path = Path(head["out"]) / f"{which}.png"
    try:
        if which == "fig4":
            plots.figure4(results, path, head["title"])
        else:
            plots.figure5(results, path, head["title"], head["saturation"] or None)
    except OSError as e:
        return {"error": str(e), "errno": e.errno, "strerror": e.strerror,
                "filename": e.filename if e.filename is not None else str(path)}
    except Exception as e:  # noqa: BLE001 - the parent is told, whatever it was
        return {"error": f"{which}: {type(e).__name__}: {e}"}
    return {}


def _lean_matplotlib() -> None:
    """Before matplotlib is imported: leave out the property tables of its docstrings.

    As matplotlib defines each of its artist classes (about a hundred), it writes for the
    class's ``set()`` method a signature and a docstring listing every property of the
    class, and fills the same tables into other docstrings (for ``help()`` and editors):
    about a third of its import. A process that only draws has no use for them;
    ``set()`` itself, and everything that draws, are unchanged (the PNGs are byte for
    byte those of an unmodified matplotlib: the tests compare them). Nothing is changed
    where matplotlib has no such steps."""
    from matplotlib import artist

    _docstring = sys.modules.get("matplotlib._docstring")  # imported by artist
    if callable(getattr(artist.Artist, "_update_set_signature_and_docstring", None)):
        artist.Artist._update_set_signature_and_docstring = classmethod(lambda cls: None)
    loader = getattr(_docstring, "_ArtistKwdocLoader", None)
    missing = getattr(loader, "__missing__", None)
    if isinstance(loader, type) and issubclass(loader, dict) and callable(missing):

        def no_table(self, key):  # "%(Line2D:kwdoc)s" in a docstring: left empty
            return "" if key.endswith(":kwdoc") else missing(self, key)

        loader.__missing__ = no_table


def _child() -> int:
    """Draw each job read from stdin, answering one line per job; 0 if every job drew.

    The garbage collector is off while the child imports (matplotlib and numpy make some
    105,000 objects that live as long as the process, and each collection meanwhile
    walks them again: 20-25 ms of a 160 ms import), then on, with those objects frozen
    (:func:`gc.freeze`): no collection walks them, so the process that draws fig5, a fork
    of this one, does not copy the pages they live on either (a collection in a fork
    writes to every object it walks: that cost fig. 4 about 25 ms when it was drawn in a
    fork). Objects made from here on, a run's figures, are collected as usual."""
    import gc

    gc.disable()
    import numpy as np

    _lean_matplotlib()
    from . import plots

    plots.preload()
    gc.freeze()
    gc.enable()
    inp = sys.stdin.buffer
    code = 0
    while True:
        line = inp.readline()
        if not line.endswith(b"\n"):  # closed: no more jobs
            return code
        head = json.loads(line)
        n, names = int(head["rows"]), list(head["columns"])
        body = _read_exactly(inp, 8 * n * len(names))
        if body is None:  # the parent died while sending
            return code
        table = np.frombuffer(body, dtype=np.float64).reshape(len(names), n)
        answer = _draw_both({name: table[j] for j, name in enumerate(names)}, head)
        code = code or ("error" in answer)
        print(json.dumps(answer), flush=True)


def _draw_both(results, head: dict) -> dict:
    """fig4 here and fig5 in a fork of this process where ``os.fork`` exists (else one
    after the other); the job's answer."""
    sys.stdout.flush()
    if hasattr(os, "fork"):
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:  # the second process: fig5
            os.close(r)
            code = 0
            try:
                os.write(w, json.dumps(_draw("fig5", results, head)).encode())
            except BaseException:  # noqa: BLE001 - never return into the parent's code
                code = 1
            os._exit(code)
        os.close(w)
        errors = [_draw("fig4", results, head)]
        with os.fdopen(r, "rb") as f:
            text = f.read()
        _, status = os.waitpid(pid, 0)
        try:
            errors.append(json.loads(text) if text else
                          {"error": f"fig5: the drawing process ended ({status})"})
        except ValueError:
            errors.append({"error": f"fig5: {text[:200]!r}"})
    else:
        errors = [_draw("fig4", results, head), _draw("fig5", results, head)]
    failed = [e for e in errors if e]
    if failed:
        return failed[0]
    return {"paths": [str(Path(head["out"]) / f"{w}.png") for w in ("fig4", "fig5")]}


if __name__ == "__main__":
    code = _child()
    sys.stdout.flush()
    os._exit(code)  # the answer is out: no teardown of matplotlib for the parent to wait on
