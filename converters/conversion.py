"""Shared conversion machinery: every source is a small `Converter`; this module does the rest
(process pool, progress, per-unit failures, resume, parts, publishing, packing).

Workers convert a unit, check it and write its images as a chunk-aligned region of the store
(`hope_data.store.prepare_unit`); the writing process only renames those chunks into place and
appends the labels, so it does not cap throughput as workers are added.
"""
from __future__ import annotations

import hashlib
import json
import shutil
import signal
import subprocess
import sys
import threading
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

from converters.workers import (ConversionStopped, ImageChunkChoice, convert_one, start_pool, stop_pool, warm_up,
                               worker_context)
from hope_data.errors import HopeError
from hope_data.lock import exclusive_lock
from hope_data.progress import progress as progress_bar
from hope_data.schema import SCHEMA_VERSION
from hope_data.store import MANIFEST, STAGING, FrameArraySpec, PreparedUnit, StoreWriter, Track, discard_prepared

TOOLKIT_VERSION = "0.1.0"


class Converter:
    """One source's adapter. Subclasses set `name` and implement the three methods below.

    A converter must be picklable (plain attributes) so that worker processes can run it.
    """

    name = "base"
    image_chunk_bytes: int | None = None  # image_bytes chunk size (None: chosen from the first unit's images)

    def __init__(self, raw: Path, arguments: dict | None = None):
        self.raw = Path(raw)
        self.arguments = dict(arguments or {})

    def store_attrs(self) -> dict:
        """source_release, pressure_unit, contact_rule, mano_origin, image_mode, licence, ..."""
        raise NotImplementedError

    def units(self) -> list[str]:
        """Sorted ids of the units of work (sequences); cheap, from listings only."""
        raise NotImplementedError

    def convert_unit(self, unit: str) -> Iterator[Track]:
        """The tracks of one unit. Raise HopeError for a broken unit; other units go on."""
        raise NotImplementedError

    def extra_manifest(self) -> dict:
        """Anything the source wants recorded in the manifest (e.g. raw checksums)."""
        return {}

    def frame_arrays(self) -> dict[str, FrameArraySpec]:
        """Per-frame arrays the source adds beside the schema's fields, by "group/leaf" name (stored at
        frames.zarr/<name>); every track brings each in `Track.extra`, and the store writer writes them at
        the rows of its other frame fields (checkpointed, resumed and checksummed like them)."""
        return {}

    def before_publish(self, writer) -> dict:
        """After the last unit, before the manifest: write arrays beside the frames into the staging
        store (`writer.group`, tracks from `writer.track_infos()`, every chunk written) so that they are
        checksummed and published with it. Returns entries for the manifest. (Per-frame arrays are declared
        in `frame_arrays` instead; they hold every frame added once `writer.checkpoint()` has run.)"""
        return {}


@dataclass
class ConversionReport:
    out: Path
    units_total: int
    units_converted: int = 0
    units_skipped_resume: int = 0
    tracks: int = 0
    frames: int = 0
    failed: dict[str, str] = field(default_factory=dict)
    manifest: dict | None = None
    already_complete: bool = False  # --resume found the store published with these arguments: nothing to do


STOP_SIGNALS = tuple(s for s in (getattr(signal, "SIGTERM", None), getattr(signal, "SIGHUP", None)) if s is not None)


class _StopOnSignal:
    """While active, a stop signal raises ConversionStopped at once when no unit is being written into the
    store, else as soon as that unit is recorded (so a finished unit is never half-kept)."""

    def __init__(self, writer: StoreWriter, report: ConversionReport):
        self.writer, self.report, self.pending = writer, report, None
        self._saved: dict = {}

    def _message(self, signum: int) -> str:
        r = self.report
        done = r.units_converted + r.units_skipped_resume
        return (f"{self.writer.out}: stopped by {signal.Signals(signum).name} after {done}"
                f" of {r.units_total} sequences (each finished one is kept); run the same command with --resume")

    def _handle(self, signum, frame) -> None:
        if getattr(self.writer, "_unit_open", False):
            self.pending = signum  # raised by `unit_recorded` once the unit is complete
            return
        raise ConversionStopped(self._message(signum))

    def unit_recorded(self) -> None:
        if self.pending is not None:
            signum, self.pending = self.pending, None
            raise ConversionStopped(self._message(signum))

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                self._saved[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, old in self._saved.items():
            signal.signal(sig, old)


def _complete_store_report(out: Path, attrs: dict, units: list[str]) -> ConversionReport | None:
    """--resume on a published store: a report of nothing to do when it was made with these arguments; an
    error when with others (so a requeued job succeeds and a changed command does not pass silently)."""
    path = out / MANIFEST
    if not path.is_file():
        return None
    from hope_data.store import _resume_key, read_manifest

    try:
        manifest = read_manifest(out)  # bounded and type-checked, as every manifest read
        published = manifest["attrs"]
    except (HopeError, KeyError, TypeError) as e:
        raise HopeError(f"{path}: not a readable HOPE manifest ({' '.join(str(e).split())[:200]}); pass --overwrite "
                        "to convert again") from None
    if _plain_json(_resume_key(published)) != _plain_json(_resume_key({"schema_version": SCHEMA_VERSION, **attrs})):
        raise HopeError(f"{path}: a complete store made with other arguments exists (field 'attrs' differs); "
                        "pass --overwrite to replace it")
    counts = manifest.get("counts", {}) if isinstance(manifest.get("counts"), dict) else {}
    failed = manifest.get("failed_units", {}) if isinstance(manifest.get("failed_units"), dict) else {}
    return ConversionReport(out=out, units_total=len(units), units_skipped_resume=len(units), manifest=manifest,
                            tracks=int(counts.get("tracks", 0)), frames=int(counts.get("frames", 0)),
                            failed=dict(failed), already_complete=True)


def _plain_json(value):
    return json.loads(json.dumps(value, sort_keys=True, default=str))


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True,
                              text=True, timeout=5).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def parse_part(part: str | None) -> tuple[int, int] | None:
    if not part:
        return None
    try:
        i, n = (int(x) for x in part.split("/"))
    except ValueError:
        raise HopeError(f"--part: expected I/N (e.g. 0/4), got {part!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise HopeError(f"--part: expected 0 <= I < N, got {part!r}")
    return i, n


def in_part(unit: str, part: tuple[int, int]) -> bool:
    """A stable assignment of units to parts: the same unit lands in the same part on every machine."""
    i, n = part
    return int(hashlib.sha1(unit.encode()).hexdigest(), 16) % n == i


def mano_standin_attr(converter: Converter) -> dict:
    """{"mano_standin": bool} for a converter that uses MANO files: a store made with the generated
    stand-in hand (hope-convert make-standin-mano) must never be mistaken for a MANO store."""
    mano_dir = getattr(converter, "mano_dir", None)
    if not mano_dir:
        return {}
    from hope_data.mano import load_mano_arrays

    return {"mano_standin": bool(load_mano_arrays(mano_dir, "right").is_standin)}


def run_conversion(converter: Converter, out: str | Path, *, workers: int = 1, limit: int | None = None,
                   resume: bool = False, overwrite: bool = False, part: str | None = None,
                   pack: dict | None = None, progress: bool = True,
                   checkpoint_seconds: float | None = None) -> ConversionReport:
    out = Path(out)
    if workers > 1:  # the workers' shared imports load while the units are listed and the store opened
        warm_up(type(converter).__module__, mano=bool(getattr(converter, "mano_dir", None)))
    units = sorted(converter.units())
    parsed = parse_part(part)
    if parsed:
        units = [u for u in units if in_part(u, parsed)]
        out = out / f"part-{parsed[0]:03d}-of-{parsed[1]:03d}"
    if limit is not None:
        units = units[:limit]
    if not units:
        raise HopeError(f"{converter.raw}: no {converter.name} sequences found (check the RAW folder layout)")
    attrs = {
        "source": converter.name,
        **converter.store_attrs(),
        **mano_standin_attr(converter),
        "converter": {"name": f"hope-convert {converter.name}", "version": TOOLKIT_VERSION, "git_commit": git_commit(),
                      "arguments": {**converter.arguments, "part": part, "limit": limit}},
    }
    # One lock over conversion and packing (the writer and the packer re-enter it).
    with exclusive_lock(out, "conversion"):
        done = _complete_store_report(out, attrs, units) if resume and not overwrite else None
        if done is not None:
            if pack and not (out / "wds").is_dir():
                from hope_data.shards import pack_store

                pack_store(out, **pack)
            return done
        with StoreWriter(out, attrs, overwrite=overwrite, resume=resume, image_chunk_bytes=converter.image_chunk_bytes,
                         checkpoint_seconds=checkpoint_seconds, frame_arrays=converter.frame_arrays()) as writer:
            report = ConversionReport(out=out, units_total=len(units))
            with _StopOnSignal(writer, report) as stop:
                _convert_units(converter, writer, units, report, workers, progress, stop)
            nothing = not writer.track_meta
            if not nothing:
                extra = {"failed_units": report.failed, "units_total": len(units), "part": part,
                         **converter.extra_manifest()}
                extra.update(converter.before_publish(writer) or {})
                report.manifest = writer.publish(extra)
        if nothing:  # no unit in this run or an earlier one: nothing to resume, so no staging is left behind
            shutil.rmtree(out / STAGING, ignore_errors=True)
            raise HopeError(f"{converter.raw}: none of {len(units)} {converter.name} sequences converted; first "
                            f"error: {next(iter(report.failed.values()), 'none')}")
        if pack:
            from hope_data.shards import pack_store

            pack_store(out, **pack)
    return report


def _convert_units(converter: Converter, writer: StoreWriter, units: list[str], report: ConversionReport,
                   workers: int, progress: bool, stop: _StopOnSignal) -> None:
    """Convert every unit the store does not hold yet, in this process or a pool, in unit order."""
    todo = [u for u in units if u not in writer.units_done]
    report.units_skipped_resume = len(units) - len(todo)
    bar = progress_bar(total=len(todo), desc=f"convert {converter.name}", unit="seq", disable=not progress)

    def consume(unit: str, prepared: PreparedUnit | None, error: str | None) -> None:
        if error is None:
            try:  # the unit was checked whole where it was converted; only its ids need the store
                writer.check_ids(prepared)
            except HopeError as e:
                discard_prepared(prepared)
                error = str(e)
        if error is not None:
            report.failed[unit] = error
            bar.write(f"skipped {unit}: {error}", file=sys.stderr)
        else:
            writer.add_prepared(prepared)
            report.frames += prepared.num_frames
            report.tracks += len(prepared.tracks)
            report.units_converted += 1
            writer.mark_unit_done(unit, len(prepared.tracks))
            stop.unit_recorded()
        bar.update()

    pool = choice = None
    if workers > 1 and len(todo) > 1:
        choice = ImageChunkChoice(worker_context(converter), writer.image_chunk_bytes)
        pool, _ = start_pool(workers, converter, choice)
    try:
        if pool is None:
            for unit in todo:  # the first unit converted sets the store's chunk sizes
                consume(*convert_one(converter, unit, writer.attrs, writer.scratch, writer.image_chunk_bytes))
        else:
            # Every unit to the pool, the first included (the workers settle the image chunk size among
            # themselves); results are written in unit order, at most 2 x workers units in flight.
            job = partial(convert_one, converter, attrs=writer.attrs, scratch=writer.scratch,
                          image_chunk_bytes=writer.image_chunk_bytes)
            queue = iter(enumerate(todo))
            pending: deque = deque()
            for index, unit in queue:
                pending.append(pool.submit(job, unit, index=index))
                if len(pending) >= 2 * workers:
                    break
            consumed = 0
            while pending:
                consume(*pending.popleft().result())
                choice.consumed(consumed, writer.image_chunk_bytes)
                consumed += 1
                nxt = next(queue, None)
                if nxt is not None:
                    pending.append(pool.submit(job, nxt[1], index=nxt[0]))
    except BaseException:
        if pool:
            stop_pool(pool)
        raise
    if pool:
        pool.shutdown()
    bar.close()
