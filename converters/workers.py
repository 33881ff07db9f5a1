"""The conversion's worker processes: the pool the converting process starts (`start_pool`, `stop_pool`)
and what each worker runs (`worker_init`, `ready`, `convert_one`).

Start-up is kept small (issue 36). A worker's main module is `converters.worker_main`, an empty module,
instead of the parent's (which would be `hope-convert`: the CLI, typer and every source). On Linux the
workers are forked from multiprocessing's fork server, which imports what every worker needs once (the
converter's module and, for a MANO source, `hope_data.mano` with torch: seconds per process) and holds
no threads or open stores; elsewhere they are spawned and each imports those itself. What else a source
needs for a unit (its image and mesh readers) loads with the worker's first unit.

Every unit goes to the pool at once, the first one included, although the first unit to convert sets the
store's image chunk size: the workers settle it among themselves (`ImageChunkChoice`), so that no core
waits while one unit converts alone.
"""
from __future__ import annotations

import contextlib
import multiprocessing
import os
import pickle
import sys
import traceback
from concurrent.futures import Future, ProcessPoolExecutor
from functools import partial
from pathlib import Path

from hope_data.errors import HopeError
from hope_data.store import PreparedUnit, StoreWriteError, image_chunk_for, prepare_unit


class ConversionStopped(HopeError):
    """A termination signal (SIGTERM, SIGHUP: a batch scheduler's requeue) stopped the conversion at a
    unit boundary; every unit finished before it is durable and `--resume` continues after it."""


class ImageChunkChoice:
    """The store's image_bytes chunk size, settled among a pool's workers as one process settles it: the
    first unit in order that converts chooses it from its own JPEG bytes (image_chunk_for), or, converted
    without an image, leaves the writer's default (layout.IMAGE_CHUNK_BYTES); a unit that fails passes the
    turn on.

    A unit whose turn has not come waits, once converted, before it writes its images. The converting
    process passes the turn (`consumed`) as it takes the results in unit order, so the unit it waits for
    always holds the turn or finds the size chosen: no unit waits on one that waits.
    """

    def __init__(self, context, known: int | None):
        self._cond = context.Condition()
        self._chunk = context.Value("q", known or 0, lock=False)  # 0: not chosen yet
        self._turn = context.Value("q", 0, lock=False)  # index of the unit that chooses

    def choose(self, index: int, unit_image_bytes: int) -> int:
        """In a worker: the chunk size for unit `index`, chosen here when its turn has come."""
        with self._cond:
            while not self._chunk.value and self._turn.value != index:
                self._cond.wait()
            if not self._chunk.value:
                self._chunk.value = image_chunk_for(unit_image_bytes)
                self._cond.notify_all()
            return int(self._chunk.value)

    def consumed(self, index: int, store_chunk: int | None) -> None:
        """In the converting process, once unit `index`'s result is taken: the store's size if it has one
        now (a unit without images sets the default), else the turn to the next unit."""
        with self._cond:
            if self._chunk.value:
                return
            if store_chunk:
                self._chunk.value = store_chunk
            else:
                self._turn.value = index + 1
            self._cond.notify_all()


_CHUNK_CHOICE: ImageChunkChoice | None = None  # this worker's share of the pool's choice (worker_init)


def convert_one(converter, unit: str, attrs: dict, scratch: Path, image_chunk_bytes: int | None,
                index: int | None = None) -> tuple[str, PreparedUnit | None, str | None]:
    """Convert and prepare one unit (checks, concatenation, image region); never raises, so one broken
    sequence cannot stop the others. index: the unit's place in the run, in a pool whose workers settle
    the image chunk size (ImageChunkChoice) while `image_chunk_bytes` is None."""
    choice = _CHUNK_CHOICE if index is not None and image_chunk_bytes is None else None
    choose_chunk = partial(choice.choose, index) if choice else image_chunk_for
    try:
        tracks = list(converter.convert_unit(unit))
        if not tracks:
            raise HopeError(f"{unit}: no track could be made")
        return unit, prepare_unit(unit, tracks, attrs, scratch, image_chunk_bytes, converter.frame_arrays(),
                                  choose_chunk=choose_chunk), None
    except (StoreWriteError, ConversionStopped):  # the disk or a stop signal, not the unit: stop the run
        raise
    except HopeError as e:
        return unit, None, str(e)
    except Exception as e:  # a bug or an unforeseen file defect: report it with the unit, go on
        tb = traceback.extract_tb(e.__traceback__)[-1]
        return unit, None, f"{unit}: {type(e).__name__}: {e} (at {Path(tb.filename).name}:{tb.lineno})"


def worker_init(chunk_choice: ImageChunkChoice | None = None) -> None:
    """One thread per worker (the pool is the parallelism), and exit when the converting process dies (a
    killed conversion must not leave workers converting for nobody): its end of a pipe closes then, also
    for a worker forked by the fork server. Torch is configured if the worker has it (preloaded);
    OMP_NUM_THREADS is read where a converter imports it later."""
    import threading

    global _CHUNK_CHOICE
    _CHUNK_CHOICE = chunk_choice

    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
    import cv2  # every source decodes or checks images; its own thread pool would oversubscribe the cores

    cv2.setNumThreads(1)
    parent = multiprocessing.parent_process()

    def watch() -> None:
        parent.join()  # returns when the parent's end of the pipe closes: it has exited
        os._exit(1)

    if parent is not None:
        threading.Thread(target=watch, name="hope-parent-watch", daemon=True).start()


def ready(converter) -> int:
    """Nothing but receiving the converter (which imports its module): the worker's start-up, done."""
    return os.getpid()


@contextlib.contextmanager
def _worker_main_module(converter):
    """While workers are spawned, `converters.worker_main` stands in for this process's main module, which
    each spawned worker would otherwise import first. Not where the converter refers to the main module
    (a script's own Converter class): the workers need that module to unpickle it."""
    main = sys.modules.get("__main__")
    if main is None or b"__main__" in pickle.dumps(converter):
        yield
        return
    import converters.worker_main as worker_main

    sys.modules["__main__"] = worker_main
    try:
        yield
    finally:
        sys.modules["__main__"] = main


def preload_modules(converter) -> list[str]:
    """What the fork server imports once for all workers: this module, the converter's, and for a converter
    with MANO files (as `converters.conversion.mano_standin_attr` tells them) the MANO layer, torch's."""
    return _preload(type(converter).__module__, bool(getattr(converter, "mano_dir", None)))


def _preload(module: str, mano: bool) -> list[str]:
    return [m for m in (__name__, "cv2", module, "hope_data.mano" if mano else None) if m not in (None, "__main__")]


def _fork_server() -> bool:
    """The fork server on Linux; spawn elsewhere (macOS and Windows, where fork is not safe or absent)."""
    return sys.platform.startswith("linux") and "forkserver" in multiprocessing.get_all_start_methods()


def warm_up(module: str, mano: bool) -> None:
    """Start the fork server now, without waiting, so that it imports the workers' modules (`module`, the
    source's, and with `mano` the MANO layer) while this process gets ready: `hope-convert` calls it before
    it builds the converter. Its preload is fixed once it runs: the first caller in a process sets it."""
    if _fork_server():
        from multiprocessing import forkserver

        multiprocessing.get_context("forkserver").set_forkserver_preload(_preload(module, mano))
        forkserver.ensure_running()


def worker_context(converter):
    """Workers forked by the fork server (started in milliseconds from a process that imported their
    modules once and runs no threads of ours) where it exists, else spawned."""
    if not _fork_server():
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(preload_modules(converter))  # no effect where warm_up has started it
    return context


def start_pool(workers: int, converter, chunk_choice: ImageChunkChoice | None = None,
               ) -> tuple[ProcessPoolExecutor, list[Future]]:
    """A pool of `workers` processes, each sent the converter at once (`ready`): they start while the
    caller goes on, and each future is done when its worker can convert. The pool starts one process per
    task while none is idle, so all `workers` start here, within `_worker_main_module`. `chunk_choice`:
    how the workers settle the store's image chunk size while it is not known (ImageChunkChoice, made
    with worker_context(converter))."""
    pool = ProcessPoolExecutor(workers, mp_context=worker_context(converter), initializer=worker_init,
                               initargs=(chunk_choice,))
    with _worker_main_module(converter):
        started = [pool.submit(ready, converter) for _ in range(workers)]
    return pool, started


def stop_pool(pool: ProcessPoolExecutor) -> None:
    """Stop a pool now (an error or Ctrl-C): queued units are dropped and running workers terminated
    (`_processes`: Python < 3.14 has no public way to stop a pool's busy workers)."""
    procs = list((getattr(pool, "_processes", None) or {}).values())  # shutdown() forgets them
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        proc.terminate()
    for proc in procs:
        proc.join(5)
