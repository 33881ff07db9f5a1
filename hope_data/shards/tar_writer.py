"""Writing the shards of one split: tar files cut by sample count and size, hashed while written."""
from __future__ import annotations

import hashlib
import io
import os
import tarfile
from pathlib import Path

from hope_data.shards.digests import _digest_member, _sample_hasher
from hope_data.shards.layout import _tar_final_bytes, _tar_member_bytes


class _HashingWriter:
    """File wrapper that hashes and counts what tarfile writes, so a shard is never read back."""

    def __init__(self, f):
        self.f, self.sha, self.bytes = f, hashlib.sha256(), 0

    def write(self, b) -> int:
        self.sha.update(b)
        self.bytes += len(b)
        return self.f.write(b)


class _SplitShards:
    """Shards of one split: cut by sample count and by size, each written to a temp name and renamed.

    Plain tarfile rather than webdataset's ShardWriter: that one opens its first shard before any
    sample (an empty shard), cuts only after a shard has outgrown its limit, writes in place, and
    importing webdataset imports torch (seconds per `pack`); its TarWriter also drops `format`.
    """

    def __init__(self, folder: Path, stem: str, max_samples: int, max_bytes: float, mtime: int):
        self.folder, self.stem, self.mtime = folder, stem, mtime
        self.max_samples, self.max_bytes = max_samples, max_bytes
        self.done: list[dict] = []
        self._writer = None

    def add(self, key: str, members: dict[str, bytes]) -> None:
        size = sum(_tar_member_bytes(len(v)) for v in members.values())
        if self._writer is not None and (self._count >= self.max_samples
                                         or _tar_final_bytes(self._payload + size) > self.max_bytes):
            self._finish()
        if self._writer is None:
            self._start()
        h = _sample_hasher()
        for ext in sorted(members):
            name = f"{key}.{ext}"
            _digest_member(h, name, members[ext])
            info = tarfile.TarInfo(name)
            info.size, info.mtime, info.mode = len(members[ext]), self.mtime, 0o444
            info.uname = info.gname = "hope"
            self._tar.addfile(info, io.BytesIO(members[ext]))
        self._digests.append(h.hexdigest())
        self._count += 1
        self._payload += size

    def _start(self) -> None:
        self._name = f"{self.stem}-{len(self.done):06d}.tar"
        self._tmp = self.folder / f".{self._name}.tmp"
        self._file = open(self._tmp, "wb")
        self._writer = _HashingWriter(self._file)
        self._tar = tarfile.open(fileobj=self._writer, mode="w|", format=tarfile.USTAR_FORMAT)
        self._count, self._payload, self._digests = 0, 0, []

    def _finish(self) -> None:
        self._tar.close()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        os.replace(self._tmp, self.folder / self._name)
        self.done.append({"name": self._name, "samples": self._count, "bytes": self._writer.bytes,
                          "sha256": self._writer.sha.hexdigest(), "sample_digests": self._digests})
        self._writer = None

    def abort(self) -> None:
        if self._writer is not None:
            self._writer.f = io.BytesIO()  # let tarfile finish into nothing; the temp file is dropped
            try:
                self._tar.close()
            finally:
                self._file.close()
                self._tmp.unlink(missing_ok=True)
                self._writer = None

    def close(self) -> list[dict]:
        if self._writer is not None:
            self._finish()
        return self.done
