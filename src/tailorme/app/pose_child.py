"""A scan's pose step in a child process, while this process loads the model.

A cold ``tailorme fit`` of a scan that takes the pose step (:mod:`tailorme.register.unpose`)
first imports PyTorch and loads the model (about 2.5 s, nearly all on one core), fits the scan
as it stands (0.5 s: its error decides whether the pose step is due) and only then runs the
pose step (0.8-1 s). :class:`PoseStepChild` forks before PyTorch is imported and runs the
pose step in the child, with one torch and one BLAS thread, on the core this process leaves
idle. While the child computes, this process's torch keeps one thread less
(:meth:`PoseStepChild.share_cores`: two thread pools on the same cores starve each other),
and gets it back from :meth:`~PoseStepChild.result` or :meth:`~PoseStepChild.cancel`.

The child only saves time: it writes its :class:`~tailorme.register.unpose.Unposed` as a
``.npz`` (plain arrays and a JSON report, never a pickle) into a private temporary folder and
exits; where it failed, was killed or did not end within :data:`TIMEOUT_S`, ``result`` runs
the pose step in this process, as without the child. It writes nothing to the terminal and
dies with this process (``PR_SET_PDEATHSIG`` on Linux; :meth:`~PoseStepChild.cancel`
everywhere).
"""

from __future__ import annotations

import ctypes
import os
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

#: Seconds :meth:`PoseStepChild.result` waits for the child before running the step here.
TIMEOUT_S = 120.0
#: Seconds between two looks at the child while waiting for it.
POLL_S = 0.002
_PR_SET_PDEATHSIG = 1


class PoseStepChild:
    """The pose step of ``skin`` (23752, 3) m (template topology) for the posable body of
    ``sex``, computing in a forked child (:meth:`start`); ``result()`` -> its
    :class:`~tailorme.register.unpose.Unposed`, ``cancel()`` where it is not due (idempotent;
    call it in a ``finally``)."""

    def __init__(self, skin: np.ndarray, template, sex: str):
        self._skin = np.asarray(skin, dtype=np.float64)
        self._template, self._sex = template, sex
        self._dir = Path(tempfile.mkdtemp(prefix="tailorme-pose-"))
        self._threads = None  # this process's torch threads while the child runs
        self._unposed = None
        sys.stdout.flush()
        sys.stderr.flush()
        parent = os.getpid()
        try:
            self._pid = os.fork()
        except OSError:
            shutil.rmtree(self._dir, ignore_errors=True)
            raise
        if self._pid == 0:
            self._run_child(parent)

    @classmethod
    def start(cls, skin: np.ndarray, template, sex: str) -> "PoseStepChild | None":
        """The pose step started in a child, or None where that is not safe (no ``os.fork``,
        or PyTorch already imported: its OpenMP threads do not survive a fork) or not wanted
        (``TAILORME_POSE_CHILD=0``: the step runs in this process when it is due)."""
        if (not hasattr(os, "fork") or "torch" in sys.modules
                or os.environ.get("TAILORME_POSE_CHILD", "1").strip() == "0"):
            return None
        try:
            return cls(skin, template, sex)
        except OSError:  # no process to be had (limits, memory): the step runs here
            return None

    # the child ----------------------------------------------------------------------------
    def _run_child(self, parent: int) -> None:
        code = 1
        try:
            _die_with(parent)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is this process's to act on
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, 1)
            os.dup2(null, 2)
            os.environ["OMP_NUM_THREADS"] = "1"  # read when PyTorch's OpenMP loads, below
            from threadpoolctl import threadpool_limits

            threadpool_limits(limits=1, user_api="blas")
            import torch

            torch.set_num_threads(1)
            from ..register.unpose import unpose_skin

            u = unpose_skin(self._skin, self._template, self._sex)
            np.savez(self._dir / "unposed.tmp.npz", **u.to_arrays())
            os.replace(self._dir / "unposed.tmp.npz", self._dir / "unposed.npz")
            code = 0
        finally:
            os._exit(code)

    # this process -------------------------------------------------------------------------
    def share_cores(self) -> None:
        """Leave the child a core: this process's torch runs one thread less until
        :meth:`result` or :meth:`cancel` (call once PyTorch is imported)."""
        import torch

        n = torch.get_num_threads()
        if self._threads is None and self._pid and n > 1:
            self._threads = n
            torch.set_num_threads(n - 1)

    def _give_back(self) -> None:
        if self._threads is not None:
            import torch

            torch.set_num_threads(self._threads)
            self._threads = None

    def _wait(self) -> bool:
        """Wait (at most :data:`TIMEOUT_S`) for the child; whether it ended well."""
        deadline = time.monotonic() + TIMEOUT_S
        while True:
            pid, status = os.waitpid(self._pid, os.WNOHANG)
            if pid:
                self._pid = 0
                return os.waitstatus_to_exitcode(status) == 0
            if time.monotonic() > deadline:
                self._kill()
                return False
            time.sleep(POLL_S)

    def _kill(self) -> None:
        if self._pid:
            try:
                os.kill(self._pid, signal.SIGKILL)
                os.waitpid(self._pid, 0)
            except (ProcessLookupError, ChildProcessError):
                pass
            self._pid = 0

    def result(self):
        """The :class:`~tailorme.register.unpose.Unposed` of the scan: the child's, else
        computed here (the child failed or timed out)."""
        if self._unposed is None:
            from ..register.unpose import Unposed, unpose_skin

            u = None
            if self._pid and self._wait():
                try:
                    with np.load(self._dir / "unposed.npz", allow_pickle=False) as z:
                        u = Unposed.from_arrays(z)
                except (OSError, ValueError, KeyError):
                    u = None
            self.cancel()
            if u is None:
                u = unpose_skin(self._skin, self._template, self._sex)
            else:
                u.report["in_child_process"] = True
            self._unposed = u
        return self._unposed

    def cancel(self) -> None:
        """Stop the child (if it still runs), remove its folder, give the threads back."""
        self._kill()
        self._give_back()
        shutil.rmtree(self._dir, ignore_errors=True)


def _die_with(parent: int) -> None:
    """This (child) process gets SIGKILL when its parent ends (Linux), and ends now if the
    parent already has."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:
        os._exit(1)
