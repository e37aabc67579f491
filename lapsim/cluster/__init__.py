"""Ray as the cluster engine of the commands that run many independent jobs (``--cluster``).

``--cluster ray`` starts a local Ray for the command (``ray.init(address="local")``) and stops it at the end;
``--cluster ray://HOST:PORT`` connects to a running cluster through its Ray Client server (the head's port
10001 by default: ``ray start --head`` on one machine, ``ray start --address HEAD:6379`` on the others).
Every node needs the same lapsim installed (``pip install 'lapsim[ray]'``).

:meth:`RayEngine.imap` is the only scheduling there is, and Ray does it: each job is one Ray task
(``num_cpus=1``), at most ``window`` in flight, and the results come back *in job order*, as
``multiprocessing.Pool.imap`` gives them, so a caller that writes them in that order writes the same bytes
as a serial run. A task whose worker process dies is run again by Ray (``max_retries``); an exception
raised by the job itself is not retried and reaches the caller as it was raised. Jobs and results travel
as Ray serialises them (in memory, never into files): the job functions and their arguments are
lapsim's own objects.

How a command hands the engine to the layers below (the recorder, :func:`lapsim.replay.replay_many`)
without threading it through every signature: ``with open_cluster(...) as eng, use_engine(eng): ...``;
inside the block :func:`engine_in_use` returns it (a context variable: per thread, undone on exit), and
those layers send their jobs to it instead of to local processes.
"""

from __future__ import annotations

import collections
import contextlib
import contextvars
import os
import re
import socket
import time
import warnings
from typing import Any, Callable, Iterable, Iterator

from lapsim.errors import LapsimError

__all__ = ["CONNECT_TIMEOUT_S", "INSTALL_HINT", "MAX_RETRIES", "RayEngine", "check_cluster", "engine_in_use",
           "map_jobs", "open_cluster", "task_place", "use_engine"]

INSTALL_HINT = "pip install 'lapsim[ray]'"
CONNECT_TIMEOUT_S = 5.0  # the TCP check of a ray:// address, and Ray Client's first connection timeout
MAX_RETRIES = 3  # runs of a task whose worker died, after the first
_ADDRESS = re.compile(r"ray://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(\d{1,5})")


def check_cluster(value: str | None, flag: str = "--cluster") -> str | None:
    """``value`` checked: None, ``"ray"`` or ``"ray://HOST:PORT"`` (the port in 1..65535)."""
    if value is None:
        return None
    if not isinstance(value, str):
        raise LapsimError(f"{flag} {value!r}: use 'ray' or 'ray://HOST:PORT'")
    if value == "ray":
        return value
    m = _ADDRESS.fullmatch(value)
    if not m or not 1 <= int(m.group(2)) <= 65535:
        raise LapsimError(f"{flag} {value!r}: use 'ray' (a local Ray for this command) or 'ray://HOST:PORT' "
                          "(a running cluster's Ray Client address, port 10001 by default)")
    return value


def _import_ray(flag: str):
    # Ray Client tries 3 times, each attempt waiting up to these (its defaults: 5 s, growing to 30 s)
    os.environ.setdefault("RAY_CLIENT_INITIAL_CONNECTION_TIMEOUT_S", str(int(CONNECT_TIMEOUT_S)))
    os.environ.setdefault("RAY_CLIENT_MAX_CONNECTION_TIMEOUT_S", str(int(CONNECT_TIMEOUT_S)))
    try:
        import ray
    except ImportError:
        raise LapsimError(f"{flag} ray needs Ray, which is not installed: {INSTALL_HINT}") from None
    try:  # Ray imported earlier in this process read the variables already
        from ray.util.client import worker as client_worker

        client_worker.INITIAL_TIMEOUT_SEC = min(client_worker.INITIAL_TIMEOUT_SEC, int(CONNECT_TIMEOUT_S))
        client_worker.MAX_TIMEOUT_SEC = min(client_worker.MAX_TIMEOUT_SEC, int(CONNECT_TIMEOUT_S))
    except (ImportError, AttributeError):
        pass
    return ray


def _reachable(host: str, port: int, value: str) -> None:
    host = host.strip("[]")
    try:
        with socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S):
            pass
    except socket.timeout:
        raise LapsimError(f"--cluster {value}: no answer from {host}:{port} within {CONNECT_TIMEOUT_S:g} s; is "
                          "the Ray head running there (ray start --head) and its client port open?") from None
    except OSError as exc:
        raise LapsimError(f"--cluster {value}: cannot reach {host}:{port} ({exc.strerror or exc}); is the Ray head "
                          "running there (ray start --head)?") from None


_ENGINE: contextvars.ContextVar = contextvars.ContextVar("lapsim_cluster_engine", default=None)


def engine_in_use() -> "RayEngine | None":
    """The engine of the enclosing :func:`use_engine` block, None outside one."""
    return _ENGINE.get()


@contextlib.contextmanager
def use_engine(engine: "RayEngine"):
    """Within the block, the recorder and replay send their jobs to ``engine``."""
    token = _ENGINE.set(engine)
    try:
        yield engine
    finally:
        _ENGINE.reset(token)


def map_jobs(fn: Callable, jobs: Iterable[Any]) -> Iterator[Any]:
    """``fn(job)`` for every job, results in job order: lazily in this process, or as Ray tasks when called
    inside a :func:`use_engine` block (a command run with ``--cluster``). ``fn`` must be a module-level
    function; the results are the same either way."""
    engine = engine_in_use()
    return iter(engine.imap(fn, jobs)) if engine is not None else map(fn, jobs)


def task_place(hold_s: float = 0.0) -> dict:
    """Where a Ray task runs: its node id and worker process id, after holding its CPU ``hold_s`` seconds
    (at most 60); a job function for checks and for measuring the engine's own cost per task."""
    import ray

    time.sleep(min(max(float(hold_s), 0.0), 60.0))
    return {"node": ray.get_runtime_context().get_node_id(), "pid": os.getpid(), "hold_s": hold_s}


def _call(fn: Callable, job: Any) -> Any:
    return fn(job)


CONNECT_ATTEMPTS = 3  # tries of a ray:// connection whose server-side start failed


class RayEngine:
    """A connection to Ray for one command: ``with open_cluster("ray", workers=2) as eng: eng.imap(...)``."""

    def __init__(self, value: str, workers: int | None = None, flag: str = "--cluster"):
        self.value = check_cluster(value, flag)
        if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
            raise LapsimError(f"--workers {workers!r}: must be a positive integer")
        self.workers = workers
        self.flag = flag
        self.ray = None
        self._remote = None
        self.started_s = 0.0

    def __enter__(self) -> "RayEngine":
        t0 = time.perf_counter()
        ray = _import_ray(self.flag)
        kw = {"include_dashboard": False, "log_to_driver": False, "logging_level": "ERROR",
              "configure_logging": True}
        if self.value == "ray":
            from lapsim.limits import cpu_count

            try:
                ray.init(address="local", num_cpus=self.workers or cpu_count(), **kw)
            except Exception as exc:  # noqa: BLE001 - Ray raises many kinds; one line for the user
                raise LapsimError(f"{self.flag} ray: could not start a local Ray ({_first_line(exc)})") from None
        else:
            m = _ADDRESS.fullmatch(self.value)
            _reachable(m.group(1), int(m.group(2)), self.value)
            try:
                for attempt in range(CONNECT_ATTEMPTS):
                    try:
                        with warnings.catch_warnings():  # Ray warns on stderr too; the error below says it in one line
                            warnings.simplefilter("ignore")
                            ray.init(address=self.value, logging_level="ERROR", log_to_driver=False)
                        break
                    except Exception as exc:  # noqa: BLE001 - checked by its message below
                        # the head's client proxy starts a server process per client; on a busy head that start
                        # can fail ("Initialization failure from server") and a second try finds it ready
                        if "Initialization failure" not in str(exc) or attempt + 1 == CONNECT_ATTEMPTS:
                            raise
                        try:
                            ray.shutdown()
                        except Exception:  # noqa: BLE001 - nothing was connected
                            pass
                        time.sleep(2.0)
            except Exception as exc:  # noqa: BLE001
                hint = "" if os.environ.get("RAY_AUTH_MODE") == "token" else (
                    "; if the cluster uses token authentication (ray start's default), set RAY_AUTH_MODE=token "
                    "with its token in ~/.ray/auth_token or RAY_AUTH_TOKEN")
                raise LapsimError(f"{self.flag} {self.value}: could not connect to the Ray cluster "
                                  f"({_first_line(exc)}){hint}") from None
        self.ray = ray
        self._remote = ray.remote(num_cpus=1, max_retries=MAX_RETRIES, retry_exceptions=False)(_call)
        self.started_s = time.perf_counter() - t0
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.ray is not None:
            try:
                self.ray.shutdown()
            finally:
                self.ray = None

    def capacity(self) -> int:
        """CPUs of the cluster (each task takes one)."""
        return max(1, int(self.ray.cluster_resources().get("CPU", 1)))

    def window(self) -> int:
        """Tasks in flight at once: ``workers`` if given, else every CPU of the cluster."""
        return int(self.workers) if self.workers else self.capacity()

    def imap(self, fn: Callable, jobs: Iterable[Any], window: int | None = None) -> Iterator[Any]:
        """``fn(job)`` for every job as a Ray task, results yielded in job order; at most ``window``
        (default :meth:`window`) tasks in flight. ``fn`` must be importable where the tasks run (a
        module-level function); an exception it raises is raised here, unchanged."""
        if self.ray is None:
            raise LapsimError("RayEngine.imap: the engine is not open (use it in a with block)")
        ray = self.ray
        width = max(1, int(window or self.window()))
        fn_ref = ray.put(fn)
        pending: collections.deque = collections.deque()
        it = iter(jobs)
        done = False
        try:
            while True:
                while not done and len(pending) < width:
                    try:
                        job = next(it)
                    except StopIteration:
                        done = True
                        break
                    pending.append(self._remote.remote(fn_ref, job))
                if not pending:
                    return
                ref = pending.popleft()
                yield self._get(ref)
        finally:
            for ref in pending:  # a caller that stops early (enough successes, an error): nothing left running
                try:
                    ray.cancel(ref, force=True)
                except Exception:  # noqa: BLE001 - already finished or the connection is gone
                    pass

    def _get(self, ref):
        ray = self.ray
        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as exc:
            cause = getattr(exc, "cause", None)
            if isinstance(cause, BaseException):
                raise cause from None
            raise LapsimError(f"{self.flag} {self.value}: a task failed ({_first_line(exc)})") from None
        except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError) as exc:
            raise LapsimError(f"{self.flag} {self.value}: a task's worker died {MAX_RETRIES + 1} times "
                              f"({_first_line(exc)})") from None
        except ray.exceptions.RayError as exc:
            raise LapsimError(f"{self.flag} {self.value}: {_first_line(exc)}") from None


def open_cluster(value: str, workers: int | None = None, flag: str = "--cluster") -> RayEngine:
    """A :class:`RayEngine` (enter it with ``with``)."""
    return RayEngine(value, workers, flag)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return (text[0] if text else type(exc).__name__)[:300]
