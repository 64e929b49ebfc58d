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
import threading
import time
import traceback
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from multiprocessing.connection import wait

from .pipeline import ModelResult, finish_model, process_model, render_model, split_of
from .render import Renderer, RenderError
from .specs import spec_from_dict

# Models handed out ahead of the oldest unfinished one, per worker: bounds the
# results held back for ordering.
_AHEAD = 4
# Each worker process is one compute thread of the run: BLAS and OpenMP
# pools of their own would only contend with the other workers.
_THREAD_LIMITS = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _timeout_result(ref, spec, reason):
    return ModelResult(ref.model_id, split_of(ref.model_id, spec.splits), error=reason,
                       file=ref.path)


def _worker_main(conn, spec_dict, backend, overlap):
    """Worker process: start GL, then process refs until told to stop.

    With ``overlap`` the numpy half of a model (finish_model) runs in a
    second thread while this one, which owns the GL context, renders the
    next model; the parent keeps up to two models in flight here.
    """
    try:
        spec = spec_from_dict(spec_dict)
        renderer = Renderer(spec.image.size, spec.image.supersample, backend)
    except Exception as e:  # reported to the parent, which stops the run
        conn.send(("init-error", f"{type(e).__name__}: {e}"))
        return
    lock = threading.Lock()

    def send(msg):
        with lock:
            conn.send(msg)

    def finish(index, rendered):
        try:
            send(("result", index, finish_model(rendered)))
        except BaseException:
            # As an uncaught error in the main thread would: the worker dies
            # and the parent rejects the model.
            traceback.print_exc()
            os._exit(1)

    helper = None
    if overlap:
        helper = ThreadPoolExecutor(1, thread_name_prefix="finish")
    send(("ready", renderer.gl_renderer))
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            break
        if msg is None:
            break
        index, ref = msg
        send(("start", index))  # the time limit counts from here
        try:
            rendered = render_model(ref, spec, renderer)
        except RenderError as e:
            send(("init-error", str(e)))
            break
        if helper is None:
            finish(index, rendered)
        else:
            helper.submit(finish, index, rendered)
    if helper is not None:
        helper.shutdown(wait=True)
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


class _Worker:
    def __init__(self, ctx, spec_dict, backend, overlap):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, spec_dict, backend, overlap),
                                daemon=True)
        with _thread_limits():
            self.proc.start()
        child.close()
        self.tasks = {}       # index -> (ref, start time) in flight
        self.solo = False     # running a model alone, to tell which one kills workers
        self.ready = False

    def kill(self):
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(5)
        self.conn.close()


class LocalExecutor:
    """``workers`` processes on this machine, each with one GL context.

    overlap: run each worker's numpy half of a model beside the GL half of
    the next (two models in flight per worker).
    """

    def __init__(self, spec, backend: str, workers: int = 1, overlap: bool = True):
        self.spec, self.backend, self.n = spec, backend, max(1, int(workers))
        self.overlap = bool(overlap)
        self.gl_renderer = None

    def map(self, refs):
        """Yield a ModelResult per ref, in the order of ``refs``."""
        refs = list(refs)
        if not refs:
            return
        spec_dict = self.spec.to_dict()
        ctx = mp.get_context("spawn")
        limit = self.spec.source.time_limit_s
        depth = 2 if self.overlap else 1
        workers = [_Worker(ctx, spec_dict, self.backend, self.overlap)
                   for _ in range(min(self.n, len(refs)))]
        todo = deque(enumerate(refs))
        solo = deque()  # models in flight when a worker died: retried one at a time
        done, next_out = {}, 0
        try:
            while next_out < len(refs):
                for w in workers:
                    if not w.ready or w.solo:
                        continue
                    if solo:
                        # Suspects first, each on a worker of its own.
                        if not w.tasks:
                            self._give(w, solo.popleft(), alone=True)
                        continue
                    while (len(w.tasks) < depth and todo
                           and todo[0][0] < next_out + _AHEAD * len(workers)):
                        self._give(w, todo.popleft())
                ready = wait([w.conn for w in workers], timeout=1.0)
                now = time.monotonic()
                for k, w in enumerate(workers):
                    if w.conn in ready:
                        try:
                            msg = w.conn.recv()
                        except (EOFError, OSError):
                            msg = ("died",)
                        if msg[0] == "ready":
                            w.ready = True
                            self.gl_renderer = msg[1]
                        elif msg[0] == "start":
                            w.tasks[msg[1]] = (w.tasks[msg[1]][0], time.monotonic())
                        elif msg[0] == "result":
                            done[msg[1]] = msg[2]
                            w.tasks.pop(msg[1], None)
                            w.solo = False
                        elif msg[0] == "init-error":
                            raise RenderError(f"a render worker could not start: {msg[1]}")
                        else:
                            workers[k] = self._replace(ctx, spec_dict, w, done, todo, solo, None)
                        continue
                    late = [i for i, (_, start) in w.tasks.items()
                            if start is not None and now - start > limit]
                    if late:
                        workers[k] = self._replace(ctx, spec_dict, w, done, todo, solo, late[0])
                while next_out in done:
                    yield done.pop(next_out)
                    next_out += 1
        finally:
            for w in workers:
                try:
                    w.conn.send(None)
                except (OSError, ValueError):
                    pass
            for w in workers:
                w.proc.join(2)
                w.kill()

    @staticmethod
    def _give(w, task, alone=False):
        index, ref = task
        w.tasks[index] = (ref, None)  # started when the worker says so
        w.solo = alone
        w.conn.send(task)

    def _replace(self, ctx, spec_dict, w, done, todo, solo, late):
        """A new worker for ``w``, which died or ran past the time limit with
        model ``late``; what it had in flight is rejected or given out again."""
        w.kill()
        if not w.ready:
            raise RenderError(f"a render worker died while starting GL (exit code {w.proc.exitcode})")
        rejected, again, alone = sort_out_lost(
            {i: start is not None for i, (_, start) in w.tasks.items()}, late,
            self.spec.source.time_limit_s, w.proc.exitcode)
        for index, reason in rejected.items():
            done[index] = _timeout_result(w.tasks[index][0], self.spec, reason)
        todo.extendleft(reversed([(i, w.tasks[i][0]) for i in again]))
        solo.extend((i, w.tasks[i][0]) for i in alone)
        return _Worker(ctx, spec_dict, self.backend, self.overlap)


def sort_out_lost(started, late, limit, exitcode):
    """The models a lost worker had in flight: which are rejected, which go
    back in line, which run again each on a worker of its own.

    started: {index: whether the worker had begun it}; late: the index that
    ran past the time limit of ``limit`` seconds, or None if the worker died
    (with ``exitcode``).  Returns ({index: reason} rejected, [indices] to
    give out again first, [indices] to retry alone).  A model that ran late
    is rejected and the others did nothing wrong; of the models a dead
    worker had begun, one alone is the cause, and of two or more it is not
    known which, so each runs again alone.
    """
    if late is not None:
        reason = f"took longer than the time limit of {limit:g} s"
        return {late: reason}, sorted(i for i in started if i != late), []
    begun = sorted(i for i, yes in started.items() if yes)
    waiting = sorted(i for i, yes in started.items() if not yes)
    if len(begun) == 1:
        reason = f"worker process died (exit code {exitcode}) while processing this model"
        return {begun[0]: reason}, waiting, []
    return {}, waiting, begun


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
        self.spec, self.backend, self.n, self.address = spec, backend, max(1, int(workers)), address
        self.gl_renderer = None

    def _actor_class(self):
        ray = self.ray

        @ray.remote(num_cpus=1)
        class RenderActor:
            def __init__(self, spec_dict, backend):
                # In the actor's own process: its GL platform before anything binds one.
                os.environ["PYOPENGL_PLATFORM"] = backend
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


def make_executor(kind: str, spec, backend: str, workers: int = 1, address: str | None = None,
                  overlap: bool = True):
    """``local`` or ``ray`` executor for ``spec`` (overlap: see LocalExecutor)."""
    if kind == "local":
        if address:
            raise ValueError("--address is for --executor ray")
        return LocalExecutor(spec, backend, workers, overlap)
    if kind == "ray":
        return RayExecutor(spec, backend, workers, address)
    raise ValueError(f"unknown executor {kind!r}; choose local or ray")
