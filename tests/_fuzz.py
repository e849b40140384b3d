"""Shared helper of the reader fuzz tests: a good file's bytes, one byte replaced, then truncated."""


def write_corrupted(path, good: bytes, pos: int, byte: int, cut: int):
    """Write `good` with byte `pos` (modulo its length) set to `byte`, cut to its first `cut` bytes."""
    data = bytearray(good)
    if data:
        data[pos % len(data)] = byte
    path.write_bytes(bytes(data[:cut]))
    return path
