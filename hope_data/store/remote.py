"""Where a store lives: a local folder or an fsspec URL, and the zarr store that lists its frames there."""
from __future__ import annotations

from pathlib import Path

from hope_data.errors import HopeError
from hope_data.store.layout import FRAMES


def _is_url(path) -> bool:
    return "://" in str(path)


def _join(base: str, *parts: str) -> str:
    return "/".join([str(base).rstrip("/"), *parts])


def frames_root(path):
    """The location of a store's frames.zarr: a URL (str) or a local folder (Path)."""
    return _join(path, FRAMES) if _is_url(path) else Path(path) / FRAMES


def frames_zarr_store(path, where: str):
    """The read-only zarr store of a store's frames.zarr (local or fsspec), before the bounded view wraps it."""
    if _is_url(path):
        from zarr.storage import FsspecStore

        # keys are read by the bounded view; the fsspec store only lists (with a total timeout)
        options = {}
        if str(path).startswith(("http://", "https://")):
            import aiohttp

            from hope_data.bounded import http_timeout

            options = {"client_kwargs": {"timeout": aiohttp.ClientTimeout(total=http_timeout())}}
        return FsspecStore.from_url(_join(path, FRAMES), read_only=True, storage_options=options)
    from zarr.storage import LocalStore

    if not (Path(path) / FRAMES).is_dir():
        raise HopeError(f"{where}: missing; the store is damaged")
    return LocalStore(Path(path) / FRAMES, read_only=True)
