"""Where a conversion's CPU goes, stage by stage: read, image check, image decode, undistort, image encode,
MANO, labels, write, hash, start (imports and store creation, paid once per run) and other (the converter's
own bookkeeping).

The conversion runs once more, in this process (1 worker), under cProfile with a CPU clock (the machine is
shared: wall time would count other people's work). Every function's own time goes to the stage of the
nearest stage function at or above it in the call graph; a function called from several places splits its
time over its callers as they spent time in it (the gprof rule: cProfile keeps caller edges, not stacks).
A stage that does its own decoding keeps it (the image check's 1/8-scale decode is the check, not a decode).
Profiling adds its own overhead to Python-heavy stages, so the shares are read against each other, while the
headline rate comes from the unprofiled run.
"""
from __future__ import annotations

import cProfile
import pstats
import time

STAGES = ("read", "image check", "image decode", "undistort", "image encode", "mano", "labels", "write", "hash",
          "start", "other")
# (stage, test on the function's cProfile key (file, line, name)); the first that holds names the stage
_BUILTIN = {"<imdecode>": "image decode", "<remap>": "undistort", "<initUndistortRectifyMap>": "undistort",
            "<convertMaps>": "undistort", "<imencode>": "image encode"}
_FILE_STAGES = (("/hope_data/safe_pickle/", "read"), ("/hope_data/bounded.py", "read"), ("/h5py/", "read"),
                ("/trimesh/exchange/", "read"), ("/hope_data/mano.py", "mano"), ("/hope_data/hand_estimates/", "mano"),
                ("/converters/distance_contact.py", "labels"), ("/hope_data/geometry/", "labels"),
                ("/converters/pvdb/pad_lift.py", "labels"), ("/converters/opentouch/lift.py", "labels"),
                ("/converters/opentouch/taxels.py", "labels"), ("/hope_data/store/", "write"), ("/zarr/", "write"),
                ("/numcodecs/", "write"))
ABSORBS = {"image check": {"image decode"}}  # a stage that calls another's function keeps that time


def stage_of(key: tuple) -> str | None:
    """The stage a function itself marks, or None (it inherits its callers')."""
    path, _, name = key
    if path == "~":
        if "sha256" in name or "blake3" in name or "_hashlib" in name:
            return "hash"
        if name in ("<method 'read' of '_io.BufferedReader' objects>", "<method 'readinto' of '_io.BufferedReader' "
                                                                         "objects>"):
            return "read"
        return _BUILTIN.get(name)
    path = path.replace("\\", "/")
    if name == "check_jpeg":
        return "image check"
    if name == "decode_jpeg_strict":  # simplejpeg's C decode shows as this caller's own time
        return "image decode"
    if path.startswith("<frozen importlib") or (name == "__init__" and path.endswith("/hope_data/store/writer.py")):
        return "start"
    if name == "read_bytes" and path.endswith("/pathlib.py"):
        return "read"
    if "/converters/" in path and (name.startswith("read_") or name.startswith("_read_")):
        return "read"
    if name == "load" and "/numpy/" in path:
        return "read"
    return next((stage for part, stage in _FILE_STAGES if part in path), None)


def _mix(into: dict, dist: dict, weight: float) -> None:
    for stage, share in dist.items():
        into[stage] = into.get(stage, 0.0) + share * weight


def stage_seconds(stats: pstats.Stats) -> dict[str, float]:
    """CPU seconds per stage: each function's own time by the stage in force where it ran."""
    entries = stats.stats  # key -> (primitive calls, calls, own time, cumulative time, {caller: edge stats})
    in_force: dict = {}

    def inside(key, busy: set) -> dict:
        """Distribution of the stage in force while `key` runs."""
        if key in in_force:
            return in_force[key]
        if key in busy or key not in entries:
            return {"other": 1.0}
        busy.add(key)
        own, callers = stage_of(key), entries[key][4]
        total = sum(edge[3] for edge in callers.values())
        dist: dict = {}
        for caller, edge in callers.items():
            weight = edge[3] / total if total > 0 else 1.0 / len(callers)
            above = inside(caller, busy)
            if own is None:
                _mix(dist, above, weight)
            else:
                for stage, share in above.items():
                    kept = stage if own in ABSORBS.get(stage, ()) else own
                    dist[kept] = dist.get(kept, 0.0) + share * weight
        if not callers:
            dist = {own or "other": 1.0}
        busy.discard(key)
        in_force[key] = dist
        return dist

    seconds = dict.fromkeys(STAGES, 0.0)
    for key, entry in entries.items():
        _mix(seconds, inside(key, set()), entry[2])
    return seconds


def profiled(fn, *args, **kwargs) -> tuple[object, dict[str, float], float]:
    """(fn's result, CPU seconds per stage, profiled CPU seconds in all) of one call under cProfile."""
    profile = cProfile.Profile(time.process_time)
    t0 = time.process_time()
    profile.enable()
    try:
        result = fn(*args, **kwargs)
    finally:
        profile.disable()
    total = time.process_time() - t0
    return result, stage_seconds(pstats.Stats(profile)), total


def stage_fields(seconds: dict[str, float], images: int) -> dict:
    """Row fields: each stage's CPU ms per image and its share of the profiled CPU."""
    total = sum(seconds.values()) or 1.0
    return {"stages_ms_per_image": {s: round(v / max(images, 1) * 1e3, 3) for s, v in seconds.items()},
            "stages_share": {s: round(v / total, 3) for s, v in seconds.items()}}
