"""HOPE data toolkit: schema v1, stores, shards, MANO layer, geometry, converters' shared machinery."""

from hope_data.errors import HopeError

__all__ = ["HopeError", "open_store"]


def open_store(path):
    """Open a published HOPE store (local path or fsspec URL); see hope_data.store.open_store."""
    from hope_data.store import open_store as _open

    return _open(path)
