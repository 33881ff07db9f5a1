"""Reading one shard's tar stream, refusing anything unsafe, and checking each sample against its digest
before any of it is handed on."""
from __future__ import annotations

import re

from hope_data.shards.digests import _digest_member, _sample_hasher
from hope_data.shards.index import MemberSpec, ShardRef
from hope_data.shards.layout import KEY_RE, READ_BLOCK, TAR_BLOCK, ShardError

_TAR_TYPES = {b"1": "a hard link", b"2": "a symbolic link", b"3": "a character device", b"4": "a block device",
              b"5": "a directory", b"6": "a FIFO", b"7": "a contiguous file", b"x": "a pax header",
              b"g": "a pax global header", b"L": "a GNU long name", b"K": "a GNU long link name"}


class _ShardReader:
    """Strict USTAR reader over a byte stream; never reads past the size index.json gives.

    Written by hand (not tarfile): tarfile follows pax/GNU extensions and yields links and devices we
    must refuse, and its per-member overhead alone is about 3x our streaming budget. `whole`: a
    hashlib object fed every byte read (verify's whole-shard checksum).
    """

    def __init__(self, f, ref: ShardRef, whole=None):
        self.f, self.ref, self.whole = f, ref, whole
        self.buf, self.pos, self.total = bytearray(), 0, 0

    def _count(self, data) -> None:
        self.total += len(data)
        if self.total > self.ref.bytes:
            raise ShardError(f"larger than the {self.ref.bytes} bytes its index.json says; refused")
        if self.whole is not None:
            self.whole.update(data)

    def _fill(self, n: int) -> int:
        """Make n bytes available from self.pos (fewer at end of file); returns how many are."""
        while len(self.buf) - self.pos < n:
            chunk = self.f.read(max(READ_BLOCK, n - (len(self.buf) - self.pos)))
            if not chunk:
                break
            self._count(chunk)
            if self.pos:
                del self.buf[:self.pos]
                self.pos = 0
            self.buf += chunk
        return min(n, len(self.buf) - self.pos)

    def _take(self, size: int, padded: int, name: str) -> bytearray:
        have = len(self.buf) - self.pos
        if padded <= max(have, READ_BLOCK):
            if self._fill(padded) < padded:
                raise ShardError(f"member {name!r} is cut short (truncated)")
            data = self.buf[self.pos:self.pos + size]
            self.pos += padded
            return data
        # A large member (feature tokens) is read straight into its own buffer: one copy, not three.
        out = bytearray(padded)
        with memoryview(out) as mv:
            with memoryview(self.buf) as b:
                mv[:have] = b[self.pos:]
            self.buf.clear()
            self.pos = 0
            got = have
            while got < padded:
                n = self.f.readinto(mv[got:])
                if not n:
                    raise ShardError(f"member {name!r} is cut short (truncated)")
                self._count(mv[got:got + n])
                got += n
        del out[size:]
        return out

    def members(self, spec: MemberSpec):
        """Yield (name, key, ext, data) of every member, refusing odd names, types and sizes unread."""
        while True:
            if self._fill(TAR_BLOCK) < TAR_BLOCK:
                raise ShardError("ends inside a tar header or without the end-of-archive marker (truncated)")
            h = self.buf[self.pos:self.pos + TAR_BLOCK]
            self.pos += TAR_BLOCK
            if not any(h):
                return
            name, size = self._header(h)
            key, _, ext = name.partition(".")
            if not KEY_RE.match(key):
                raise ShardError(f"member {name!r}: key is not [a-z0-9_]")
            limit = spec.limit(name, ext)
            if size > limit:
                raise ShardError(f"member {name!r} declares {size} bytes, more than the {limit} it may hold; "
                                 "refused unread")
            yield name, key, ext, self._take(size, size + (-size) % TAR_BLOCK, name)

    @staticmethod
    def _header(h: bytearray) -> tuple[str, int]:
        try:
            stored = int(bytes(h[148:156]).split(b"\0", 1)[0].strip() or b"0", 8)
        except ValueError:
            raise ShardError("tar header checksum is not octal (not a tar file?)") from None
        if stored != sum(h) - sum(h[148:156]) + 8 * 32:
            raise ShardError("tar header checksum mismatch (corrupt)")
        name = bytes(h[:100]).split(b"\0", 1)[0]
        prefix = bytes(h[345:500]).split(b"\0", 1)[0] if h[257:262] == b"ustar" else b""
        if prefix:
            name = prefix + b"/" + name
        try:
            name = name.decode("utf-8")
        except UnicodeDecodeError:
            raise ShardError(f"member name {name!r} is not UTF-8") from None
        kind = bytes(h[156:157])
        if kind not in (b"0", b"\0"):
            raise ShardError(f"member {name!r} is {_TAR_TYPES.get(kind, f'of tar type {kind!r}')}; refused")
        if name.startswith("/") or re.match(r"^[A-Za-z]:", name):
            raise ShardError(f"member {name!r} has an absolute path; refused")
        if ".." in name.replace("\\", "/").split("/"):
            raise ShardError(f"member {name!r} has a '..' path component; refused")
        raw = bytes(h[124:136])
        if raw[:1] and raw[0] & 0x80:
            raise ShardError(f"member {name!r} uses a base-256 size field; refused")
        try:
            size = int(raw.split(b"\0", 1)[0].strip() or b"0", 8)
        except ValueError:
            raise ShardError(f"member {name!r} has a non-octal size field") from None
        return name, size

    def finish(self) -> None:
        """Read the archive's padding too (hashing it for verify), then compare the size with the index."""
        self.pos = len(self.buf)
        while chunk := self.f.read(READ_BLOCK):
            self._count(chunk)
        if self.total != self.ref.bytes:
            raise ShardError(f"holds {self.total} bytes, its index.json says {self.ref.bytes} (truncated)")


def _checked_samples(reader: _ShardReader, ref: ShardRef, check: bool = True, keep=None):
    """(key, members) of each sample, after its digest matched index.json; ShardError on any defect.

    `keep(i)` false: sample i is neither kept nor hashed (another reader yields it). Returns the count.
    """
    n, key, members, h, wanted = 0, None, {}, None, False

    def close():
        if n >= ref.samples:
            raise ShardError(f"holds more samples than the {ref.samples} its index.json lists")
        if h is not None and h.hexdigest() != ref.sample_digests[n]:
            raise ShardError(f"sample {key} (clip {n + 1} of {ref.samples}) has a digest that differs from its "
                             "index.json (damaged); none of it was used")

    for name, k, ext, data in reader.members(ref.spec):
        if k != key:
            if key is not None:
                close()
                if wanted:
                    yield key, members
                n += 1
            key, members = k, {}
            wanted = keep is None or keep(n)
            h = _sample_hasher() if check and wanted else None
        if ext in members:
            raise ShardError(f"member {name!r} appears twice")
        if h is not None:
            _digest_member(h, name, data)
        members[ext] = data if wanted else None
    if key is not None:
        close()
        if wanted:
            yield key, members
        n += 1
    if n != ref.samples:
        raise ShardError(f"holds {n} samples, its index.json says {ref.samples}")


