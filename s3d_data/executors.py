"""Executors: run :func:`s3d_data.pipeline.process_model` over many models.

Each worker is its own process with its own GL context (PyOpenGL binds one
platform per process).  Results come back in the order the models were
given, so what is written never depends on the number of workers.  A model
that runs past the spec's time limit, or kills its worker (a crash in GL or
a mesh library), is rejected with that reason and the worker is replaced.

- :class:`LocalExecutor`: processes on this machine (``--workers N``).
- :class:`RayExecutor`: Ray actors on a local or remote Ray cluster
  (``--executor ray [--address ...]``; ``pip install 's3d[cluster]'``).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from collections import deque
from multiprocessing.connection import wait

from .pipeline import ModelResult, process_model, split_of
from .render import (Renderer, RenderError, backend_candidates, no_backend_error,
                     offscreen_process, resolve_backend)
from .specs import spec_from_dict

# Models handed out ahead of the oldest unfinished one, per worker: bounds the
# results held back for ordering.
_AHEAD = 4
# Each worker process is one compute thread of the run: BLAS and OpenMP
# pools of their own would only contend with the other workers.  Forked
# workers keep the pools of the libraries their parent loaded (measured in
# docs/BENCHMARKS.md: no difference on the render path).
_THREAD_LIMITS = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _timeout_result(ref, spec, reason):
    return ModelResult(ref.model_id, split_of(ref.model_id, spec.splits), error=reason,
                       file=ref.path)


def _worker_main(conn, spec_dict, backend):
    """Worker process: start GL, then process refs until told to stop."""
    # Ctrl-C reaches the whole process group: the parent stops the run and
    # then these workers, which would otherwise each print a traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    offscreen_process()
    try:
        spec = spec_from_dict(spec_dict)
        renderer = Renderer(spec.image.size, spec.image.supersample, backend)
    except Exception as e:  # reported to the parent, which stops the run
        conn.send(("init-error", f"{type(e).__name__}: {e}"))
        return
    conn.send(("ready", renderer.gl_renderer))
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            break
        if msg is None:
            break
        index, ref = msg
        try:
            conn.send(("result", index, process_model(ref, spec, renderer)))
        except RenderError as e:
            conn.send(("init-error", str(e)))
            break
    renderer.close()


@contextlib.contextmanager
def _thread_limits():
    """Children started inside inherit one-thread BLAS/OpenMP defaults
    (variables the user set are kept)."""
    saved = {k: os.environ.get(k) for k in _THREAD_LIMITS}
    for k, v in _THREAD_LIMITS.items():
        os.environ.setdefault(k, v)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _context():
    """How workers start.  Forked from this process where that is safe (it
    has bound no GL platform and runs no other thread): they start with the
    pipeline imported, at no cost.  Else from a fork server that has imported
    the pipeline's modules once (about a second), GL not among them, so each
    worker still binds its own platform."""
    if "OpenGL" not in sys.modules and threading.active_count() == 1:
        return mp.get_context("fork")
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["s3d_data.pipeline"])
    return ctx


class _Worker:
    def __init__(self, ctx, spec_dict, backend):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, spec_dict, backend), daemon=True)
        with _thread_limits():
            self.proc.start()
        child.close()
        self.task = None      # (index, ref) in progress
        self.started = 0.0
        self.ready = False

    def kill(self):
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(5)
        self.conn.close()


class LocalExecutor:
    """``workers`` processes on this machine, each with one GL context.

    backend ``auto`` is resolved by the workers themselves: they start on
    the first of :func:`s3d_data.render.backend_candidates` and, if none of
    them gets a context, all start again on the next; no probe process.
    ``backend`` holds the name in use once a worker is ready."""

    def __init__(self, spec, backend: str, workers: int = 1):
        self.spec, self.n = spec, max(1, int(workers))
        self.candidates = backend_candidates(backend)
        self.backend = self.candidates[0] if len(self.candidates) == 1 else None
        self.gl_renderer = None
        self._stopping = []   # workers told to stop, not yet waited for (close)

    def _start(self, spec_dict, count):
        """Workers on the first candidate backend that starts; raises
        RenderError when none does."""
        failed = []  # (backend, why)
        for name in self.candidates:
            ctx = _context()
            workers = [_Worker(ctx, spec_dict, name) for _ in range(count)]
            why = self._wait_ready(workers)
            if why is None:
                self.backend = name
                return workers
            for w in workers:
                w.kill()
            failed.append((name, why))
        if len(failed) == 1:
            raise RenderError(f"a render worker could not start: {failed[0][1]}")
        raise no_backend_error([f"{name}: {why}" for name, why in failed])

    def _wait_ready(self, workers, timeout: float = 120.0):
        """None once one worker has its GL context, else why none could."""
        end = time.monotonic() + timeout
        while True:
            if time.monotonic() > end:
                return f"no worker had a GL context within {timeout:.0f} s"
            for w in workers:
                try:
                    if not w.conn.poll(0.05):
                        if w.proc.is_alive():
                            continue
                        if not w.conn.poll():
                            return f"the worker died while starting GL (exit code {w.proc.exitcode})"
                    msg = w.conn.recv()
                except (EOFError, OSError):
                    return f"the worker died while starting GL (exit code {w.proc.exitcode})"
                if msg[0] == "ready":
                    w.ready = True
                    self.gl_renderer = msg[1]
                    return None
                return msg[1]

    def map(self, refs):
        """Yield a ModelResult per ref, in the order of ``refs``."""
        refs = list(refs)
        if not refs:
            return
        spec_dict = self.spec.to_dict()
        limit = self.spec.source.time_limit_s
        workers = self._start(spec_dict, min(self.n, len(refs)))
        todo = deque(enumerate(refs))
        done, next_out = {}, 0
        stopped = False
        try:
            while next_out < len(refs):
                for w in workers:
                    if w.ready and w.task is None and todo and todo[0][0] < next_out + _AHEAD * len(workers):
                        w.task = todo.popleft()
                        w.started = time.monotonic()
                        w.conn.send(w.task)
                ready = wait([w.conn for w in workers], timeout=1.0)
                for w in list(workers):
                    if w.conn in ready:
                        try:
                            msg = w.conn.recv()
                        except (EOFError, OSError):
                            msg = ("died",)
                        if msg[0] == "ready":
                            w.ready = True
                        elif msg[0] == "result":
                            done[msg[1]] = msg[2]
                            w.task = None
                        elif msg[0] == "init-error":
                            raise RenderError(f"a render worker could not start: {msg[1]}")
                        else:
                            workers[workers.index(w)] = self._replace(
                                spec_dict, w, done, "worker process died "
                                f"(exit code {w.proc.exitcode}) while processing this model")
                    elif w.task is not None and time.monotonic() - w.started > limit:
                        workers[workers.index(w)] = self._replace(
                            spec_dict, w, done, f"took longer than the time limit of {limit:g} s")
                if not todo and not stopped and all(w.task is None for w in workers):
                    # every result is in: the workers close their GL while the
                    # last ones are written
                    self._stop(workers)
                    stopped = True
                while next_out in done:
                    yield done.pop(next_out)
                    next_out += 1
        finally:
            if not stopped:
                self._stop(workers)

    def _stop(self, workers):
        for w in workers:
            try:
                w.conn.send(None)
            except (OSError, ValueError):
                pass
        self._stopping += workers

    def close(self):
        """Wait for the workers :meth:`map` told to stop (2 s each, then
        killed): called once the run's files are written, so that their
        exit runs beside the writing."""
        for w in self._stopping:
            w.proc.join(2)
            w.kill()
        self._stopping = []

    def _replace(self, spec_dict, w, done, reason):
        if w.task is not None:
            index, ref = w.task
            done[index] = _timeout_result(ref, self.spec, reason)
        elif not w.ready:
            w.kill()
            raise RenderError(f"a render worker died while starting GL (exit code {w.proc.exitcode})")
        w.kill()
        return _Worker(_context(), spec_dict, self.backend)


class RayExecutor:
    """Ray actors (one GL context each) on the cluster at ``address``
    (None: start or join a local Ray instance)."""

    def __init__(self, spec, backend: str, workers: int = 1, address: str | None = None):
        try:
            import ray  # optional (pip install 's3d[cluster]'): only --executor ray needs it
        except ImportError:
            raise RenderError("the Ray executor needs Ray: pip install 's3d[cluster]' "
                              "(or pip install ray)") from None
        self.ray = ray
        # Probed here, as the actors cannot fall back one by one.
        self.spec, self.n, self.address = spec, max(1, int(workers)), address
        self.backend = resolve_backend(backend)
        self.gl_renderer = None

    def _actor_class(self):
        ray = self.ray

        @ray.remote(num_cpus=1)
        class RenderActor:
            def __init__(self, spec_dict, backend):
                # In the actor's own process: its GL platform before anything binds one.
                os.environ["PYOPENGL_PLATFORM"] = backend
                offscreen_process()
                self.spec = spec_from_dict(spec_dict)
                self.renderer = Renderer(self.spec.image.size, self.spec.image.supersample, backend)

            def gl(self):
                return self.renderer.gl_renderer

            def process(self, ref):
                return process_model(ref, self.spec, self.renderer)

        return RenderActor

    def map(self, refs):
        ray = self.ray
        refs = list(refs)
        if not refs:
            return
        if not ray.is_initialized():
            ray.init(address=self.address, include_dashboard=False, log_to_driver=False,
                     configure_logging=False)
        Actor = self._actor_class()
        spec_dict = self.spec.to_dict()
        limit = self.spec.source.time_limit_s
        actors = [Actor.remote(spec_dict, self.backend) for _ in range(min(self.n, len(refs)))]
        try:
            self.gl_renderer = ray.get(actors[0].gl.remote())
        except Exception as e:
            raise RenderError(f"a Ray render actor could not start: {e}") from None
        todo = deque(enumerate(refs))
        running = {}  # object ref -> (actor slot, index, ref, start)
        idle = list(range(len(actors)))
        done, next_out = {}, 0
        try:
            while next_out < len(refs):
                while idle and todo and todo[0][0] < next_out + _AHEAD * len(actors):
                    slot = idle.pop()
                    index, ref = todo.popleft()
                    running[actors[slot].process.remote(ref)] = (slot, index, ref, time.monotonic())
                finished, _ = ray.wait(list(running), num_returns=1, timeout=1.0)
                for obj in finished:
                    slot, index, ref, _ = running.pop(obj)
                    try:
                        done[index] = ray.get(obj)
                    except ray.exceptions.RayActorError as e:
                        done[index] = _timeout_result(ref, self.spec, f"Ray actor died: {e}")
                        actors[slot] = Actor.remote(spec_dict, self.backend)
                    idle.append(slot)
                now = time.monotonic()
                for obj, (slot, index, ref, start) in list(running.items()):
                    if now - start > limit:
                        running.pop(obj)
                        ray.kill(actors[slot])
                        actors[slot] = Actor.remote(spec_dict, self.backend)
                        done[index] = _timeout_result(
                            ref, self.spec, f"took longer than the time limit of {limit:g} s")
                        idle.append(slot)
                while next_out in done:
                    yield done.pop(next_out)
                    next_out += 1
        finally:
            for a in actors:
                ray.kill(a)

    def close(self):
        """Nothing to wait for: :meth:`map` has killed its actors (Ray
        reaps them), and the cluster stays up for the next run."""


def make_executor(kind: str, spec, backend: str, workers: int = 1, address: str | None = None):
    """``local`` or ``ray`` executor for ``spec``."""
    if kind == "local":
        if address:
            raise ValueError("--address is for --executor ray")
        return LocalExecutor(spec, backend, workers)
    if kind == "ray":
        return RayExecutor(spec, backend, workers, address)
    raise ValueError(f"unknown executor {kind!r}; choose local or ray")
